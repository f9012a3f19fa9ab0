r"""``zoo fly``: every model in the loop of the same simulated TRN flight, and dead reckoning.

Each model flies its own closed loop over the same flight (:class:`~zoo.estimators.Flight`):
per frame the particle filter predicts with the odometry, the matcher's search windows are
placed where the filter predicts the landmarks, and the matches update the filter through the
model's landmark likelihood; the per-frame fix searches the same matches. Two models whose
predictions coincide see the same matches (the camera's randomness is the frame's, not the
model's), so their differences come from their densities and where those led the windows.
Each model sees the surfaces cropped to its own condition side, so models of trn-synthetic
(41 × 41) and trn-loop (65 × 65) fly the same matches. The filter's proposal carries a
lost-track hypothesis (:attr:`FilterSettings.lost_probability`), so a filter that drifted
while it saw no texture re-acquires from a fix its belief had ruled out.

Reported per model: fix and filter errors as CEP50, 90th / 95th percentile and RMSE, the
fraction of frames beyond three times the best model's median, lost track, the filter's NEES
and 95%-ellipse coverage, the windows' true offsets, the frames to re-acquire after each
textureless stretch and the re-acquisition events, and the time per frame of the likelihood
and of the whole filter update on one core. Other per-frame fixes (:data:`FRAME_FIXES`:
``gtsam``, Levenberg–Marquardt on GTSAM factors) can fix each frame from the same matches,
beside the grid fix.
"""

__all__ = [
    "FILTERS",
    "FRAME_FIXES",
    "FilterSettings",
    "FlightRun",
    "flight_table",
    "fly",
    "fly_model",
    "split_estimators",
    "summarise",
]

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import zoo
from zoo.core.claim import claim
from zoo.core.files import write_json
from zoo.core.machine import describe_machine
from zoo.errors import InputError
from zoo.estimators.ekf import RobustKalmanFilter
from zoo.estimators.fix import FixSearch, frame_fix
from zoo.estimators.gaussian_sum import GaussianSumFilter
from zoo.estimators.landmark_mixtures import check_params, landmark_mixtures
from zoo.estimators.likelihood import (
    FrameLikelihood,
    LandmarkLikelihood,
    check_unfamiliar_power,
)
from zoo.estimators.navigation import (
    consistency,
    error_summary,
    lost_episodes,
    radial_errors,
    reacquisition,
    textureless_stretches,
)
from zoo.estimators.particle_filter import ParticleFilter
from zoo.runtime import DensityModel
from zoo.trn import training_offsets_caveat
from zoo.trn.flight import Flight, Observation
from zoo.trn.flight_recipe import FlightRecipe, load_flight_recipe

FLIGHT_FORMAT = "aleatoric-zoo/flight/2"

TEXTURE_INLIERS = 2
r"""The fewest inlier matches of a frame that sees texture enough to fix the position."""

STRETCH_FRAMES = 3
r"""The fewest consecutive frames short of texture that make a textureless stretch."""

SUPPORT_PX = 1.0
r"""How close a landmark's own position fix must lie to the frame's fix to support it."""

REACQUIRED_PX = 1.0
r"""The filter error within which a filter has re-acquired after a textureless stretch."""

UNFAMILIAR_POWER = 0.5
r"""The power :math:`\beta` of landmarks beyond the model's unfamiliarity threshold
(:class:`~zoo.estimators.LandmarkLikelihood`); 1 tempers none. Measured with the shipped
models (``benchmarks/flight.py --unfamiliar-power``, ``benchmarks/tempering.py``): on the
benchmark flight the loop gmm's filter CEP50 is 0.0309 px at 0.5 and 0.0310 at 1, coverage
90.8% both; on the stress suite CEP50 moves by -2.0% to +2.2% and coverage by -0.2 to +1.3
points; 0.25, 0.1 and a lower threshold (the validation 95th percentile) do no better."""


