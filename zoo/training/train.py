r"""Maximum-likelihood training of a model family on a built dataset: ``zoo train``.

AdamW with a warm-up + cosine learning-rate schedule, gradient clipping, early stopping on the
validation NLL in the schedule's second half, best and last checkpoints, bit-exact ``resume``,
a JSONL log, and a guard that stops on a non-finite loss and keeps the last good checkpoint.
Under ``torchrun`` each process takes an equal share of every global batch and gradients are
averaged with gloo, so N processes compute what one process computes on the same global batch.

A split larger than the memory budget streams from its shards (:mod:`zoo.training.input`): each
process reads its own shards, and memory does not grow with the data.
"""

__all__ = ["TrainConfig", "TrainResult", "TrainingDiverged", "learning_rate", "mean_nll", "train"]

import dataclasses
import json
import math
import os
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from torch import Tensor

import zoo
from zoo.core.claim import claim
from zoo.core.files import sha256_file
from zoo.core.interrupt import Interrupted, deferred_signals
from zoo.core.run_folder import CHECKPOINT_FORMAT, CONFIG, LAST_STATE, LOG, load_config
from zoo.data import Dataset
from zoo.errors import InputError
from zoo.models import DataSpec, DensityModel, family_class
from zoo.models.base import block_rows
from zoo.training.checkpoint import load_state, save_model, save_state
from zoo.training.initial import STANDARDISATIONS, Parent, check_trainable
from zoo.training.input import MemoryRows, StreamedRows, split_bytes, split_files

Rows = MemoryRows | StreamedRows


EVAL_BATCH = 8192
r"""Rows a scoring batch takes at most."""
EVAL_VALUES = 1 << 21
r"""Condition values a scoring batch takes at most (8 MB of float32): a batch of 8,192 images
of 41 x 41 would hold about a gigabyte of an encoder's feature maps."""


