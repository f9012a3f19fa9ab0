r"""An export or a registry's model as a :class:`zoo.metrics.scoring.Scorer`, for ``zoo eval``
without torch."""

__all__ = ["ExportScorer"]

from collections.abc import Callable

import numpy as np

from zoo.metrics.scoring import ROWS_PER_PASS
from zoo.runtime.condition_range import MARGIN
from zoo.runtime.model import DensityModel


class ExportScorer:
    r"""An export folder or a registry's model, scored through :mod:`zoo.runtime`.

    Conditions beyond the training range are scored as any others; the metrics count them
    (``out_of_range_fraction``) and, where the export has an unfamiliarity score, the rows
    above its threshold (``unfamiliar_fraction``).

    Arguments:
        model: The runtime model.
    """

    def __init__(self, model: DensityModel) -> None:
        self.model = model
        manifest = model.manifest
        self.model_id = manifest["model_id"]
        self.family = manifest["family"]
        self.K = int(manifest["K"])
        self.condition_shape = tuple(manifest["condition_shape"])
        self.sample = self._sample if model.can_sample else None

    def log_prob(self, condition: np.ndarray, residual: np.ndarray) -> np.ndarray:
        parts = [
            self.model.log_prob(
                condition[start : start + ROWS_PER_PASS], residual[start : start + ROWS_PER_PASS]
            )
            for start in range(0, len(residual), ROWS_PER_PASS)
        ]
        return np.concatenate([np.empty(0), *parts]).astype(np.float64)

    def grid_log_prob(self, condition: np.ndarray, residual: np.ndarray) -> np.ndarray:
        return self.model.grid_log_prob(condition, residual).astype(np.float64)

    def _sample(self, condition: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.model.sample(condition, n, rng).astype(np.float64)

    def epistemic(self, samples: int, seed: int) -> Callable[[np.ndarray], np.ndarray] | None:
        if "epistemic" not in self.model.sessions:
            return None
        rng = np.random.default_rng(seed)
        rows = max(1, ROWS_PER_PASS // samples)

        def scores(condition: np.ndarray) -> np.ndarray:
            parts = [
                self.model.epistemic(condition[start : start + rows], samples, rng)
                for start in range(0, len(condition), rows)
            ]
            return np.concatenate([np.empty(0), *parts]).astype(np.float64)

        return scores

    def flags(self, condition: np.ndarray) -> dict[str, np.ndarray]:
        r"""Per row: whether its condition is beyond the training range, and above the
        unfamiliarity threshold where the export has a score."""
        flags: dict[str, np.ndarray] = {}
        if self.model.condition_range is not None:
            flags["out_of_range"] = self.model.out_of_range(condition) > MARGIN
        if "unfamiliarity" in self.model.sessions:
            threshold = self.model.unfamiliarity_threshold
            flags["unfamiliar"] = np.concatenate(
                [np.zeros(0, bool)]
                + [
                    self.model.unfamiliarity(condition[start : start + ROWS_PER_PASS]) > threshold
                    for start in range(0, len(condition), ROWS_PER_PASS)
                ]
            )
        return flags