@dataclass(frozen=True)
class FilterSettings:
    r"""The filters every model flies with: the particle filter, and the Gaussian-sum
    filter's cap.

    Arguments:
        particles: The number of particles :math:`N`.
        resample_threshold: Resample when the effective sample size falls below this
            fraction of :math:`N`.
        roughening: Gordon's roughening constant: after a resample, jitter of standard
            deviation ``roughening`` times the particles' spread times :math:`N^{-1/2}`.
        stages: Likelihood tempering stages per update (1: the plain Bayes update).
        proposal_fraction: The fraction of particles drawn about the frame's fix rather than
            from the prior (:meth:`~zoo.estimators.ParticleFilter.propose`); 0 for a plain
            bootstrap filter.
        proposal_std: The standard deviation per axis of those draws, in pixels.
        lost_probability: The prior probability :math:`\rho` a frame gives the hypothesis
            that the filter has lost track and the camera is anywhere in the fix's search
            square: the lost-track density of :meth:`~zoo.estimators.ParticleFilter.propose`
            is :math:`\rho / (2r)^2` for the search radius :math:`r`, so the filter re-acquires
            from a fix its belief rules out; 0 turns it off.
        reacquire_support: The fewest landmarks whose own position fixes (where each one's
            residual is zero) lie within :data:`SUPPORT_PX` of the frame's fix for the
            hypothesis to be weighed: a fix that one or two false matches agree on, as over
            water, is no evidence that the filter is lost.
        seed: Seed of the filter's own randomness (initial particles, process noise,
            resampling).
        components: The Gaussian-sum filter's cap :math:`M` on its components after each
            landmark (:data:`FILTERS`).
        frame_error: The standard deviation per axis, in pixels, of the error a frame's
            landmarks share, which the Gaussian filters of :data:`FILTERS` model
            (:mod:`zoo.estimators.frame_error`); 0 for independent landmarks. 0.02 px was
            chosen on the benchmark recipe's own seed (7373, which the benchmark's seeds leave
            out) as the value at which the gmm's Gaussian-sum filter has a mean NEES of 2.
        unfamiliar_power: The power :math:`\beta \in (0, 1]` of each landmark whose surface
            the model finds unfamiliar (beyond its export's unfamiliarity threshold): the
            particle filter and the fix raise its density to :math:`\beta`, the Gaussian
            filters divide its Gaussians' covariances by :math:`\beta`; 1 tempers none
            (:data:`UNFAMILIAR_POWER`).
    """

    particles: int = 1000
    resample_threshold: float = 0.5
    roughening: float = 0.2
    stages: int = 1
    proposal_fraction: float = 0.2
    proposal_std: float = 0.1
    lost_probability: float = 1e-3
    reacquire_support: int = 3
    seed: int = 0
    components: int = 8
    frame_error: float = 0.02
    unfamiliar_power: float = UNFAMILIAR_POWER

    def __post_init__(self) -> None:
        if self.particles < 10:
            raise InputError(
                f"a particle filter needs at least 10 particles, got {self.particles}"
            )
        if not 0 <= self.proposal_fraction < 1 or not self.proposal_std > 0:
            raise InputError("the proposal fraction must be in [0, 1) and its std positive")
        if not 0 <= self.lost_probability < 1:
            raise InputError(
                f"the lost-track probability must be in [0, 1), got {self.lost_probability}"
            )
        if self.components < 1:
            raise InputError(
                f"the Gaussian-sum filter needs a component cap of at least 1, got "
                f"{self.components}"
            )
        if not self.frame_error >= 0:
            raise InputError(
                f"the frame's shared error must be at least 0 px, got {self.frame_error}"
            )
        check_unfamiliar_power(self.unfamiliar_power)
        if self.reacquire_support < 1:
            raise InputError(
                f"the re-acquisition support must be at least 1, got {self.reacquire_support}"
            )


@dataclass
class FlightRun:
    r"""One estimator's flight: per frame the filter's prediction (where it placed the search
    windows), its estimate and covariance, the fix, the landmarks matched and how many of them
    were not inliers, the times in milliseconds of encoding the surfaces, of the likelihood
    calls, of the filter's update (prediction, proposal and update) and of the fix, whether
    the filter resampled, and the posterior probability that it had lost track
    (:attr:`FilterSettings.lost_probability`; above 1/2, the frame re-acquired from its fix);
    the fraction of the frame's landmarks beyond the model's unfamiliarity threshold (NaN for
    a model without the score); and by name the positions and milliseconds of the other
    per-frame fixes flown. A frame without landmarks keeps the prediction as every
    estimate."""

    prediction: np.ndarray
    filter_estimate: np.ndarray
    filter_covariance: np.ndarray
    fix: np.ndarray
    landmarks: np.ndarray
    non_inliers: np.ndarray
    encode_ms: np.ndarray
    likelihood_ms: np.ndarray
    update_ms: np.ndarray
    fix_ms: np.ndarray
    resampled: np.ndarray
    lost_mass: np.ndarray
    unfamiliar: np.ndarray
    other_fixes: dict[str, np.ndarray] = field(default_factory=dict)
    other_fix_ms: dict[str, np.ndarray] = field(default_factory=dict)


FrameFixer = Callable[[Observation], np.ndarray]
r"""A per-frame fix: the camera position from a frame's matches (at least one)."""


def _gtsam_fixer(model: DensityModel) -> FrameFixer:
    from zoo.estimators import gtsam

    gtsam.check_model(model)

    def fix(observation: Observation) -> np.ndarray:
        return gtsam.landmark_fix(
            model, observation.conditions, observation.landmarks, observation.matches
        ).position

    return fix


FRAME_FIXES: dict[str, Callable[[DensityModel], FrameFixer]] = {"gtsam": _gtsam_fixer}
r"""The other per-frame fixes by name, each made for a model; making one checks that it can
be: ``gtsam`` needs the extra and a model with a ``params`` graph of Gaussians."""


def frame_fixers(model: DensityModel, names: Sequence[str]) -> dict[str, FrameFixer]:
    r"""The per-frame fixes ``names`` of :data:`FRAME_FIXES` for a model.

    Raises:
        InputError: A name is not one of them, its extra is not installed, or the model
            does not suit it.
    """
    fixes, filters = split_estimators(names)
    if filters:
        raise InputError(f"{', '.join(filters)} is a filter, not a per-frame fix")
    return {name: FRAME_FIXES[name](model) for name in fixes}


class _Timed:
    r"""A frame's likelihood as the filter calls it, with the seconds spent in it and its
    values at the particles of the first call, which the update reweights before any
    resample."""

    def __init__(self, likelihood: FrameLikelihood) -> None:
        self.likelihood, self.seconds = likelihood, 0.0
        self.first: np.ndarray | None = None

    def __call__(self, particles: np.ndarray) -> np.ndarray:
        started = time.perf_counter()
        values = self.likelihood(particles)
        self.seconds += time.perf_counter() - started
        if self.first is None:
            self.first = values
        return values


def _support(observation: Observation, position: np.ndarray) -> int:
    r"""How many of a frame's landmarks put the camera within :data:`SUPPORT_PX` of
    ``position`` by their own match alone (:math:`m_l - z_l`)."""
    own = observation.landmarks - observation.matches
    return int((np.hypot(*(own - position).T) <= SUPPORT_PX).sum())


def _lost_mass(log_weights: np.ndarray, log_likelihood: np.ndarray, lost: np.ndarray) -> float:
    r"""The posterior probability of the lost-track hypothesis: the particles' shares of it,
    weighted by their posterior weights."""
    posterior = log_weights + log_likelihood
    finite = np.isfinite(posterior)
    if not finite.any():
        return 0.0
    weights = np.exp(posterior - posterior[finite].max())
    return float(weights @ lost / weights.sum())


def _process_covariance(flight: Flight) -> np.ndarray:
    r"""The filter's process noise per frame: the odometry's white noise and the spread of its
    bias, which the filter does not estimate and so must absorb as noise."""
    odometry = flight.recipe.odometry
    variance = odometry.noise**2 + odometry.bias**2 + odometry.bias_walk**2
    return np.eye(2) * variance


FILTERS = ("gsf", "ekf")
r"""The filters a model can fly with beside the particle filter, each in a loop of its own:
``gsf``, the Gaussian-sum filter (:class:`~zoo.estimators.gaussian_sum.GaussianSumFilter`),
and ``ekf``, the Kalman filter robustified by the background's weight
(:class:`~zoo.estimators.ekf.RobustKalmanFilter`); both take a model's ``params``."""


