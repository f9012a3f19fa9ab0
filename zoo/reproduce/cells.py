r"""The cells of the paper's Tables I and II: which family each row trains on which dataset, with
which settings, and the paper's value beside it."""

__all__ = [
    "PAPER",
    "TABLES",
    "Cell",
    "Table",
    "ensemble_of",
]

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Cell:
    r"""One model of a table: a family trained on a column's dataset.

    Arguments:
        column: The dataset, a recipe in ``datasets/`` (``scalar-k1``, ``trn-synthetic``).
        name: The row, unique within the column: the family, or the family and what sets it
            apart (``gmm-k3``, ``discretized-63``).
        family: The family id of :data:`zoo.models.FAMILIES`.
        training: The :class:`zoo.training.train.TrainConfig` settings that differ from its
            defaults.
        hyperparameters: The family's constructor options.
        paper_row: The paper's row this cell stands beside, if any.
        note: What the row is, for the table.
        member_family: An ensemble's (``family = "ensemble"``): the family of its members,
            each trained with ``training`` and ``hyperparameters``.
        seeds: An ensemble's members, of seeds 0 to ``seeds - 1``.
    """

    column: str
    name: str
    family: str
    training: dict[str, Any] = field(default_factory=dict)
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    paper_row: str | None = None
    note: str = ""
    member_family: str | None = None
    seeds: int = 0

    @property
    def model_id(self) -> str:
        r"""``<name>.<column>``: the run's name in its card and export."""
        return f"{self.name}.{self.column}"

    def settings(self) -> dict[str, Any]:
        r"""What makes a finished cell the same cell: its family and settings."""
        settings = {
            "family": self.family,
            "training": self.training,
            "hyperparameters": self.hyperparameters,
        }
        if self.seeds:
            settings |= {"member_family": self.member_family, "seeds": self.seeds}
        return settings

    @property
    def trainings(self) -> int:
        r"""The trainings the cell runs: one, or an ensemble's members."""
        return max(self.seeds, 1)


def ensemble_of(cell: Cell, seeds: int = 5) -> Cell:
    r"""The equal-weight ensemble of ``seeds`` runs of a cell's family and settings, which
    differ only in their seed: a deep ensemble (Lakshminarayanan et al., 2017)."""
    return Cell(
        cell.column,
        f"{cell.name}-ensemble",
        "ensemble",
        cell.training,
        cell.hyperparameters,
        note=f"{seeds} seeds of the {cell.name} row, equal weights",
        member_family=cell.family,
        seeds=seeds,
    )


@dataclass(frozen=True)
class Table:
    r"""A table to reproduce: its columns, its cells and how they are scored.

    Arguments:
        name: ``table1`` or ``table2``.
        title: The paper's caption.
        columns: The datasets, in the paper's order.
        cells: Every cell of every column.
        evaluation: Options of :func:`zoo.training.evaluate.evaluate_run` for every cell.
    """

    name: str
    title: str
    columns: tuple[str, ...]
    cells: tuple[Cell, ...]
    evaluation: dict[str, Any] = field(default_factory=dict)


# The paper's Table I: (NLL, mean Hellinger distance to the truth) per row and column; None
# where it has no value ("n/a"). Its perfect reference is the true density's NLL.
# Table II: (NLL, Hellinger distance of the average predicted density to the residuals').
PAPER: dict[str, dict[str, dict[str, tuple[float | None, float | None]]]] = {
    "table1": {
        "scalar-k1": {
            "gaussian": (0.688, 0.116),
            "gmm": (0.634, 0.041),
            "discretized": (0.645, 0.061),
            "flow": (0.901, 0.070),
            "truth": (0.626, 0.0),
        },
        "scalar-k2": {
            "gaussian": (1.432, 0.254),
            "gmm": (1.203, 0.101),
            "discretized": (1.171, 0.032),
            "flow": (1.194, 0.123),
            "truth": (1.160, 0.0),
        },
        "scalar-k6": {
            "gaussian": (3.247, None),
            "gmm": (2.049, None),
            "discretized": (None, None),
            "flow": (1.927, None),
            "truth": (1.834, 0.0),
        },
        "param-k1": {
            "gaussian": (0.376, 0.149),
            "gmm": (0.314, 0.033),
            "discretized": (0.338, 0.057),
            "flow": (0.514, 0.085),
            "truth": (0.310, 0.0),
        },
        "param-k2": {
            "gaussian": (0.809, 0.128),
            "gmm": (0.747, 0.076),
            "discretized": (0.946, 0.079),
            "flow": (0.944, 0.056),
            "truth": (0.724, 0.0),
        },
        "image-k2": {
            "gaussian": (0.956, 0.133),
            "gmm": (0.894, 0.097),
            "discretized": (1.245, 0.096),
            "flow": (1.117, 0.104),
            "truth": (0.790, 0.0),
        },
    },
    "table2": {
        "trn-synthetic": {
            "fixed-gaussian": (5.22, 0.201),
            "gmm": (4.56, 0.092),
            "discretized": (3.24, 0.044),
            "flow": (2.99, 0.088),
        },
    },
}


# Settings per column. The scalar ones are benchmarks/train_families.py's, chosen on seed 0's
# validation NLL: at K = 1 a 64-wide gmm encoder beat 32 and 128 (by less than the spread over
# seeds); at K = 2 a peak rate of 3e-3 beat 1e-3, as spline couplings beat affine ones; the gmm
# runs its whole cosine schedule, which gave it a lower gap than stopping early. The others
# start from the quick runs measured for their columns (param-k2's gmm overfits after about 40
# epochs, so it runs 30) and fit one core in under half an hour a cell. The sged-mixture, not
# in the paper, takes the gmm's settings with 200 epochs, since its steps cost about a fifth
# more than the 16-component gmm's, and on TRN the epochs of the gmm-k3, whose outputs it has.
# On the scalar columns 3 components, as many as the truth's modes, left seeds on wrong modes
# (scalar-k1 test gaps 0.006 to 0.039 over five seeds), and so did 6 on the gmm's K = 1
# settings (a 64-wide encoder at a peak rate of 1e-3: 0.003 to 0.024); 6 on the K = 2 ones
# (128 wide, 3e-3) took seeds 0 and 1 from validation NLLs 0.6706 / 0.6691 to 0.6543 / 0.6538.
# On the parameter and image columns the sged-mixture takes the gmm's settings as they are,
# epochs included (each chosen against that column's overfit), with 6 components. Every column
# has the equal-weight ensemble of five seeds of its gmm.
def _sged_mixture_like(gmm: Cell) -> Cell:
    return Cell(
        gmm.column,
        "sged-mixture",
        "sged-mixture",
        gmm.training,
        {**gmm.hyperparameters, "components": 6},
        note="not in the paper: 6 MV-SGEDs, the gmm's settings",
    )


def _scalar_sged_mixture(column: str, why: str) -> Cell:
    return Cell(
        column,
        "sged-mixture",
        "sged-mixture",
        {"max_epochs": 200, "patience": 200, "learning_rate": 3e-3},
        {"components": 6},
        note=f"not in the paper: 6 MV-SGEDs, {why}",
    )


_SCALAR_K1_GMM = Cell(
    "scalar-k1",
    "gmm",
    "gmm",
    {"max_epochs": 300, "patience": 300},
    {"components": 16, "width": 64},
    paper_row="gmm",
)
_SCALAR_K1 = (
    Cell("scalar-k1", "fixed-gaussian", "fixed-gaussian"),
    Cell("scalar-k1", "gaussian", "gaussian", {"max_epochs": 200}, paper_row="gaussian"),
    _SCALAR_K1_GMM,
    ensemble_of(_SCALAR_K1_GMM),
    Cell("scalar-k1", "discretized", "discretized", {"max_epochs": 100}, paper_row="discretized"),
    Cell("scalar-k1", "flow", "flow", {"max_epochs": 150}, paper_row="flow"),
    _scalar_sged_mixture("scalar-k1", "twice the truth's modes"),
)
_SCALAR_K2_GMM = Cell(
    "scalar-k2",
    "gmm",
    "gmm",
    {"max_epochs": 300, "patience": 300, "learning_rate": 3e-3},
    {"components": 16},
    paper_row="gmm",
)
_SCALAR_K2 = (
    Cell("scalar-k2", "fixed-gaussian", "fixed-gaussian"),
    Cell("scalar-k2", "gaussian", "gaussian", {"max_epochs": 200}, paper_row="gaussian"),
    _SCALAR_K2_GMM,
    ensemble_of(_SCALAR_K2_GMM),
    Cell(
        "scalar-k2",
        "discretized",
        "discretized",
        {"max_epochs": 25, "patience": 5},
        paper_row="discretized",
    ),
    Cell(
        "scalar-k2",
        "flow",
        "flow",
        {"max_epochs": 100, "learning_rate": 3e-3},
        {"coupling": "spline"},
        paper_row="flow",
    ),
    _scalar_sged_mixture("scalar-k2", "twice the truth's modes"),
)
_SCALAR_K6_GMM = Cell(
    "scalar-k6",
    "gmm",
    "gmm",
    {"max_epochs": 200, "patience": 200, "learning_rate": 3e-3},
    {"components": 16},
    paper_row="gmm",
)
# The scalar-k6 gmm underfits (0.228 from the truth on training rows at 200 epochs, its test
# gap 0.293) and its flow overfits (0.048 against 0.372): one attempt at each, beside them.
_SCALAR_K6_GMM_LONG = dataclasses.replace(
    _SCALAR_K6_GMM,
    name="gmm-500",
    training={**_SCALAR_K6_GMM.training, "max_epochs": 500, "patience": 500},
    paper_row=None,
    note="the gmm's schedule stretched to 500 epochs, against its underfit",
)
_SCALAR_K6 = (
    Cell("scalar-k6", "fixed-gaussian", "fixed-gaussian"),
    Cell("scalar-k6", "gaussian", "gaussian", {"max_epochs": 200}, paper_row="gaussian"),
    _SCALAR_K6_GMM,
    ensemble_of(_SCALAR_K6_GMM),
    _SCALAR_K6_GMM_LONG,
    Cell(
        "scalar-k6",
        "flow",
        "flow",
        {"max_epochs": 100, "learning_rate": 3e-3},
        {"coupling": "spline"},
        paper_row="flow",
    ),
    Cell(
        "scalar-k6",
        "flow-small",
        "flow",
        {"max_epochs": 100, "learning_rate": 3e-3, "weight_decay": 1e-2},
        {"coupling": "spline", "width": 64, "hidden": 64},
        note="the flow at half its widths and 100 times its weight decay, against its overfit",
    ),
    _scalar_sged_mixture("scalar-k6", "the scalar columns' settings"),
)
_PARAM_K1_GMM = Cell(
    "param-k1",
    "gmm",
    "gmm",
    {"max_epochs": 30, "learning_rate": 3e-3},
    {"components": 8},
    paper_row="gmm",
)
_PARAM_K1 = (
    Cell("param-k1", "fixed-gaussian", "fixed-gaussian"),
    Cell("param-k1", "gaussian", "gaussian", {"max_epochs": 100}, paper_row="gaussian"),
    _PARAM_K1_GMM,
    ensemble_of(_PARAM_K1_GMM),
    _sged_mixture_like(_PARAM_K1_GMM),
    Cell("param-k1", "discretized", "discretized", {"max_epochs": 50}, paper_row="discretized"),
    Cell("param-k1", "flow", "flow", {"max_epochs": 100}, paper_row="flow"),
)
_PARAM_K2_GMM = Cell(
    "param-k2",
    "gmm",
    "gmm",
    {"max_epochs": 30, "learning_rate": 3e-3},
    {"components": 8},
    paper_row="gmm",
)
_PARAM_K2 = (
    Cell("param-k2", "fixed-gaussian", "fixed-gaussian"),
    Cell("param-k2", "gaussian", "gaussian", {"max_epochs": 100}, paper_row="gaussian"),
    _PARAM_K2_GMM,
    ensemble_of(_PARAM_K2_GMM),
    _sged_mixture_like(_PARAM_K2_GMM),
    Cell(
        "param-k2",
        "discretized",
        "discretized",
        {"max_epochs": 25, "patience": 5},
        paper_row="discretized",
    ),
    Cell(
        "param-k2",
        "flow",
        "flow",
        {"max_epochs": 60, "learning_rate": 3e-3},
        {"coupling": "spline"},
        paper_row="flow",
    ),
)
_IMAGE_K2_GMM = Cell(
    "image-k2",
    "gmm",
    "gmm",
    {"max_epochs": 30, "learning_rate": 3e-3},
    {"components": 5},
    paper_row="gmm",
)
_IMAGE_K2 = (
    Cell("image-k2", "fixed-gaussian", "fixed-gaussian"),
    Cell("image-k2", "gaussian", "gaussian", {"max_epochs": 30}, paper_row="gaussian"),
    _IMAGE_K2_GMM,
    ensemble_of(_IMAGE_K2_GMM),
    _sged_mixture_like(_IMAGE_K2_GMM),
    Cell(
        "image-k2",
        "discretized",
        "discretized",
        {"max_epochs": 15, "patience": 5},
        paper_row="discretized",
    ),
    Cell(
        "image-k2",
        "flow",
        "flow",
        {"max_epochs": 30, "learning_rate": 3e-3},
        {"coupling": "spline"},
        paper_row="flow",
    ),
)

