r"""A reproduced table as JSON and Markdown, each cell beside the paper's value."""

__all__ = [
    "table_json",
    "table_markdown",
]

import math
from pathlib import Path
from typing import Any

import numpy as np

from zoo.reproduce.cell import LOG_PROB
from zoo.reproduce.cells import PAPER, Table

BASELINE = "fixed-gaussian"
r"""The row that Table II compares every model with, row by row."""


def table_json(
    table: Table, records: dict[str, list[dict[str, Any]]], folders: dict[str, Path]
) -> dict[str, Any]:
    r"""The table's rows per column: the measured metrics, the paper's values and, for a column
    without a truth, each model's paired NLL difference to the fixed Gaussian.

    Arguments:
        table: The table.
        records: Per column, the records of its cells, in the table's order.
        folders: Per column, the cells' run folders by cell name.
    """
    columns = {}
    for column, rows in records.items():
        paper = PAPER[table.name].get(column, {})
        truth = paper.get("truth", (None, None))[0]
        baseline = folders[column].get(BASELINE)
        entries = [_row(record, paper, truth, baseline, folders[column]) for record in rows]
        columns[column] = {"rows": entries, "paper_truth_nll": truth}
        measured_truth = next(
            (
                r["metrics"]["nll"].get("true_nll")
                for r in rows
                if "true_nll" in r["metrics"]["nll"]
            ),
            None,
        )
        if measured_truth is not None:
            columns[column]["truth_nll"] = measured_truth
    return {"table": table.name, "title": table.title, "columns": columns}


def _row(
    record: dict[str, Any],
    paper: dict[str, tuple[float | None, float | None]],
    truth: float | None,
    baseline: Path | None,
    folders: dict[str, Path],
) -> dict[str, Any]:
    metrics, cell = record["metrics"], record["table_cell"]
    nll = metrics["nll"]
    hellinger = metrics.get("hellinger") or {}
    marginal = metrics.get("marginal_hellinger") or {}
    calibration = metrics.get("calibration") or {}
    row_of_paper = record.get("paper_row")
    paper_nll, paper_h = paper.get(row_of_paper, (None, None)) if row_of_paper else (None, None)
    row = {
        "name": cell["name"],
        "model_id": record["model_id"],
        "family": record["settings"]["family"],
        "note": record.get("note", ""),
        "nll": nll["nll_finite"],
        "nll_se": nll["nll_finite_se"],
        "out_of_bounds_fraction": nll["out_of_bounds_fraction"],
        "gap": nll.get("gap"),
        "gap_se": nll.get("gap_se"),
        "hellinger": hellinger.get("mean"),
        "hellinger_se": hellinger.get("se"),
        "marginal_hellinger": marginal.get("value"),
        "marginal_hellinger_floor": marginal.get("floor"),
        "ece": calibration.get("ece"),
        "ece_floor": calibration.get("ece_floor"),
        "calibration": calibration or None,
        "epochs": record["epochs"],
        "train_seconds": record["train_seconds"],
        "paper": {
            "row": row_of_paper,
            "nll": paper_nll,
            "gap": None if paper_nll is None or truth is None else paper_nll - truth,
            "hellinger": paper_h,
        },
        "factors": metrics.get("factors"),
    }
    if baseline is not None and truth is None:
        row["below_baseline"], row["below_baseline_se"] = _paired_difference(
            baseline / LOG_PROB, folders[cell["name"]] / LOG_PROB
        )
    return row


def _paired_difference(baseline: Path, model: Path) -> tuple[float | None, float | None]:
    r"""The mean and standard error of the baseline's NLL minus the model's, row by row, over
    the rows where both are finite."""
    difference = np.load(model) - np.load(baseline)
    difference = difference[np.isfinite(difference)]
    if len(difference) < 2:
        return None, None
    return float(difference.mean()), float(difference.std(ddof=1) / math.sqrt(len(difference)))


def _value(value: float | None, se: float | None = None, digits: int = 3) -> str:
    if value is None:
        return "—"
    text = f"{value:.{digits}f}"
    return text + (f" ± {se:.{digits}f}" if se is not None else "")


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min"


def table_markdown(
    result: dict[str, Any], command: str, machine: dict[str, Any], figures: dict[str, str]
) -> str:
    r"""The table as Markdown: one section per column, the paper's values beside ours, and the
    column's reliability diagram where ``figures`` names one."""
    lines = [
        f"# {result['title']} (paper's Table {'I' if result['table'] == 'table1' else 'II'})",
        "",
        f"Written by `zoo reproduce {result['table']}` on {machine['cpu']} "
        f"({machine['cores']} cores), one thread per training, this file by its last run "
        f"(`{command}`); it holds every finished cell of the table, whichever run trained it, "
        "and every number is read from the cells' run folders. Each model card is in "
        "`cards/models/<row>.<column>.md`.",
        "",
    ]
    if result["table"] == "table1":
        lines += _overview(result)
    for column, data in result["columns"].items():
        lines += _column(column, data, result["table"])
        if column in figures:
            lines += [
                f"![probability calibration of every model on {column}]({figures[column]})",
                "",
            ]
    return "\n".join(lines) + "\n"


