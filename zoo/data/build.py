r"""``zoo build-data``: a recipe becomes versioned, checksummed HDF5 shards and a manifest."""

__all__ = ["BuildResult", "ShardJob", "build_dataset", "plan_jobs"]

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from zoo.core.claim import CLAIM, claim
from zoo.core.files import write_json
from zoo.core.interrupt import Interrupted
from zoo.core.pool import task_pool
from zoo.data.card import check_dataset_card, write_dataset_card
from zoo.data.manifest import MANIFEST, RECIPE_RECORD, make_manifest
from zoo.data.recipe import SPLITS, Recipe
from zoo.data.shards import ShardInfo, read_shard_info, write_shard
from zoo.data.sources import RowSource, open_source
from zoo.errors import InputError


@dataclass(frozen=True)
class ShardJob:
    r"""One shard to write: rows ``start:stop`` of ``split``, drawn from their own seed.

    The seed of shard ``i`` of split ``s`` is child ``(1 + s, i)`` of
    ``SeedSequence(recipe.seed)``, the same as ``SeedSequence(seed).spawn(...)`` would give, so
    a shard's content depends on nothing but the recipe and its place.
    """

    split: str
    index: int
    count: int
    start: int
    stop: int
    seed: np.random.SeedSequence

    @property
    def file(self) -> str:
        r"""``<split>-<i:05d>-of-<n:05d>.h5``."""
        return f"{self.split}-{self.index:05d}-of-{self.count:05d}.h5"


@dataclass(frozen=True)
class BuildResult:
    r"""Where a build wrote, what it wrote now, and whether the dataset is complete."""

    folder: Path
    written: int
    skipped: int
    complete: bool


