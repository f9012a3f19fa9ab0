r"""Estimators that embed :mod:`zoo.runtime`: landmark likelihoods, a per-frame fix, a particle
filter, a Gaussian-sum filter, a robust EKF and simulated TRN flights over :mod:`zoo.trn`.

numpy, :mod:`zoo.runtime` and :mod:`zoo.trn` only: ``import zoo.estimators`` works where torch
is not installed. The pieces compose as a TRN system's do, each with one job and each
swappable:

- :class:`LandmarkLikelihood` scores position hypotheses against a frame's landmark matches,
  :math:`\sum_l \log p(\epsilon_l(h) \mid x_l)`: each surface encoded once a frame
  (:class:`FrameLikelihood`), every hypothesis set scored in one onnxruntime call;
- :func:`frame_fix` maximises it over the search range, coarse to fine: the per-frame fix;
- :class:`ParticleFilter` predicts with odometry, weighs by the likelihood, resamples
  systematically on a low effective sample size and roughens;
- :func:`landmark_mixtures` turns one ``params`` call into each landmark's Gaussian mixture
  in the position, which :class:`GaussianSumFilter` multiplies into its mixture belief
  (reduced to at most :math:`M` components) and :class:`RobustKalmanFilter` takes as one
  Gaussian weighed against the background, as TRN systems' Kalman filters do;
- :class:`Flight` simulates a TRN flight whose search windows are placed where the estimator
  predicts, and :func:`fly` flies models in that closed loop (``zoo fly``);
- :mod:`~zoo.estimators.navigation` reports CEP50, percentiles, RMSE, lost track and NEES.

References:
    | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
    | (Section V: the learned GMM in the TRN filter cut the median frame error by 47%)
"""

__all__ = [
    "FilterSettings",
    "Fix",
    "FixSearch",
    "Flight",
    "FlightRecipe",
    "FrameLikelihood",
    "GaussianSumFilter",
    "LandmarkLikelihood",
    "LandmarkMixtures",
    "Observation",
    "ParticleFilter",
    "RobustKalmanFilter",
    "TerrainMap",
    "UpdateReport",
    "effective_sample_size",
    "flight_table",
    "fly",
    "frame_fix",
    "landmark_mixtures",
    "load_flight_recipe",
    "normalise_log_weights",
    "systematic_resample",
]

from zoo.trn.flight import Flight, Observation
from zoo.trn.flight_recipe import FlightRecipe, load_flight_recipe
from zoo.trn.terrain_map import TerrainMap

from .ekf import RobustKalmanFilter
from .fix import Fix, FixSearch, frame_fix
from .fly import FilterSettings, flight_table, fly
from .gaussian_sum import GaussianSumFilter
from .landmark_mixtures import LandmarkMixtures, landmark_mixtures
from .likelihood import FrameLikelihood, LandmarkLikelihood
from .particle_filter import (
    ParticleFilter,
    UpdateReport,
    effective_sample_size,
    normalise_log_weights,
    systematic_resample,
)