def split_estimators(names: Sequence[str]) -> tuple[list[str], list[str]]:
    r"""The names of ``zoo fly --estimator`` as other per-frame fixes (:data:`FRAME_FIXES`)
    and filters (:data:`FILTERS`), each once.

    Raises:
        InputError: A name that is neither.
    """
    unknown = sorted(set(names) - set(FRAME_FIXES) - set(FILTERS))
    if unknown:
        known = ", ".join([*FILTERS, *FRAME_FIXES])
        raise InputError(f"no estimator {', '.join(unknown)}; estimators: {known}")
    names = list(dict.fromkeys(names))
    return [n for n in names if n in FRAME_FIXES], [n for n in names if n in FILTERS]


@dataclass
class _Update:
    resampled: bool
    lost_mass: float
    likelihood_seconds: float


class _Loop:
    r"""A filter as the loop drives it: its belief's moments, and the odometry's prediction."""

    filter: Any

    @property
    def mean(self) -> np.ndarray:
        return self.filter.mean

    @property
    def covariance(self) -> np.ndarray:
        return self.filter.covariance

    def predict(self, delta: np.ndarray, process: np.ndarray) -> None:
        self.filter.predict(delta, process)


class _ParticleLoop(_Loop):
    r"""The particle filter as the loop drives it: a proposal about the frame's fix with the
    lost-track hypothesis, then the update by the frame's likelihood."""

    def __init__(self, flight: Flight, settings: FilterSettings, search: FixSearch) -> None:
        self.settings = settings
        self.filter = ParticleFilter.from_gaussian(
            flight.start,
            np.eye(2) * flight.start_std**2,
            settings.particles,
            np.random.default_rng(settings.seed),
            resample_threshold=settings.resample_threshold,
            roughening=settings.roughening,
            max_stages=settings.stages,
        )
        self.proposal = np.eye(2) * settings.proposal_std**2
        self.lost_density = settings.lost_probability / (2 * search.radius) ** 2

    def update(
        self, observation: Observation, frame_likelihood: FrameLikelihood, fix: Any
    ) -> _Update:
        settings, pf = self.settings, self.filter
        lost = np.zeros(pf.n)
        if settings.proposal_fraction > 0 and np.isfinite(fix.log_likelihood):
            supported = _support(observation, fix.position) >= settings.reacquire_support
            lost = pf.propose(
                fix.position,
                self.proposal,
                settings.proposal_fraction,
                self.lost_density if supported else 0.0,
            )
        log_weights = pf.log_weights
        timed = _Timed(frame_likelihood)
        resampled = pf.update(timed).resampled
        return _Update(resampled, _lost_mass(log_weights, timed.first, lost), timed.seconds)


class _GaussianLoop(_Loop):
    r"""The Gaussian-sum filter or the robust Kalman filter as the loop drives it: the
    landmarks' mixtures from one ``params`` call, and for the Gaussian sum the lost-track
    hypothesis, a Gaussian of the search square's spread about the prediction, mixed in when
    the frame's fix is supported."""

    def __init__(
        self,
        kind: str,
        model: DensityModel,
        flight: Flight,
        settings: FilterSettings,
        search: FixSearch,
    ) -> None:
        self.kind, self.model, self.settings = kind, model, settings
        start = np.eye(2) * flight.start_std**2
        self.filter = (
            GaussianSumFilter.from_gaussian(flight.start, start, settings.components)
            if kind == "gsf"
            else RobustKalmanFilter(flight.start, start)
        )
        # A uniform over the search square, by its moments.
        self.lost_covariance = np.eye(2) * (2 * search.radius) ** 2 / 12
        self.frame_covariance = (
            np.eye(2) * settings.frame_error**2 if settings.frame_error > 0 else None
        )

    def update(
        self, observation: Observation, frame_likelihood: FrameLikelihood, fix: Any
    ) -> _Update:
        started = time.perf_counter()
        mixtures = landmark_mixtures(
            self.model, observation.conditions, observation.landmarks, observation.matches
        )
        if frame_likelihood.unfamiliar is not None:
            mixtures = mixtures.tempered(
                frame_likelihood.unfamiliar, self.settings.unfamiliar_power
            )
        seconds = time.perf_counter() - started
        settings = self.settings
        if self.kind == "ekf":
            self.filter.update(mixtures, self.frame_covariance)
            return _Update(False, 0.0, seconds)
        if (
            settings.lost_probability > 0
            and np.isfinite(fix.log_likelihood)
            and _support(observation, fix.position) >= settings.reacquire_support
        ):
            self.filter.add(settings.lost_probability, self.filter.mean, self.lost_covariance)
        self.filter.update(mixtures, self.frame_covariance)
        lost_mass = self.filter.lost_mass
        self.filter.lost[:] = 0.0
        return _Update(False, lost_mass, seconds)