def _overview(result: dict[str, Any]) -> list[str]:
    r"""Table I at a glance: each family's paired gap to the truth ± SE per column, the paper's
    gap (its NLL minus its perfect reference) in brackets, the best measured gap in bold."""
    columns = result["columns"]
    names = list(dict.fromkeys(row["name"] for data in columns.values() for row in data["rows"]))
    lines = [
        "NLL − true NLL (nats, paired, test split) ± SE; [the paper's NLL − its reference]:",
        "",
        "| model | " + " | ".join(columns) + " |",
        "|---|" + "---|" * len(columns),
    ]
    best = {
        column: min((r["gap"] for r in data["rows"] if r["gap"] is not None), default=None)
        for column, data in columns.items()
    }
    for name in names:
        cells = []
        for column, data in columns.items():
            row = next((r for r in data["rows"] if r["name"] == name), None)
            if row is None:
                cells.append("—")
                continue
            text = _value(row["gap"], row["gap_se"])
            if row["gap"] is not None and row["gap"] == best[column]:
                text = f"**{text}**"
            if row["paper"]["gap"] is not None:
                text += f" [{row['paper']['gap']:.3f}]"
            cells.append(text)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _name(row: dict[str, Any]) -> str:
    r"""A row's name, marked † where the row is kept from an earlier table."""
    return f"{row['name']} †" if "written_by" in row else row["name"]


def _written_by(by: dict[str, Any]) -> str:
    machine = by.get("machine") or {}
    return f"`{by.get('command')}` on {machine.get('cpu', 'an unrecorded machine')}"


def _column(column: str, data: dict[str, Any], table: str) -> list[str]:
    rows, lines = data["rows"], [f"## {column}", ""]
    if "written_by" in data:
        lines += [
            f"Kept from the table written by {_written_by(data['written_by'])}: this run's "
            "cells folder holds none of this column's cells.",
            "",
        ]
    kept = list(
        dict.fromkeys(_written_by(row["written_by"]) for row in rows if "written_by" in row)
    )
    if kept and "written_by" not in data:
        lines += [
            f"Rows marked † are kept from the table written by {' and '.join(kept)}: this "
            "run's cells folder holds no record of them.",
            "",
        ]
    if table == "table1":
        truth = data.get("truth_nll")
        lines += [
            f"True-density NLL of the test split {_value(truth, digits=4)}; the paper's perfect "
            f"reference {_value(data['paper_truth_nll'])}. The gap is paired, row by row, to the "
            "true density; the paper's gap is its NLL minus its reference.",
            "",
            "| model | NLL ± SE | gap to truth ± SE | Hellinger ± SE | paper NLL | paper gap "
            "| paper H | epochs | training |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for row in rows:
            paper = row["paper"]
            lines.append(
                f"| {_name(row)} | {_value(row['nll'], row['nll_se'], 4)} "
                f"| {_value(row['gap'], row['gap_se'], 4)} "
                f"| {_value(row['hellinger'], row['hellinger_se'])} | {_value(paper['nll'])} "
                f"| {_value(paper['gap'])} | {_value(paper['hellinger'])} | {row['epochs']} "
                f"| {_minutes(row['train_seconds'])} |"
            )
        return [*lines, ""]

    lines += [
        "No analytic truth: no gap and no Hellinger distance to it. H is the paper's measure for "
        "this case, the Hellinger distance between the average predicted density and the "
        "histogram of the residuals on 1 px bins, with its floor (the value of a model that is "
        'right, from its own draws). "Below fixed" is the fixed Gaussian\'s NLL minus the '
        "model's, paired row by row, over rows both score. The paper's NLL is on its own "
        "flight data and window, so only its ordering compares.",
        "",
        "| model | NLL ± SE | below fixed ± SE | out of bounds | H (floor) | ECE (floor) "
        "| paper NLL | paper H | epochs | training |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        paper = row["paper"]
        below = row.get("below_baseline")
        below = "—" if row["name"] == BASELINE else _value(below, row.get("below_baseline_se"))
        cells = [
            _name(row),
            _value(row["nll"], row["nll_se"]),
            below,
            f"{row['out_of_bounds_fraction']:.2%}",
            f"{_value(row['marginal_hellinger'])} ({_value(row['marginal_hellinger_floor'])})",
            f"{_value(row['ece'])} ({_value(row['ece_floor'])})",
            _value(paper["nll"], digits=2),
            _value(paper["hellinger"]),
            str(row["epochs"]),
            _minutes(row["train_seconds"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines += _factors(rows)
    return lines


def _factors(rows: list[dict[str, Any]]) -> list[str]:
    r"""The NLL ± SE of every model by each row label (match class, terrain)."""
    first = next((row["factors"] for row in rows if row.get("factors")), None)
    if not first:
        return []
    lines = []
    for label, values in first.items():
        names = list(values)
        counts = ", ".join(f"{n}: {values[n]['rows']:,} rows" for n in names)
        lines += [
            f"NLL ± SE by {label.replace('_', ' ')} ({counts}):",
            "",
            "| model | " + " | ".join(names) + " |",
            "|---|" + "---|" * len(names),
        ]
        for row in rows:
            by = (row.get("factors") or {}).get(label, {})
            cells = [
                _value(by[n]["nll_finite"], by[n]["nll_finite_se"], 2) if n in by else "—"
                for n in names
            ]
            lines.append(f"| {row['name']} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines
