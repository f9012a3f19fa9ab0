r"""``zoo eval`` of a trained run: its torch model as a :class:`~zoo.metrics.scoring.Scorer`."""

__all__ = [
    "RunScorer",
    "epistemic_scores",
    "evaluate_run",
    "numpy_grid_log_prob",
    "numpy_log_prob",
    "numpy_sample",
    "split_log_prob",
]

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from zoo.core.claim import claim
from zoo.core.run_folder import load_config, trained_on
from zoo.data import Dataset
from zoo.errors import InputError
from zoo.metrics.sampled import DEFAULT_SAMPLES
from zoo.metrics.scoring import EPISTEMIC_SAMPLES, ROWS_PER_PASS, evaluate_scorer
from zoo.models import DensityModel
from zoo.training.checkpoint import load_model


def _tensor(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))


def numpy_log_prob(model: DensityModel) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    r"""The model's ``log_prob`` as a numpy function, the form :mod:`zoo.metrics` scores."""

    @torch.no_grad()
    def log_prob(condition: np.ndarray, residual: np.ndarray) -> np.ndarray:
        parts = [
            model.log_prob(
                _tensor(condition[start : start + ROWS_PER_PASS]),
                _tensor(residual[start : start + ROWS_PER_PASS]),
            )
            for start in range(0, len(residual), ROWS_PER_PASS)
        ]
        return torch.cat(parts).double().numpy()

    return log_prob


def numpy_grid_log_prob(model: DensityModel) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    r"""The model's ``grid_log_prob`` as a numpy function: conditions :math:`(C, *C_x)` and
    shared residuals :math:`(G, K)` to :math:`(C, G)`."""

    @torch.no_grad()
    def grid_log_prob(condition: np.ndarray, residual: np.ndarray) -> np.ndarray:
        return model.grid_log_prob(_tensor(condition), _tensor(residual)).double().numpy()

    return grid_log_prob


def numpy_sample(
    model: DensityModel,
) -> Callable[[np.ndarray, int, np.random.Generator], np.ndarray]:
    r"""The model's ``sample`` as a numpy function, each call seeded from the generator it is
    given."""

    @torch.no_grad()
    def sample(condition: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        generator = torch.Generator().manual_seed(int(rng.integers(2**63)))
        return model.sample(_tensor(condition), n, generator).double().numpy()

    return sample


@torch.no_grad()
def epistemic_scores(
    model: DensityModel, condition: np.ndarray, samples: int = EPISTEMIC_SAMPLES, seed: int = 0
) -> np.ndarray:
    r"""An ensemble's epistemic score (:meth:`zoo.models.Ensemble.epistemic`, the mutual
    information between member and residual) of every condition :math:`(N,)`, from
    ``samples`` residuals each drawn from the ensemble with a seeded generator.

    Raises:
        InputError: The model is not an ensemble.
    """
    if not hasattr(model, "epistemic"):
        raise InputError(f"the {model.family} family has no epistemic score: not an ensemble")
    return _epistemic(model, condition, samples, torch.Generator().manual_seed(seed))


@torch.no_grad()
def _epistemic(
    model: DensityModel, condition: np.ndarray, samples: int, generator: torch.Generator
) -> np.ndarray:
    # Every member scores every sample of every row: fewer rows per pass than log_prob's.
    rows = max(1, ROWS_PER_PASS // samples)
    parts = []
    for start in range(0, len(condition), rows):
        x = _tensor(condition[start : start + rows])
        parts.append(model.epistemic(x, model.sample(x, samples, generator)))
    return torch.cat(parts).double().numpy()


class RunScorer:
    r"""A run folder's model, scored through torch.

    Arguments:
        run: A folder written by ``zoo train`` or ``zoo ensemble``.
    """

    def __init__(self, run: Path) -> None:
        config = load_config(run)
        self.model = load_model(run)
        self.model_id = config["model_id"]
        self.family = config["family"]
        self.K = self.model.K
        self.condition_shape = tuple(self.model.spec.condition_shape)
        self.log_prob = numpy_log_prob(self.model)
        self.grid_log_prob = numpy_grid_log_prob(self.model)
        self.sample = numpy_sample(self.model)

    def epistemic(self, samples: int, seed: int) -> Callable[[np.ndarray], np.ndarray] | None:
        if not hasattr(self.model, "epistemic"):
            return None
        generator = torch.Generator().manual_seed(seed)
        return lambda condition: _epistemic(self.model, condition, samples, generator)


def evaluate_run(
    run: Path,
    data: str | Path | None = None,
    split: str = "test",
    json_path: Path | None = None,
    plots: bool = True,
    root: Path = Path("datasets"),
    calibration_bins: int | None = None,
    calibration_rows: int | None = None,
    samples: int = DEFAULT_SAMPLES,
    epistemic_samples: int = EPISTEMIC_SAMPLES,
) -> dict[str, Any]:
    r"""Scores a run folder on a split and writes ``metrics.json``, ``log_prob.npy`` (and
    PNGs) into it (:func:`zoo.metrics.scoring.evaluate_scorer`).

    Arguments:
        run: A folder written by ``zoo train``.
        data: The dataset to score on; defaults to the one the run was trained on.
        split: ``train``, ``val`` or ``test``.
        json_path: Another place to write the metrics to.
        plots: Write ``calibration.png`` and ``densities.png`` (K ≤ 2).
        root: Folder of datasets named by ``name@version``.
        calibration_bins: The bins per dimension of the calibration and the marginal distance.
        calibration_rows: The rows they score.
        samples: The model's draws per row behind their bin probabilities.
        epistemic_samples: An ensemble's draws per row behind its epistemic score.

    Raises:
        InputError: The run or dataset cannot be read, or they disagree in shape.
    """
    run = Path(run)
    config = load_config(run)
    dataset = Dataset.open(data if data is not None else trained_on(config), root)
    with claim(run, "zoo eval"):
        metrics, _ = evaluate_scorer(
            RunScorer(run), dataset, run, split, json_path, plots, calibration_bins,
            calibration_rows, samples, epistemic_samples,
        )  # fmt: skip
    return metrics


def split_log_prob(model: DensityModel, dataset: Dataset, split: str) -> np.ndarray:
    r"""The model's log-density of every row of a split, in order, read one shard at a time."""
    log_prob = numpy_log_prob(model)
    return np.concatenate(
        [
            log_prob(shard["condition"], shard["residual"])
            for shard in dataset.split(split).batches()
        ]
    )