def fly_model(
    flight: Flight,
    model: DensityModel,
    settings: FilterSettings,
    search: FixSearch,
    advance: Callable[[], None] | None = None,
    estimators: Sequence[str] = (),
    filter: str = "particle",
) -> FlightRun:
    r"""Flies one model's closed loop over a flight.

    Arguments:
        flight: The flight.
        model: The exported density of the landmark matches.
        settings: The filters' settings.
        search: The per-frame fix's search.
        advance: Called after each frame (a progress bar).
        estimators: Other per-frame fixes (:data:`FRAME_FIXES`) to fix each frame with, from
            the same matches; they do not steer the flight.
        filter: The filter that steers the loop: ``particle``, or one of :data:`FILTERS`.

    Raises:
        InputError: An estimator that does not exist or does not suit the model, or a
            filter of :data:`FILTERS` for a model without a ``params`` graph.
    """
    likelihood = LandmarkLikelihood(model, settings.unfamiliar_power)
    fixers = frame_fixers(model, estimators)
    likelihood.check_surfaces()
    if filter == "particle":
        loop: _Loop = _ParticleLoop(flight, settings, search)
    else:
        check_params(model)
        loop = _GaussianLoop(filter, model, flight, settings, search)
    process = _process_covariance(flight)
    frames = len(flight.truth)
    run = FlightRun(
        prediction=np.zeros((frames, 2)),
        filter_estimate=np.zeros((frames, 2)),
        filter_covariance=np.zeros((frames, 2, 2)),
        fix=np.zeros((frames, 2)),
        landmarks=np.zeros(frames, dtype=np.int64),
        non_inliers=np.zeros(frames, dtype=np.int64),
        encode_ms=np.zeros(frames),
        likelihood_ms=np.zeros(frames),
        update_ms=np.zeros(frames),
        fix_ms=np.zeros(frames),
        resampled=np.zeros(frames, dtype=bool),
        lost_mass=np.zeros(frames),
        unfamiliar=np.full(frames, np.nan),
        other_fixes={name: np.zeros((frames, 2)) for name in fixers},
        other_fix_ms={name: np.zeros(frames) for name in fixers},
    )
    for frame in range(frames):
        started = time.perf_counter()
        if frame > 0:
            loop.predict(flight.odometry[frame - 1], process)
        predicted = loop.mean
        predicting = time.perf_counter() - started
        # Simulating the camera's view is the world's time, not the estimator's.
        observation = flight.observe(frame, predicted, likelihood.condition_size)
        run.prediction[frame] = predicted
        run.filter_estimate[frame], run.fix[frame] = predicted, predicted
        for name in fixers:
            run.other_fixes[name][frame] = predicted
        run.landmarks[frame] = len(observation.landmarks)
        run.non_inliers[frame] = int((observation.match_class != 0).sum())
        if len(observation.landmarks) > 0:
            started = time.perf_counter()
            frame_likelihood = likelihood.frame(
                observation.conditions, observation.landmarks, observation.matches
            )
            encoded = time.perf_counter()
            fix = frame_fix(frame_likelihood, predicted, search)
            fixed = time.perf_counter()
            update = loop.update(observation, frame_likelihood, fix)
            finished = time.perf_counter()
            run.resampled[frame], run.lost_mass[frame] = update.resampled, update.lost_mass
            run.unfamiliar[frame] = frame_likelihood.unfamiliar_fraction
            run.encode_ms[frame] = (encoded - started) * 1e3
            run.fix_ms[frame] = (fixed - encoded) * 1e3
            run.update_ms[frame] = (predicting + finished - fixed) * 1e3
            run.likelihood_ms[frame] = update.likelihood_seconds * 1e3
            run.filter_estimate[frame], run.fix[frame] = loop.mean, fix.position
            for name, fixer in fixers.items():
                started = time.perf_counter()
                run.other_fixes[name][frame] = fixer(observation)
                run.other_fix_ms[name][frame] = (time.perf_counter() - started) * 1e3
        run.filter_covariance[frame] = loop.covariance
        if advance is not None:
            advance()
    return run


