r"""A Stone Soup measurement model whose likelihood is an exported density.

A measurement stacks :math:`L` measured locations :math:`z_l \in \mathbb{R}^K` (a TRN frame's
landmark matches; ``ndim_meas`` :math:`= L K`), each with its condition :math:`c_l` (its
similarity surface). For a state :math:`x` the model predicts :math:`h_l(x)` and scores the
residuals, predicted minus measured as in the datasets, with the learned density:

.. math:: \log p(z \mid x) = \sum_{l=1}^L \log p(h_l(x) - z_l \mid c_l).

Stone Soup's ``ParticleUpdater`` calls :meth:`LearnedMeasurementModel.logpdf` once per
measurement for all particles (``ParticleState.state_vector`` is :math:`(D, N)`), so the
conditions are encoded once, when the model is made, and each update is one onnxruntime call
for the :math:`L N` residuals. Put a frame's landmarks in one ``Detection``: a detection per
landmark would normalise and resample once per landmark.

References:
    | Stone Soup: announcement of beta release of an open-source framework for tracking and
    | state estimation (Barr et al., 2019) https://doi.org/10.1117/12.2518514
"""

__all__ = ["LearnedMeasurementModel"]

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from zoo.errors import InputError, MissingExtra
from zoo.estimators.likelihood import informative_sum, require_encoded
from zoo.runtime import DensityModel

try:
    from stonesoup.base import Property
    from stonesoup.models.measurement.base import MeasurementModel
    from stonesoup.types.array import StateVector, StateVectors
    from stonesoup.types.numeric import Probability
    from stonesoup.types.state import State
except ImportError:
    raise MissingExtra(__name__, "Stone Soup", "stonesoup") from None

Predict = Callable[[np.ndarray], np.ndarray]
r"""Maps the mapped state components :math:`(M, N)` of :math:`N` states to the predicted
measurements :math:`(L, N, K)`."""


