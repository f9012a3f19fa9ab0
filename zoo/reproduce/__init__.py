r"""The paper's Tables I and II, reproduced cell by cell: datasets, trainings, metrics, exports
and cards, resumable."""

__all__ = [
    "PAPER",
    "TABLES",
    "Cell",
    "ReproduceResult",
    "Table",
    "reproduce",
    "select_cells",
]

from zoo.reproduce.cells import PAPER, TABLES, Cell, Table
from zoo.reproduce.run import ReproduceResult, reproduce, select_cells