def _fraction(values: np.ndarray) -> dict[str, float] | None:
    r"""The mean and largest per-frame fraction of unfamiliar landmarks over the frames with
    landmarks, and how many of those frames flag any; ``None`` for a model without the
    score."""
    seen = values[np.isfinite(values)]
    if not seen.size:
        return None
    return {
        "mean": float(seen.mean()),
        "max": float(seen.max()),
        "frames_any": int((seen > 0).sum()),
    }


def _times(values: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90))}


def summarise(
    flight: Flight, runs: dict[str, FlightRun], settings: FilterSettings, search: FixSearch
) -> dict[str, Any]:
    r"""The flight's results: per model the fix's and the filter's errors, lost track,
    consistency and times, the other per-frame fixes' errors, times and distances from the
    grid fix, and dead reckoning's errors, with the per-frame series.

    Lost track means a filter error beyond the search radius: the truth then lies outside
    every search window, and no match can be right. The prediction's offsets from the truth
    are the true offsets of every search window the loop placed. After each textureless
    stretch (at least :data:`STRETCH_FRAMES` frames of fewer than :data:`TEXTURE_INLIERS`
    inlier matches) the filter has re-acquired at the first frame within
    :data:`REACQUIRED_PX` of the truth (:func:`~zoo.estimators.navigation.reacquisition`); a
    re-acquisition event is a frame whose update gave the lost-track hypothesis more than half
    the posterior (:attr:`FilterSettings.lost_probability`).
    """
    truth = flight.truth
    dead_reckoning = radial_errors(flight.dead_reckoning, truth)
    errors = {
        name: (radial_errors(run.fix, truth), radial_errors(run.filter_estimate, truth))
        for name, run in runs.items()
    }
    best_fix = min(float(np.median(fix)) for fix, _ in errors.values())
    best_filter = min(float(np.median(filtered)) for _, filtered in errors.values())
    radius = search.radius
    models: dict[str, Any] = {}
    for name, run in runs.items():
        fix, filtered = errors[name]
        offsets = np.abs(run.prediction - truth).max(axis=1)
        inliers = run.landmarks - run.non_inliers
        stretches = textureless_stretches(inliers, TEXTURE_INLIERS, STRETCH_FRAMES)
        events = np.flatnonzero(run.lost_mass > 0.5)
        models[name] = {
            "fix": error_summary(fix, best_fix),
            "filter": {
                **error_summary(filtered, best_filter),
                "lost_frames": int((filtered > radius).sum()),
                "lost_episodes": lost_episodes(filtered, radius),
                **consistency(run.filter_estimate, run.filter_covariance, truth),
                "resampled_frames": int(run.resampled.sum()),
            },
            "window_offset": {
                "median": float(np.median(offsets)),
                "p99": float(np.percentile(offsets, 99)),
                "max": float(offsets.max()),
                "beyond_search_radius": int((offsets > radius).sum()),
            },
            "textureless": reacquisition(filtered, stretches, REACQUIRED_PX),
            "reacquisitions": [
                {
                    "frame": int(frame),
                    "lost_mass": float(run.lost_mass[frame]),
                    "predicted_error": float(np.hypot(*(run.prediction[frame] - truth[frame]))),
                    "filter_error": float(filtered[frame]),
                }
                for frame in events
            ],
            "time_ms": {
                "encode": _times(run.encode_ms),
                "likelihood": _times(run.likelihood_ms),
                "update": _times(run.update_ms),
                "fix": _times(run.fix_ms),
                "frame": _times(run.encode_ms + run.fix_ms + run.update_ms),
            },
            "other_fixes": {
                other: {
                    **error_summary(radial_errors(position, truth), best_fix),
                    "time_ms": _times(run.other_fix_ms[other]),
                    "from_grid_fix": _times(radial_errors(position, run.fix)),
                    "series": radial_errors(position, truth).round(4).tolist(),
                }
                for other, position in run.other_fixes.items()
            },
            "landmarks_per_frame": float(run.landmarks.mean()),
            "unfamiliar_fraction": _fraction(run.unfamiliar),
            "non_inlier_fraction": float(run.non_inliers.sum() / max(run.landmarks.sum(), 1)),
            "series": {
                "fix_error": fix.round(4).tolist(),
                "filter_error": filtered.round(4).tolist(),
                "filter_estimate": run.filter_estimate.round(3).tolist(),
                "window_offset": offsets.round(4).tolist(),
                "inliers": inliers.tolist(),
                "unfamiliar": [
                    None if np.isnan(v) else round(float(v), 4) for v in run.unfamiliar
                ],
            },
        }
    return {
        "format": FLIGHT_FORMAT,
        "flight": flight.recipe.name,
        "frames": len(truth),
        "map_shape": list(flight.map.reference.shape),
        "lost_radius_px": radius,
        "filter": asdict(settings),
        "fix_search": asdict(search),
        "aleatoric-zoo": zoo.__version__,
        "machine": describe_machine(),
        "dead_reckoning": {
            **error_summary(dead_reckoning),
            "series": dead_reckoning.round(4).tolist(),
        },
        "models": models,
        "truth": truth.round(3).tolist(),
        "dead_reckoning_track": flight.dead_reckoning.round(3).tolist(),
    }