class LearnedMeasurementModel(MeasurementModel):
    r"""A measurement model :math:`p(z \mid x) = \prod_l p(h_l(x) - z_l \mid c_l)` from an
    export folder.

    The measurement noise is :math:`z_l = h_l(x) - \epsilon_l`, so :meth:`rvs` draws
    :math:`-\epsilon_l` from the model's sampler and :meth:`function` with ``noise=True`` is
    a draw of the measurement.

    Arguments:
        ndim_state (int): The state's dimension :math:`D`.
        mapping (Sequence[int]): The state components :meth:`predict` takes, e.g. the
            position's.
        density (DensityModel | str | Path): A :class:`zoo.runtime.DensityModel`, its export
            folder or a registry name.
        conditions (np.ndarray): The measurements' conditions :math:`(L, *C)`, one per
            measured location.
        predict (Predict): The measurement function :data:`Predict`, vectorised over states.
        seed (int | None): Seed of :meth:`rvs`'s generator.

    Raises:
        InputError: The export cannot be loaded, lacks the ``encode`` graphs, or takes
            conditions of another shape.

    Example:
        >>> model = LearnedMeasurementModel.for_landmarks(  # doctest: +SKIP
        ...     "export/gmm.trn-synthetic", surfaces, landmarks)
        >>> detection = Detection(matches.reshape(-1, 1), measurement_model=model)
        >>> posterior = ParticleUpdater(None).update(SingleHypothesis(prediction, detection))
    """

    density: DensityModel = Property(
        doc="The exported density, its export folder, or a registry model's name."
    )
    conditions: np.ndarray = Property(doc="The measurements' conditions (L, *C).")
    predict: Predict = Property(doc="Mapped states (M, N) to predicted measurements (L, N, K).")
    seed: int | None = Property(default=None, doc="Seed of rvs' generator.")

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        if isinstance(self.density, str | Path):
            self.density = DensityModel.load(self.density)
        require_encoded(self.density)
        self._features = self.density.encode(self.conditions)
        self._rng = np.random.default_rng(self.seed)

    @classmethod
    def for_landmarks(
        cls,
        density: DensityModel | str | Path,
        conditions: np.ndarray,
        landmarks: np.ndarray,
        ndim_state: int = 2,
        mapping: Sequence[int] = (0, 1),
        seed: int | None = None,
    ) -> "LearnedMeasurementModel":
        r"""A TRN frame's model: a nadir camera at the state's position :math:`p` sees landmark
        :math:`m_l` at :math:`h_l(x) = m_l - p`, in camera coordinates of map pixels.

        Arguments:
            density: A :math:`K = 2` density of the matches, its export folder or a registry
                name.
            conditions: The matches' similarity surfaces :math:`(L, C, C)`.
            landmarks: The landmarks' map positions :math:`m_l` :math:`(L, 2)`.
            ndim_state: The state's dimension.
            mapping: The position's components in the state.
            seed: Seed of :meth:`rvs`'s generator.

        Raises:
            InputError: The landmarks are not :math:`(L, 2)` for the :math:`L` conditions, or
                the mapping does not pick two components.
        """
        landmarks = np.asarray(landmarks, dtype=np.float64)
        if landmarks.shape != (len(conditions), 2):
            raise InputError(
                f"landmarks must have shape ({len(conditions)}, 2) for the {len(conditions)} "
                f"conditions, got {landmarks.shape}"
            )
        if len(mapping) != 2:
            raise InputError(f"the mapping must pick the position's 2 components, got {mapping}")

        def nadir_camera(position: np.ndarray) -> np.ndarray:
            return landmarks[:, None, :] - position.T[None]

        return cls(
            ndim_state=ndim_state,
            mapping=tuple(mapping),
            density=density,
            conditions=conditions,
            predict=nadir_camera,
            seed=seed,
        )

    @property
    def ndim_meas(self) -> int:
        r"""The measurement's dimension :math:`L K`."""
        return len(self._features) * self.density.K

    def _predicted(self, state: State) -> np.ndarray:
        r"""The predicted measurements :math:`(L, N, K)` of the state's :math:`N` vectors."""
        vectors = np.asarray(state.state_vector, dtype=np.float64)
        predicted = np.asarray(self.predict(vectors[list(self.mapping)]), dtype=np.float64)
        shape = (len(self._features), vectors.shape[1], self.density.K)
        if predicted.shape != shape:
            raise InputError(f"predict must return shape {shape}, got {predicted.shape}")
        return predicted

    def _stack(self, values: np.ndarray) -> StateVector | StateVectors:
        r"""Per-measurement values :math:`(L, N, K)` as :math:`N` stacked vectors
        :math:`(L K, N)`."""
        stacked = values.transpose(0, 2, 1).reshape(self.ndim_meas, -1)
        return StateVector(stacked) if stacked.shape[1] == 1 else StateVectors(stacked)

    def function(
        self, state: State, noise: bool | np.ndarray = False, **kwargs: object
    ) -> StateVector | StateVectors:
        r"""The predicted measurement :math:`h(x)` :math:`(L K, N)`, plus noise if asked:
        ``True`` for a draw of :meth:`rvs` per state, or given noise :math:`(L K, N)`."""
        predicted = self._stack(self._predicted(state))
        if isinstance(noise, bool | np.bool_):
            if not noise:
                return predicted
            noise = self.rvs(num_samples=predicted.shape[1])
        return predicted + noise

    def rvs(self, num_samples: int = 1, **kwargs: object) -> StateVector | StateVectors:
        r"""Measurement noise :math:`-\epsilon_l \sim p(-\epsilon \mid c_l)` :math:`(L K, n)`
        from the model's sampler.

        Raises:
            InputError: The export has no sampler.
        """
        if not self.density.can_sample:
            raise InputError(f"the {self.density.family} export has no sampler to draw noise")
        samples = self.density.sample(self.conditions, num_samples, self._rng)
        return self._stack(-samples.astype(np.float64))

    def logpdf(self, state1: State, state2: State, **kwargs: object) -> float | np.ndarray:
        r"""The log likelihood :math:`\log p(z \mid x)` of the measurement ``state1`` under each
        of the :math:`N` state vectors of ``state2``: :math:`(N,)` float64, a float for one.

        A measurement whose density is zero under every state is left out, as by
        :func:`~zoo.estimators.likelihood.informative_sum`.

        Raises:
            InputError: The measurement is not :math:`L K` long.
        """
        measured = np.asarray(state1.state_vector, dtype=np.float64)
        if measured.shape != (self.ndim_meas, 1):
            raise InputError(
                f"the measurement must be {self.ndim_meas} long ({len(self._features)} "
                f"locations of {self.density.K}), got shape {measured.shape}"
            )
        measured = measured.reshape(len(self._features), 1, self.density.K)
        residuals = (self._predicted(state2) - measured).astype(np.float32)
        terms = self.density.encoded_set_log_prob(self._features, residuals)
        log_likelihood = informative_sum(terms)
        return float(log_likelihood[0]) if len(log_likelihood) == 1 else log_likelihood

    def pdf(self, state1: State, state2: State, **kwargs: object) -> Probability | np.ndarray:
        r"""The likelihood :math:`p(z \mid x)`, as Stone Soup's :class:`Probability`."""
        return Probability.from_log_ufunc(self.logpdf(state1, state2, **kwargs))