def plan_jobs(recipe: Recipe, source: RowSource) -> list[ShardJob]:
    r"""Every shard of the dataset, in split order then shard order."""
    jobs = []
    for split_index, split in enumerate(SPLITS):
        rows = source.split_rows[split]
        count = -(-rows // recipe.shard_rows)
        for index in range(count):
            start = index * recipe.shard_rows
            seed = np.random.SeedSequence(recipe.seed, spawn_key=(1 + split_index, index))
            jobs.append(
                ShardJob(split, index, count, start, min(start + recipe.shard_rows, rows), seed)
            )
    return jobs


def build_dataset(
    recipe: Recipe,
    root: Path = Path("datasets"),
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    force: bool = False,
    cards_dir: Path | None = None,
    progress: bool = True,
) -> BuildResult:
    r"""Builds (or resumes building) the dataset of a recipe under ``root/<name>/<version>/``.

    Shards already on disk are kept, so a re-run finishes an interrupted build. With
    ``shard = (i, n)`` only every n-th shard starting at i is built, as one task of an array job;
    whichever task finds all shards present writes the manifest, last and atomically. Each
    shard job claims the folder for itself (:func:`zoo.core.claim.claim`): the same job started
    twice is refused, other shard jobs share the folder.

    Stopped (:class:`zoo.core.interrupt.Interrupted`, or :class:`KeyboardInterrupt`), the build
    hands out no more shards, stops its workers and removes their partial files; it raises
    the stop again, an :class:`~zoo.core.interrupt.Interrupted` saying how many shards are done. A
    re-run resumes.

    Arguments:
        recipe: The validated recipe.
        root: Folder holding ``<name>/<version>/``.
        workers: Processes that write shards in parallel; the output does not depend on it.
        shard: This job's index and the number of shard jobs.
        force: Delete an existing build of this name and version made from another recipe.
        cards_dir: Folder that also receives the dataset card, or ``None``.
        progress: Show a progress bar.

    Raises:
        InputError: Another recipe built this name and version, or its card in ``cards_dir``
            is of another recipe, the folder cannot be written,
            an existing shard no longer matches the manifest, or the source's data is invalid.
    """
    job_index, job_count = shard
    if not 0 <= job_index < job_count:
        raise InputError(f"shard job {job_index}/{job_count} is not in 0/N … (N-1)/N")
    if workers < 1:
        raise InputError(f"workers must be at least 1, got {workers}")
    source = open_source(recipe)
    folder = root / recipe.name / recipe.version
    if cards_dir is not None:
        check_dataset_card(recipe.hash, recipe.name, recipe.version, cards_dir)
    _claim_folder(folder, recipe, force)

    with claim(folder, "zoo build-data", name=f"{CLAIM}-shard-{job_index}-of-{job_count}"):
        return _build(recipe, source, folder, shard, workers, cards_dir, progress)


def _build(
    recipe: Recipe,
    source: RowSource,
    folder: Path,
    shard: tuple[int, int],
    workers: int,
    cards_dir: Path | None,
    progress: bool,
) -> BuildResult:
    jobs = plan_jobs(recipe, source)
    mine = jobs[shard[0] :: shard[1]]
    todo = [job for job in mine if not (folder / job.file).exists()]
    try:
        infos = _write_shards(folder, recipe, source, todo, workers, progress)
    except Interrupted as stop:
        done = sum((folder / job.file).exists() for job in jobs)
        raise Interrupted(
            stop.signum,
            f"{folder}: {done} of {len(jobs)} shards complete, no partial shard kept; "
            "the same command resumes the build",
        ) from None

    complete = all((folder / job.file).exists() for job in jobs)
    if complete:
        for job in jobs:
            if job.file not in infos:
                infos[job.file] = read_shard_info(folder / job.file)
        manifest = make_manifest(recipe, source, [infos[job.file] for job in jobs], jobs)
        _check_against_previous(folder, manifest)
        write_json(folder / MANIFEST, manifest)
        write_dataset_card(manifest, folder, cards_dir)
        # Half-written shards of a build that died; while shards were missing another shard
        # job might still have been writing one, so they are only removed once all exist.
        for stale in folder.glob("*.h5.partial-*"):
            stale.unlink()
    return BuildResult(folder, len(todo), len(mine) - len(todo), complete)


def _claim_folder(folder: Path, recipe: Recipe, force: bool) -> None:
    r"""Refuses a folder built from another recipe, else creates it and records the recipe."""
    record = folder / RECIPE_RECORD
    if record.exists():
        previous = json.loads(record.read_text())["recipe_hash"]
        if previous != recipe.hash:
            if not force:
                raise InputError(
                    f"{recipe.identifier} already exists in {folder} and was built from a "
                    f"different recipe (hash {previous[:12]} ≠ {recipe.hash[:12]}); "
                    "bump the recipe's version, or pass --force to replace it"
                )
            shutil.rmtree(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if not record.exists():
            write_json(record, {"recipe_hash": recipe.hash, "recipe": recipe.normalised()})
    except OSError as error:
        raise InputError(f"cannot write output folder {folder}: {error.strerror}") from None


def _check_against_previous(folder: Path, manifest: dict) -> None:
    r"""A shard whose bytes differ from an earlier manifest is corrupt: never paper over it."""
    path = folder / MANIFEST
    if not path.exists():
        return
    previous = json.loads(path.read_text())
    recorded = {
        shard["file"]: shard["sha256"]
        for split in previous["splits"].values()
        for shard in split["shards"]
    }
    for split in manifest["splits"].values():
        for shard in split["shards"]:
            if recorded.get(shard["file"], shard["sha256"]) != shard["sha256"]:
                raise InputError(
                    f"shard {folder / shard['file']} does not match its manifest checksum; "
                    "delete it and re-run zoo build-data to rebuild it"
                )


_worker_state: dict[str, object] = {}


def _set_worker_state(folder: Path, recipe: Recipe, source: RowSource) -> None:
    _worker_state.update(folder=folder, recipe=recipe, source=source)


def _run_job(job: ShardJob) -> ShardInfo:
    folder, recipe, source = (_worker_state[k] for k in ("folder", "recipe", "source"))
    rows = source.rows(job.split, job.start, job.stop, job.seed)
    attrs = {
        "name": recipe.name,
        "version": recipe.version,
        "recipe_hash": recipe.hash,
        "split": job.split,
        "shard_index": job.index,
        "shard_count": job.count,
    }
    return write_shard(folder / job.file, rows, attrs, source.bounds)


def _write_shards(
    folder: Path,
    recipe: Recipe,
    source: RowSource,
    jobs: list[ShardJob],
    workers: int,
    progress: bool,
) -> dict[str, ShardInfo]:
    total = sum(job.stop - job.start for job in jobs)
    bar = Progress(
        TextColumn(f"[bold]{recipe.identifier}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("rows"),
        TimeElapsedColumn(),
        disable=not progress or not jobs,
        transient=False,
    )
    infos = {}

    def remove_partials(workers: list[int]) -> None:
        for pid in workers:
            for partial in folder.glob(f"*.partial-{pid}"):
                partial.unlink(missing_ok=True)

    try:
        # Forked workers inherit the source rather than rebuild it.
        with (
            task_pool(
                _run_job,
                jobs,
                workers,
                setup=_set_worker_state,
                setup_args=(folder, recipe, source),
                fork=True,
                on_stop=remove_partials,
            ) as finished,
            bar,
        ):
            task = bar.add_task("build", total=total)
            for job, info in finished:
                infos[job.file] = info
                bar.advance(task, job.stop - job.start)
        return infos
    except OSError as error:
        raise InputError(f"cannot write shards in {folder}: {error}") from None
