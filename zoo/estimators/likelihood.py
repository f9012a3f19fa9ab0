r"""The likelihood of a frame's landmark matches under position hypotheses, from a learned density.

A TRN frame matches :math:`L` landmarks of known map positions :math:`m_l`; landmark :math:`l`
is found at image location :math:`z_l` with similarity surface :math:`x_l`. A nadir camera at
map position :math:`h` sees :math:`m_l` at :math:`m_l - h` (camera coordinates, one map pixel
per image pixel), so the residual of the match under hypothesis :math:`h` is

.. math:: \epsilon_l(h) = (m_l - h) - z_l,

predicted minus matched: the dataset's true minus matched at the true position. With the
matches independent given their surfaces, the frame's log likelihood is

.. math:: \log L(h) = \sum_{l=1}^L \log p(\epsilon_l(h) \mid x_l).

Every landmark's residual shifts by the same :math:`-h`, so a frame is a sum of shifted log
densities: a point-mass filter's grid (Bergman et al., 1997) or a particle filter's weights.

References:
    | Deep Modeling of Non-Gaussian Aleatoric Uncertainty (Acharya et al., 2025)
    | Recursive Bayesian Estimation: Navigation and Tracking Applications (Bergman, 1999)
"""

__all__ = [
    "FrameLikelihood",
    "LandmarkLikelihood",
    "check_unfamiliar_power",
    "informative_sum",
    "require_encoded",
]

import numpy as np

from zoo.errors import InputError
from zoo.runtime import DensityModel

K = 2
r"""Image residuals are two-dimensional: row, then column."""

GRAPHS = ("encode", "encoded_set_log_prob")
r"""The graphs a landmark likelihood runs: each surface encoded once per frame, then scored."""


class LandmarkLikelihood:
    r"""Scores position hypotheses against landmark matches with an exported density.

    :meth:`frame` encodes a frame's surfaces once; the :class:`FrameLikelihood` it returns
    scores any number of hypothesis sets against every landmark, one
    ``encoded_set_log_prob`` call per set. A flow is scored by its log density, never by
    sampling.

    Landmarks the model finds unfamiliar (an unfamiliarity score beyond the export's
    threshold, :meth:`zoo.runtime.DensityModel.unfamiliarity`) are tempered: their log
    density is multiplied by ``unfamiliar_power`` :math:`\beta`, so that a surface unlike
    the training data's weighs less than one the density knows. A model without the score (a
    fixed Gaussian, an export of an earlier format) tempers nothing.

    Arguments:
        model: An exported density of :math:`K = 2` pixel residuals, with ``encode`` and
            ``encoded_set_log_prob`` graphs.
        unfamiliar_power: :math:`\beta \in (0, 1]`; 1 tempers nothing.

    Raises:
        InputError: The model's residuals are not two-dimensional, or it lacks those graphs
            (an export from before they existed).

    Example:
        >>> likelihood = LandmarkLikelihood(DensityModel.load("export/gmm.trn-synthetic"))
        >>> frame = likelihood.frame(conditions, landmarks, matches)  # doctest: +SKIP
        >>> frame(particles)  # (N,)  # doctest: +SKIP
    """

    def __init__(self, model: DensityModel, unfamiliar_power: float = 1.0) -> None:
        if model.K != K:
            raise InputError(
                f"{model.model_id} models K = {model.K} residuals; landmark matches have K = 2"
            )
        check_unfamiliar_power(unfamiliar_power)
        require_encoded(model)
        self.model = model
        self.unfamiliar_power = unfamiliar_power
        self.judges = "encoded_unfamiliarity" in model.graphs

    def unfamiliar(self, features: np.ndarray) -> np.ndarray | None:
        r"""Which encoded surfaces :math:`(L, F)` lie beyond the model's unfamiliarity
        threshold :math:`(L,)`; ``None`` for a model without the score."""
        if not self.judges:
            return None
        return self.model.encoded_unfamiliarity(features) > self.model.unfamiliarity_threshold

    @property
    def condition_size(self) -> int:
        r"""The side :math:`C` of the re-centred surfaces the model takes: the flight crops its
        matches' surfaces to it (:meth:`zoo.estimators.Flight.observe`)."""
        return self.model.condition_shape[0]

    def check_surfaces(self) -> None:
        r"""Checks that the model takes similarity surfaces re-centred on their peaks: square
        conditions of an odd side, whose centre pixel is the peak.

        Raises:
            InputError: It takes conditions of another shape.
        """
        shape = self.model.condition_shape
        if len(shape) != 2 or shape[0] != shape[1] or shape[0] % 2 == 0 or shape[0] < 3:
            raise InputError(
                f"{self.model.model_id} takes {'×'.join(map(str, shape))} conditions, but "
                "landmark matches are surfaces re-centred on their peaks: square, of an odd "
                "side of at least 3"
            )

    @staticmethod
    def residuals(
        landmarks: np.ndarray, matches: np.ndarray, hypotheses: np.ndarray
    ) -> np.ndarray:
        r"""Residuals :math:`\epsilon_l(h) = (m_l - h) - z_l` :math:`(L, N, 2)`, float32.

        Arguments:
            landmarks: Map positions :math:`m_l` :math:`(L, 2)`.
            matches: Matched image locations :math:`z_l` :math:`(L, 2)`, camera coordinates.
            hypotheses: Camera positions :math:`h` :math:`(N, 2)` on the map.
        """
        anchor = np.asarray(landmarks, np.float64) - np.asarray(matches, np.float64)
        return (anchor[:, None, :] - np.asarray(hypotheses, np.float64)[None]).astype(np.float32)

    def frame(
        self, conditions: np.ndarray, landmarks: np.ndarray, matches: np.ndarray
    ) -> "FrameLikelihood":
        r"""A frame's likelihood, its surfaces encoded once.

        Arguments:
            conditions: The matches' surfaces :math:`(L, *C)`.
            landmarks: Map positions :math:`(L, 2)`.
            matches: Matched image locations :math:`(L, 2)`.
        """
        features = self.model.encode(conditions)
        return FrameLikelihood(self, features, landmarks, matches, self.unfamiliar(features))