# Table II on the TRN surfaces. The paper's gmm has 3 components and a background; 8 fit this
# data better. Its discretized model has pixel bins (41 over the ±20.5 px window), whose floor
# is the fixed Gaussian's NLL (benchmarks/binned_reference.py); 63 bins (0.65 px) let an inlier,
# whose median error is 0.11 px, score below it. The count is odd so that zero error is a bin's
# centre: with 64 bins it is a corner, and an inlier's peak is split between four bins.
_TRN_GMM = Cell(
    "trn-synthetic",
    "gmm",
    "gmm",
    {"max_epochs": 40},
    {"width": 128, "depth": 3, "components": 8, "background": True},
    note="8 components and a background",
)
_TRN = (
    Cell(
        "trn-synthetic",
        "fixed-gaussian",
        "fixed-gaussian",
        hyperparameters={"background": True},
        paper_row="fixed-gaussian",
        note="fixed Gaussian + background, as TRN systems use",
    ),
    Cell(
        "trn-synthetic",
        "gaussian",
        "gaussian",
        {"max_epochs": 20},
        {"width": 128, "depth": 3},
    ),
    Cell(
        "trn-synthetic",
        "gmm-k3",
        "gmm",
        {"max_epochs": 40},
        {"width": 128, "depth": 3, "components": 3, "background": True},
        paper_row="gmm",
        note="the paper's choice: 3 components and a background",
    ),
    _TRN_GMM,
    ensemble_of(_TRN_GMM),
    Cell(
        "trn-synthetic",
        "discretized",
        "discretized",
        {"max_epochs": 20},
        {"width": 128, "depth": 3, "bins": 41},
        paper_row="discretized",
        note="pixel bins, as the paper's",
    ),
    Cell(
        "trn-synthetic",
        "discretized-63",
        "discretized",
        {"max_epochs": 12},
        {"width": 128, "depth": 3, "bins": 63},
        note="0.65 px bins",
    ),
    Cell(
        "trn-synthetic",
        "flow",
        "flow",
        {"max_epochs": 12},
        {"width": 128, "depth": 3},
        paper_row="flow",
    ),
    Cell(
        "trn-synthetic",
        "flow-loop",
        "flow",
        {"max_epochs": 12},
        {"width": 128, "depth": 3, "transforms": 4, "hidden": 64},
        note="sized for the loop: 4 couplings of 64",
    ),
    Cell(
        "trn-synthetic",
        "sged-mixture",
        "sged-mixture",
        {"max_epochs": 40},
        {"width": 128, "depth": 3, "components": 3, "background": True},
        note="not in the paper: 3 MV-SGEDs and a background, the gmm-k3's outputs",
    ),
)

# Table II's second column, the closed loop's regime (datasets/trn-loop.toml): true offsets over
# the whole search range. Version 1.0.0's 65 x 65 conditions cost the encoder 2.5 times the
# pixels of trn-synthetic's, and its gmm ran 24 epochs (87 minutes) where trn-synthetic's runs
# 40, still falling; since 2.0.0 they are cropped to trn-synthetic's 41 x 41, so its rows are
# trn-synthetic's cells as they are, epochs included. No ensemble yet: five gmm trainings of
# 22 minutes each on one core, and five times the gmm's likelihood in a frame of the loop.
_LOOP_ROWS = ("fixed-gaussian", "gmm", "flow", "sged-mixture")
_LOOP = tuple(
    dataclasses.replace(cell, column="trn-loop", paper_row=None)
    for cell in _TRN
    if cell.name in _LOOP_ROWS
)

TABLES: dict[str, Table] = {
    "table1": Table(
        "table1",
        "Evaluation results for simulation experiments",
        ("scalar-k1", "scalar-k2", "scalar-k6", "param-k1", "param-k2", "image-k2"),
        _SCALAR_K1 + _SCALAR_K2 + _SCALAR_K6 + _PARAM_K1 + _PARAM_K2 + _IMAGE_K2,
    ),
    "table2": Table(
        "table2",
        "Evaluation results for TRN experiments",
        ("trn-synthetic", "trn-loop"),
        _TRN + _LOOP,
        # The paper's Fig. 7: pixel bins, whose probabilities span five orders of magnitude.
        {"calibration_bins": 41, "calibration_rows": 2000, "samples": 20000},
    ),
}
