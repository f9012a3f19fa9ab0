r"""``zoo eval`` of models named as the user names them: run folders, export folders or
registry names.

A run is scored through torch (:class:`zoo.training.evaluate.RunScorer`), imported only for a
run: scoring exports and registry names loads no torch library.
"""

__all__ = ["evaluate_models", "is_run_folder", "open_scorer"]

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from zoo.core.claim import claim
from zoo.core.run_folder import CONFIG, load_config, trained_on
from zoo.data import Dataset
from zoo.errors import InputError
from zoo.metrics.scoring import Evaluation, Scorer, check_fits, compare_scorers, evaluate_scorer
from zoo.runtime import DensityModel
from zoo.runtime.model import MANIFEST
from zoo.runtime.scoring import ExportScorer


def is_run_folder(path: Path) -> bool:
    r"""Whether ``path`` is a folder written by ``zoo train`` (a configuration and no export
    manifest), rather than an export folder or a registry name."""
    return path.is_dir() and (path / CONFIG).is_file() and not (path / MANIFEST).is_file()


def open_scorer(model: str | Path, registry: str | None = None) -> Scorer:
    r"""The scorer of a run folder, an export folder or a registry's model by name.

    Arguments:
        model: A folder written by ``zoo train`` or ``zoo export --onnx``, or a registry name
            ``NAME[@VERSION]``.
        registry: The registry a name is looked up in (:meth:`zoo.runtime.DensityModel.load`).

    Raises:
        InputError: The folder is neither a run nor an export, or the name is unknown.
    """
    path = Path(model)
    if is_run_folder(path):
        from zoo.training.evaluate import RunScorer

        return RunScorer(path)
    if path.is_dir() and not (path / MANIFEST).is_file():
        raise InputError(f"{path} is neither a run folder (no {CONFIG}) nor an export folder")
    return ExportScorer(DensityModel.load(model, out_of_range="ignore", registry=registry))


def _trained_on(model: str | Path, scorer: Scorer) -> str | Path:
    if isinstance(scorer, ExportScorer):
        return scorer.model.manifest["dataset"]["identifier"]
    return trained_on(load_config(Path(model)))


def evaluate_models(
    models: Sequence[str | Path],
    data: str | Path | None = None,
    split: str = "test",
    out: str | Path | None = None,
    root: Path = Path("datasets"),
    registry: str | None = None,
    **options: Any,
) -> Evaluation:
    r"""Scores one or more models on the same split; two or more are also compared row by row
    against the first (:func:`zoo.metrics.scoring.compare_scorers`).

    Every model and the dataset are opened and checked before anything is written.

    Arguments:
        models: Run folders, export folders or registry names.
        data: The dataset, a folder or ``name@version`` under ``root``; by default the one the
            first model was trained on.
        split: ``train``, ``val`` or ``test``.
        out: Where the metrics go. One run's go into its own folder by default, one export's
            into ``evals/<model-id>.<dataset>.<split>``; several models' each into a folder
            of their id under ``out`` [``evals/<dataset>.<split>``], beside ``comparison.json``.
        root: Folder of datasets named by ``name@version``.
        registry: The registry names are looked up in.
        options: More options of :func:`zoo.metrics.scoring.evaluate_scorer`.

    Returns:
        Each model's metrics, the comparison and the folder.

    Raises:
        InputError: No model; a model or the dataset cannot be read; a model's K or
            condition shape is not the dataset's.
    """
    if not models:
        raise InputError("name a model to score: a run folder, an export folder or a name")
    out = None if out is None else Path(out)
    scorers = [open_scorer(model, registry) for model in models]
    dataset = Dataset.open(data or _trained_on(models[0], scorers[0]), root=root)
    names = [str(model) for model in models]
    for name, scorer in zip(names, scorers, strict=True):
        check_fits(scorer, dataset, name)
    if len(scorers) > 1:
        folder = out or Path("evals") / f"{dataset.identifier}.{split}"
        return compare_scorers(scorers, names, dataset, folder, split, **options)
    scorer = scorers[0]
    if out is not None:
        folder = out
    elif is_run_folder(Path(models[0])):
        folder = Path(models[0])
    else:
        folder = Path("evals") / f"{scorer.model_id}.{dataset.identifier}.{split}"
    with claim(folder, "zoo eval"):
        metrics, _ = evaluate_scorer(scorer, dataset, folder, split, **options)
    return Evaluation([metrics], None, folder)