def _load_models(
    folders: Sequence[str | Path], estimators: Sequence[str]
) -> dict[str, DensityModel]:
    r"""The models by name (their model ids), each checked to take re-centred surfaces and to
    suit the other per-frame fixes and the filters."""
    if not folders:
        raise InputError("give at least one --model export folder or registry name")
    fixes, filters = split_estimators(estimators)
    models: dict[str, DensityModel] = {}
    for folder in folders:
        model = DensityModel.load(folder)
        if filters:
            check_params(model)
        LandmarkLikelihood(model).check_surfaces()
        frame_fixers(model, fixes)
        if model.model_id in models:
            raise InputError(f"two --model folders hold {model.model_id}; give each once")
        models[model.model_id] = model
    return models


def offset_warnings(models: dict[str, DensityModel], radius: float) -> list[str]:
    r"""A line per model whose training offsets fall short of the flight's search radius: in
    the loop its windows may be placed that far from the truth, where the model has seen no
    surface."""
    lines = []
    for name, model in models.items():
        geometry = model.manifest.get("dataset", {}).get("geometry") or {}
        caveat = training_offsets_caveat(geometry, radius)
        if caveat is not None:
            lines.append(f"{name} was {caveat}")
    return lines


def fly(
    recipe: Path,
    models: Sequence[str | Path],
    out: Path | None = None,
    settings: FilterSettings | None = None,
    search: FixSearch | None = None,
    progress: bool = True,
    estimators: Sequence[str] = (),
) -> dict[str, Any]:
    r"""Flies every model over a flight and writes ``flight.json`` and its figures.

    Arguments:
        recipe: A flight recipe (``flights/*.toml``).
        models: Export folders or registry names (:meth:`DensityModel.load`) of
            :math:`K = 2` densities of re-centred similarity surfaces, each flown with the
            matches' surfaces cropped to its own condition side. One trained on smaller
            offsets than the search radius gets a warning.
        out: The folder for ``flight.json``, ``tracks.png``, ``errors.png`` and ``cdf.png``;
            defaults to ``runs/fly.<flight name>``. Files there are replaced only once the
            whole flight has flown.
        settings: The particle filter's settings.
        search: The per-frame fix's search; its radius defaults to the matcher's search range.
        progress: Whether to show a progress bar.
        estimators: Other per-frame fixes (:data:`FRAME_FIXES`) to fix each frame with, and
            filters (:data:`FILTERS`) to fly every model with beside the particle filter, each
            in its own loop, as the run ``<model id> · <filter>``.

    Returns:
        The results, as written to ``flight.json``.

    Raises:
        InputError: A bad recipe, a map image that cannot be used, an export folder that
            cannot be loaded or fails its checksum, a model whose ``K`` or condition shape
            is not that of re-centred surfaces, or an estimator that does not exist, is not
            installed or does not suit a model (a filter of :data:`FILTERS` for a model
            without a ``params`` graph).
    """
    settings = FilterSettings() if settings is None else settings
    flight_recipe = load_flight_recipe(Path(recipe))
    matcher = flight_recipe.camera.matcher
    loaded = _load_models(models, estimators)
    search = FixSearch.for_matcher(matcher) if search is None else search
    for line in offset_warnings(loaded, search.radius):
        warnings.warn(line, stacklevel=2)
    out = Path("runs") / f"fly.{flight_recipe.name}" if out is None else Path(out)
    with claim(out, "zoo fly"):
        return _fly(flight_recipe, loaded, settings, search, out, estimators, progress)


