r"""Evaluation metrics: NLL with standard errors, Hellinger distances and calibration."""

__all__ = [
    "Grid",
    "GridLogProbFn",
    "LogProbFn",
    "SampleFn",
    "auroc",
    "calibration",
    "conditional_hellinger",
    "default_bins",
    "epistemic_summary",
    "evaluate",
    "grid_log_prob",
    "grid_true_log_prob",
    "hellinger",
    "marginal_hellinger",
    "nll_by_label",
    "nll_summary",
]

from zoo.metrics.calibration import calibration
from zoo.metrics.conditional import conditional_hellinger
from zoo.metrics.epistemic import auroc, epistemic_summary
from zoo.metrics.evaluate import evaluate
from zoo.metrics.grid import (
    Grid,
    GridLogProbFn,
    LogProbFn,
    default_bins,
    grid_log_prob,
    grid_true_log_prob,
)
from zoo.metrics.hellinger import hellinger
from zoo.metrics.marginal import marginal_hellinger
from zoo.metrics.nll import nll_by_label, nll_summary
from zoo.metrics.sampled import SampleFn