def eval_batch(condition_shape: tuple[int, ...]) -> int:
    r"""Rows of a scoring batch of conditions of ``condition_shape``: :data:`EVAL_BATCH`, or
    fewer where their values would pass :data:`EVAL_VALUES`."""
    return max(1, min(EVAL_BATCH, EVAL_VALUES // math.prod(condition_shape)))


class TrainingDiverged(RuntimeError):
    r"""The loss became NaN or infinite; the run folder keeps the last good checkpoint."""


@dataclass(frozen=True)
class TrainConfig:
    r"""Settings of the optimisation, stored in ``config.json``.

    Arguments:
        max_epochs: Epochs at most; the cosine schedule spans them.
        batch_size: Rows per global batch (shared among processes under torchrun).
        learning_rate: Peak AdamW learning rate.
        weight_decay: AdamW weight decay.
        warmup_epochs: Linear warm-up before the cosine decay.
        clip_norm: Gradient-norm clipping threshold.
        patience: Epochs without a better validation NLL before stopping, counted in the
            second half of the schedule only: before it a stale validation NLL is mostly the
            noise of large steps, which the decay of the learning rate still removes.
        seed: Seed of the initial weights and of every epoch's shuffle.
        memory_budget: Gigabytes of float32 training and validation rows above which they
            stream from their shards instead of being loaded (0: always stream). Loaded rows
            cost their bytes once (the split is read into one array and its statistics go by
            blocks); streamed rows cost the shuffle buffer
            (:data:`zoo.data.stream.BUFFER_BYTES`) whatever the split's size.
        streams: The streams a streamed split is read in, which with the seed fix its order
            (:mod:`zoo.data.stream`); by default one per process. One process given the
            streams of N processes takes the same steps as they do.
    """

    max_epochs: int = 100
    batch_size: int = 512
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    warmup_epochs: int = 2
    clip_norm: float = 5.0
    patience: int = 20
    seed: int = 0
    memory_budget: float = 1.0
    streams: int | None = None

    def __post_init__(self) -> None:
        for name in ("max_epochs", "batch_size", "patience"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise InputError(f"learning_rate must be positive, got {self.learning_rate}")
        if not self.memory_budget >= 0:
            raise InputError(f"memory_budget must be 0 or more, got {self.memory_budget}")
        if self.streams is not None and self.streams < 1:
            raise InputError(f"streams must be at least 1, got {self.streams}")


@dataclass(frozen=True)
class TrainResult:
    r"""Where the run is and how it ended."""

    folder: Path
    epochs: int
    best_val_nll: float
    seconds: float
    stopped_early: bool


def _world() -> tuple[int, int]:
    r"""This process's rank and the number of processes, starting gloo under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def learning_rate(config: TrainConfig, step: int, steps_per_epoch: int) -> float:
    r"""Linear warm-up, then cosine decay to 1% of the peak at ``max_epochs``."""
    warmup = config.warmup_epochs * steps_per_epoch
    total = config.max_epochs * steps_per_epoch
    if step < warmup:
        return config.learning_rate * (step + 1) / warmup
    progress = min((step - warmup) / max(total - warmup, 1), 1.0)
    return config.learning_rate * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * progress)))


def _inside(residual: np.ndarray, spec: DataSpec) -> np.ndarray:
    return np.all((residual >= spec.lower) & (residual <= spec.upper), axis=1)


def _load_split(data: Dataset, split: str, model: DensityModel) -> tuple[Tensor, Tensor, int]:
    r"""A split as tensors; a bounded family's rows outside the bounds are left out."""
    arrays = data.split(split).load()
    condition, residual = arrays["condition"], arrays["residual"]
    dropped = 0
    if model.bounded:
        kept = _keep_inside(condition, residual, model.spec)
        dropped = len(residual) - kept
        condition, residual = condition[:kept], residual[:kept]
    return torch.from_numpy(condition), torch.from_numpy(residual), dropped


def _keep_inside(condition: np.ndarray, residual: np.ndarray, spec: DataSpec) -> int:
    r"""Moves the rows whose residuals lie inside the bounds to the front of the arrays, in
    order, block by block rather than by a copy of the split; returns how many there are."""
    kept, step = 0, block_rows(condition)
    for start in range(0, len(residual), step):
        block = slice(start, start + step)
        inside = np.flatnonzero(_inside(residual[block], spec)) + start
        condition[kept : kept + len(inside)] = condition[inside]
        residual[kept : kept + len(inside)] = residual[inside]
        kept += len(inside)
    return kept


def _sum_over_processes(array: np.ndarray) -> np.ndarray:
    if not dist.is_initialized():
        return array
    total = torch.from_numpy(np.ascontiguousarray(array, dtype=np.float64))
    dist.all_reduce(total)
    return total.numpy()


def _rows(
    data: Dataset,
    model: DensityModel,
    config: TrainConfig,
    rank: int,
    world: int,
    workers: int,
) -> tuple[Rows, Rows, int]:
    r"""The training and validation rows, in memory or streamed by the budget; sets the
    model's standardisation from the training rows, and counts those a bounded family drops.
    """
    if not config.streams:
        scoring = eval_batch(data.condition_shape)
        condition, residual, dropped = _load_split(data, "train", model)
        val_condition, val_residual, _ = _load_split(data, "val", model)
        model.set_normalisation(condition.numpy(), residual.numpy())
        return (
            MemoryRows(condition, residual, config.batch_size, config.seed, rank, world),
            MemoryRows(val_condition, val_residual, scoring, config.seed, rank, world),
            dropped,
        )
    shards = split_files(data, "train")
    if config.streams % world or config.streams > len(shards):
        raise InputError(
            f"{config.streams} streams must be a multiple of the {world} processes and at most "
            f"the training split's {len(shards)} shards"
        )
    bounds = None
    if model.bounded:
        bounds = (np.asarray(model.spec.lower), np.asarray(model.spec.upper))
    shape, K = data.condition_shape, data.K
    train_rows = StreamedRows(
        shards, shape, K, bounds, config.batch_size, config.seed, config.streams, rank, world,
        workers,
    )  # fmt: skip
    val_rows = StreamedRows(
        split_files(data, "val"), shape, K, bounds, eval_batch(shape), config.seed, 1, rank, world
    )
    model.set_standardisation(*train_rows.count(_sum_over_processes, model.spec.is_image))
    dropped = sum(shard.rows for shard in shards) - train_rows.rows
    return train_rows, val_rows, dropped


def _streams(data: Dataset, config: TrainConfig, world: int) -> int | None:
    r"""The streams of a streamed training split, by default one per process; :py:`None`
    where the rows fit the memory budget."""
    rows = split_bytes(data, "train") + split_bytes(data, "val")
    if rows <= config.memory_budget * 1e9:
        return None
    return config.streams or world


@torch.no_grad()
def mean_nll(model: DensityModel, rows: Rows) -> float:
    r"""Mean NLL of rows; under torchrun each process scores a share and the sums are joined."""
    was_training = model.training
    model.eval()
    total = torch.zeros(2, dtype=torch.float64)
    for condition, residual in rows.scored(eval_batch(model.spec.condition_shape)):
        log_prob = model.log_prob(condition, residual)
        total += torch.stack([-log_prob.double().sum(), torch.tensor(len(log_prob))])
    if dist.is_initialized():
        dist.all_reduce(total)
    model.train(was_training)
    return float(total[0] / total[1])


def _run_config(
    data: Dataset, family: str, model: DensityModel, config: TrainConfig, model_id: str
) -> dict[str, Any]:
    spec = dataclasses.asdict(model.spec)
    return {
        "format": CHECKPOINT_FORMAT,
        "model_id": model_id,
        "family": family,
        "hyperparameters": model.hyperparameters(),
        "spec": {k: list(v) if isinstance(v, tuple) else v for k, v in spec.items()},
        "dataset": {
            "identifier": data.identifier,
            "folder": str(data.folder.resolve()),
            "recipe_hash": data.manifest["recipe_hash"],
            "manifest_sha256": sha256_file(data.folder / "manifest.json"),
        },
        "training": dataclasses.asdict(config),
        "seed": config.seed,
        "code_version": zoo.__version__,
    }


def train(
    dataset: str | Path,
    family: str,
    out: Path | None = None,
    config: TrainConfig = TrainConfig(),
    hyperparameters: dict[str, Any] | None = None,
    resume: bool = False,
    root: Path = Path("datasets"),
    progress: bool = True,
    model_id: str | None = None,
    workers: int = 0,
    parent: Parent | None = None,
    standardisation: str = "keep",
) -> TrainResult:
    r"""Trains one family on a built dataset and writes its run folder.

    Arguments:
        dataset: A dataset folder or ``name@version`` under ``root``.
        family: A family id of :data:`zoo.models.FAMILIES`.
        out: Run folder; defaults to ``runs/<family>.<dataset name>``.
        config: Optimisation settings.
        hyperparameters: The family's constructor options (``components``, ``bins``, ...).
        resume: Continue the run in ``out`` from its last state, bit for bit.
        root: Folder of datasets named by ``name@version``.
        progress: Show a progress bar.
        model_id: The run's name in cards and exports; defaults to ``<family>.<dataset name>``.
        workers: Processes reading a streamed split ahead of each stream; they do not change
            what is read.
        parent: A trained model to start from (:func:`zoo.export.parent.load_parent` reads a
            run folder, an export folder or a registry name), of the same family,
            hyperparameters, residual dimension, bounds and condition shape as this training's.
        standardisation: With ``parent``, one of :data:`zoo.training.initial.STANDARDISATIONS`.

    Raises:
        InputError: Unknown family or option, a dataset that cannot be read, a run folder that
            exists (without ``resume``) or was trained with other settings, a ``parent`` that
            does not fit.
        TrainingDiverged: The loss became non-finite.
    """
    if family == "ensemble":
        raise InputError("an ensemble is not trained: combine trained runs with zoo ensemble")
    rank, world = _world()
    data = Dataset.open(dataset, root=root)
    model_id = model_id or f"{family}.{data.manifest['name']}"
    folder = Path(out) if out is not None else Path("runs") / model_id
    spec = DataSpec.from_manifest(data.manifest)
    if parent is not None:
        _check_parent(parent, family, spec, hyperparameters or {}, standardisation)
        hyperparameters = parent.model.hyperparameters()
    torch.manual_seed(config.seed)
    try:
        model = family_class(family)(spec, **(hyperparameters or {}))
    except (TypeError, ValueError) as error:
        raise InputError(f"cannot build family {family!r}: {error}") from None
    if workers < 0:
        raise InputError(f"workers must be 0 or more, got {workers}")
    config = dataclasses.replace(config, streams=_streams(data, config, world))
    # One run per folder: a second command on it is refused until this one ends. Only rank 0
    # writes the folder, so only it claims it.
    with ExitStack() as stack:
        if rank == 0:
            stack.enter_context(claim(folder, "zoo train"))
        train_rows, val_rows, dropped = _rows(data, model, config, rank, world, workers)
        if isinstance(train_rows, StreamedRows):
            stack.callback(train_rows.close)
            stack.callback(val_rows.close)
        run_config = _run_config(data, family, model, config, model_id)
        run_config["training"]["rows_outside_bounds_dropped"] = dropped
        if parent is not None:
            parent.initialise(model, train_rows, standardisation, eval_batch(spec.condition_shape))
            run_config["init"] = {**parent.record, "standardisation": standardisation}
        return _fit(
            folder, model, train_rows, val_rows, config, run_config, resume, rank, world, progress
        )


def _check_parent(
    parent: Parent,
    family: str,
    spec: DataSpec,
    hyperparameters: dict[str, Any],
    standardisation: str,
) -> None:
    r"""Refuses a parent of another family, options or data than this training's."""
    if standardisation not in STANDARDISATIONS:
        raise InputError(
            f"standardisation must be one of {', '.join(STANDARDISATIONS)}, "
            f"got {standardisation!r}"
        )
    init = parent.record["model"]
    if parent.record["family"] != family:
        raise InputError(
            f"--init {init} is a {parent.record['family']} model, not {family}: fine-tune it "
            f"with --family {parent.record['family']}"
        )
    check_trainable(type(parent.model), init)
    own = parent.model.hyperparameters()
    for key, value in hyperparameters.items():
        if own.get(key) != value:
            raise InputError(f"--init {init} has {key} {own.get(key)!r}, not {value!r}")
    theirs = parent.model.spec
    for what, mine, its in (
        ("K", spec.K, theirs.K),
        ("conditions", tuple(spec.condition_shape), tuple(theirs.condition_shape)),
        ("bounds", (spec.lower, spec.upper), (tuple(theirs.lower), tuple(theirs.upper))),
    ):
        if tuple(np.ravel(mine)) != tuple(np.ravel(its)):
            raise InputError(f"--init {init} has {what} {its}, but the dataset has {mine}")


def _fit(
    folder: Path,
    model: DensityModel,
    train_rows: Rows,
    val_rows: Rows,
    config: TrainConfig,
    run_config: dict[str, Any],
    resume: bool,
    rank: int,
    world: int,
    progress: bool,
) -> TrainResult:
    r"""Trains in a claimed run folder: new, or resumed from its last state."""
    if resume:
        previous = load_config(folder)
        if {k: v for k, v in previous.items() if k != "code_version"} != {
            k: v for k, v in run_config.items() if k != "code_version"
        }:
            raise InputError(f"{folder} was trained with other settings or data; cannot resume")
    elif (folder / CONFIG).exists():
        raise InputError(f"{folder} already holds a run; pass --resume or choose another --out")
    if rank == 0:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise InputError(f"cannot write run folder {folder}: {error.strerror}") from None

    start = time.perf_counter()
    if not model.trainable:
        residual = (
            train_rows.residual.numpy()
            if isinstance(train_rows, MemoryRows)
            else train_rows.residuals()
        )
        model.fit(residual)
        val_nll = mean_nll(model, val_rows)
        if rank == 0:
            save_model(folder, model, run_config)
            _append_log(folder, {"epoch": 0, "val_nll": val_nll, "seconds": 0.0})
        return TrainResult(folder, 0, val_nll, time.perf_counter() - start, False)

    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    state = {"epoch": 0, "step": 0, "best_val_nll": math.inf, "stale_epochs": 0, "seconds": 0.0}
    if resume:
        state = load_state(folder, model, optimizer)
    elif rank == 0:
        (folder / LOG).unlink(missing_ok=True)
    network = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    try:
        _epochs(
            folder, network, model, optimizer, state, train_rows, val_rows, config,
            run_config, rank, world, progress,
        )  # fmt: skip
    except Interrupted as stop:
        raise Interrupted(stop.signum, _stopped(folder)) from None
    return TrainResult(
        folder,
        state["epoch"],
        state["best_val_nll"],
        state["seconds"],
        state["stale_epochs"] >= config.patience,
    )


def _stopped(folder: Path) -> str:
    r"""What a stopped training leaves, and how to continue it."""
    if not (folder / LAST_STATE).exists():
        return f"stopped in the first epoch, before {folder} held a checkpoint; start it again"
    epoch = json.loads((folder / LAST_STATE).read_text())["epoch"]
    return f"{folder} keeps its checkpoint of epoch {epoch}; the command with --resume continues"


def _epochs(
    folder: Path,
    network: torch.nn.Module,
    model: DensityModel,
    optimizer: torch.optim.Optimizer,
    state: dict[str, Any],
    train_rows: Rows,
    val_rows: Rows,
    config: TrainConfig,
    run_config: dict[str, Any],
    rank: int,
    world: int,
    progress: bool,
) -> None:
    r"""Epochs until the last or early stopping, each saved (on rank 0) as one unit that a
    signal does not split: the best weights, the resumable state and the log line."""
    bar = Progress(
        TextColumn(f"[bold]{run_config['model_id']}"),
        BarColumn(),
        TextColumn("epoch {task.completed:.0f}/{task.total:.0f}"),
        TextColumn("{task.fields[nll]}"),
        TimeElapsedColumn(),
        disable=not progress or rank != 0,
    )
    with bar:
        task = bar.add_task("train", total=config.max_epochs, completed=state["epoch"], nll="")
        while state["epoch"] < config.max_epochs and state["stale_epochs"] < config.patience:
            epoch_start = time.perf_counter()
            train_nll = _epoch(network, model, optimizer, train_rows, config, state, world)
            val_nll = mean_nll(model, val_rows)
            if not math.isfinite(val_nll):
                raise TrainingDiverged(
                    f"validation NLL is {val_nll} after epoch {state['epoch'] + 1}; the last "
                    f"good checkpoint is kept in {folder}"
                )
            state["epoch"] += 1
            state["seconds"] += time.perf_counter() - epoch_start
            improved = val_nll < state["best_val_nll"]
            if improved:
                state["best_val_nll"], state["stale_epochs"] = val_nll, 0
            elif 2 * state["epoch"] > config.max_epochs:
                state["stale_epochs"] += 1
            if rank == 0:
                with deferred_signals():
                    if improved:
                        save_model(folder, model, run_config)
                    save_state(folder, model, optimizer, state)
                    _append_log(
                        folder,
                        {
                            "epoch": state["epoch"],
                            "step": state["step"],
                            "train_nll": train_nll,
                            "val_nll": val_nll,
                            "lr": optimizer.param_groups[0]["lr"],
                            "seconds": state["seconds"],
                        },
                    )
            bar.update(
                task,
                completed=state["epoch"],
                nll=f"train {train_nll:.4f}  val {val_nll:.4f}  best {state['best_val_nll']:.4f}",
            )


def _epoch(
    network: torch.nn.Module,
    model: DensityModel,
    optimizer: torch.optim.Optimizer,
    train_rows: Rows,
    config: TrainConfig,
    state: dict[str, Any],
    world: int,
) -> float:
    r"""One pass over the shuffled training rows; returns the mean training NLL."""
    model.train()
    total, rows = 0.0, 0
    filler: tuple[Tensor, Tensor] | None = None
    for condition, residual, batch_rows in train_rows.epoch(state["epoch"]):
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(config, state["step"], train_rows.steps)
        empty = not len(residual)
        if empty and filler is not None:
            # A process whose streams ran out still takes part in the gradient's all-reduce,
            # with one row of no weight (which still enters an image encoder's batch moments).
            condition, residual = filler
        filler = condition[:1], residual[:1]
        # The model's forward is its log_prob, so the wrapper and the bare model are called alike.
        log_prob = network(condition, residual)
        if empty:
            log_prob = log_prob * 0.0
        # Summed over this process's share and divided by the global batch, so that averaging
        # over processes yields exactly the single-process mean.
        loss = -log_prob.sum() / batch_rows * world
        finite = torch.tensor(float(torch.isfinite(loss)))
        if world > 1:
            dist.all_reduce(finite, op=dist.ReduceOp.MIN)
        if not finite:
            raise TrainingDiverged(
                f"loss is not finite at epoch {state['epoch'] + 1}, step {state['step']}; the "
                "last good checkpoint is kept in the run folder"
            )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.clip_norm)
        optimizer.step()
        state["step"] += 1
        total += float(-log_prob.detach().sum())
        rows += 0 if empty else len(residual)
    if world > 1:
        joined = torch.tensor([total, rows], dtype=torch.float64)
        dist.all_reduce(joined)
        total, rows = joined.tolist()
    return total / rows


def _append_log(folder: Path, entry: dict[str, Any]) -> None:
    with open(folder / LOG, "a") as file:
        file.write(json.dumps(entry) + "\n")