def _fly(
    flight_recipe: FlightRecipe,
    loaded: dict[str, Any],
    settings: FilterSettings,
    search: FixSearch,
    out: Path,
    estimators: Sequence[str],
    progress: bool,
) -> dict[str, Any]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from zoo.estimators.flight_plots import plot_flight

    flight = Flight.from_recipe(flight_recipe)
    fixes, filters = split_estimators(estimators)
    runs = {}
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn())
    with Progress(*columns, disable=not progress, transient=True) as bar:
        for name, model in loaded.items():
            for kind in ("particle", *filters):
                key = name if kind == "particle" else f"{name} · {kind}"
                task = bar.add_task(f"{flight_recipe.name}: {key}", total=len(flight.truth))
                runs[key] = fly_model(
                    flight,
                    model,
                    settings,
                    search,
                    lambda task=task: bar.advance(task),
                    fixes if kind == "particle" else (),
                    kind,
                )
    results = {**summarise(flight, runs, settings, search), "out": str(out)}
    plot_flight(flight, results, out)
    write_json(out / "flight.json", results)
    return results


def flight_table(results: dict[str, Any]) -> Any:
    r"""A :class:`rich.table.Table` of a flight's results, a row per model, per other fix of
    a model (its fix error and time) and dead reckoning; ``flight.json`` holds the rest
    (percentiles, RMSE, NEES, each time)."""
    from rich.table import Table

    table = Table(title=f"{results['flight']}: {results['frames']} frames, errors in px")
    columns = (
        "model",
        "fix CEP50",
        "filter CEP50",
        "filter p90",
        "lost",
        "95% cover",
        "unfamiliar",
        "ms",
    )
    for column in columns:
        justify = "left" if column == "model" else "right"
        table.add_column(column, justify=justify, no_wrap=column == "model")
    for name, model in results["models"].items():
        fix, filtered = model["fix"], model["filter"]
        table.add_row(
            name,
            f"{fix['cep50']:.3f}",
            f"{filtered['cep50']:.3f}",
            f"{filtered['p90']:.3f}",
            str(filtered["lost_episodes"]),
            f"{filtered['coverage_95']:.0%}",
            ""
            if model["unfamiliar_fraction"] is None
            else f"{model['unfamiliar_fraction']['mean']:.0%}",
            f"{model['time_ms']['frame']['median']:.1f}",
        )
        for other, fixed in model["other_fixes"].items():
            time_ms = f"{fixed['time_ms']['median']:.1f}"
            table.add_row(f"{name} · {other}", f"{fixed['cep50']:.3f}", *[""] * 5, time_ms)
    dead = results["dead_reckoning"]
    table.add_row("dead reckoning", "", f"{dead['cep50']:.2f}", f"{dead['p90']:.2f}", *[""] * 4)
    return table