class FrameLikelihood:
    r"""One frame's :math:`\log L(h) = \sum_l \log p(\epsilon_l(h) \mid x_l)` as a function of
    the hypotheses, from the encoded surfaces: what a particle filter's update and a fix call.

    Use :meth:`LandmarkLikelihood.frame`.

    Arguments:
        likelihood: The landmark likelihood.
        features: The encoded surfaces :math:`(L, F)`.
        landmarks: Map positions :math:`(L, 2)`.
        matches: Matched image locations :math:`(L, 2)`.
        unfamiliar: Which landmarks are tempered :math:`(L,)`; ``None`` for none.
    """

    def __init__(
        self,
        likelihood: LandmarkLikelihood,
        features: np.ndarray,
        landmarks: np.ndarray,
        matches: np.ndarray,
        unfamiliar: np.ndarray | None = None,
    ) -> None:
        self.likelihood, self.features = likelihood, features
        self.landmarks, self.matches = landmarks, matches
        self.unfamiliar = unfamiliar
        power = likelihood.unfamiliar_power
        self.weights = (
            None
            if unfamiliar is None or power == 1.0 or not unfamiliar.any()
            else np.where(unfamiliar, power, 1.0)
        )

    @property
    def unfamiliar_fraction(self) -> float:
        r"""The fraction of the frame's landmarks beyond the unfamiliarity threshold; NaN for
        a model without the score."""
        return float("nan") if self.unfamiliar is None else float(self.unfamiliar.mean())

    def per_landmark(self, hypotheses: np.ndarray) -> np.ndarray:
        r"""Each landmark's log likelihood :math:`\log p(\epsilon_l(h) \mid x_l)` :math:`(L, N)`
        at hypotheses :math:`(N, 2)`."""
        residuals = self.likelihood.residuals(self.landmarks, self.matches, hypotheses)
        return self.likelihood.model.encoded_set_log_prob(self.features, residuals)

    def __call__(self, hypotheses: np.ndarray) -> np.ndarray:
        r"""The frame's log likelihood :math:`\log L(h)` :math:`(N,)`, float64, at hypotheses
        :math:`(N, 2)`.

        A landmark whose density is zero under every hypothesis (a bounded family's residual
        beyond its bounds everywhere) is left out (:func:`informative_sum`); an unfamiliar
        one's log density is multiplied by the likelihood's ``unfamiliar_power``.
        """
        return informative_sum(self.per_landmark(hypotheses), self.weights)


def check_unfamiliar_power(power: float) -> None:
    r"""Checks a power :math:`\beta` of unfamiliar landmarks: in :math:`(0, 1]`.

    Raises:
        InputError: It is not (NaN included).
    """
    if not 0 < power <= 1:
        raise InputError(f"the unfamiliar landmarks' power must be in (0, 1], got {power}")


def require_encoded(model: DensityModel) -> None:
    r"""Checks that a model has the :data:`GRAPHS` that encode conditions once and score them
    often.

    Raises:
        InputError: It lacks one (an export from before they existed).
    """
    missing = [graph for graph in GRAPHS if graph not in model.graphs]
    if missing:
        raise InputError(
            f"{model.folder} has no {' or '.join(missing)} graph; export the run again "
            "with zoo export --onnx"
        )


def informative_sum(terms: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    r"""The sum over landmarks of log likelihoods ``terms`` :math:`(L, N)`, float64
    :math:`(N,)`, each weighted by ``weights`` :math:`(L,)` if given, leaving out each
    landmark whose density is zero under all :math:`N` hypotheses: it says nothing about
    where the camera is, and would rule out every one."""
    informative = np.isfinite(terms).any(axis=1)
    if weights is None:
        return terms[informative].sum(axis=0, dtype=np.float64)
    kept = terms[informative].astype(np.float64)
    return (kept * weights[informative, None]).sum(axis=0)
