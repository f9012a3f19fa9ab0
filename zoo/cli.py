r"""The ``zoo`` command line: thin glue over the library, one line on stderr for every error.

Exit codes: 0 success, 2 bad input (a recipe, a file, a path, an option), 1 a failure of the work,
130 and 143 stopped by SIGINT and SIGTERM.
"""

__all__ = ["app", "main", "run"]

import sys
import warnings
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from zoo.core.interrupt import Interrupted, stop_on_signals
from zoo.errors import InputError

# Help texts give defaults in [brackets], which rich markup would take for tags and drop.
app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    help="Datasets, model families and a torch-free runtime for non-Gaussian error densities.",
)
data_app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, help="Look at built datasets.")
app.add_typer(data_app, name="data")

console = Console()

DatasetArgument = Annotated[str, typer.Argument(help="A dataset folder or name@version.")]
RootOption = Annotated[Path, typer.Option("--root", help="Folder holding name/version/.")]


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise InputError(f"--shard takes I/N with 0 <= I < N, got {text!r}") from None
    return index, count


@app.command("build-data")
def build_data(
    recipe: Annotated[Path, typer.Argument(help="Recipe TOML, e.g. datasets/quickstart.toml.")],
    out: Annotated[Path, typer.Option(help="Root folder of builds.")] = Path("datasets"),
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 1,
    shard: Annotated[str, typer.Option(help="Build only shard job I of N (0-based).")] = "0/1",
    force: Annotated[bool, typer.Option(help="Replace a build from another recipe.")] = False,
    cards: Annotated[Path, typer.Option(help="Folder for a copy of the card.")] = Path(
        "cards/datasets"
    ),
) -> None:
    r"""Build versioned HDF5 shards from a recipe (resumes an interrupted build)."""
    from zoo.data import build_dataset, load_recipe

    result = build_dataset(
        load_recipe(recipe),
        root=out,
        workers=workers,
        shard=_parse_shard(shard),
        force=force,
        cards_dir=cards,
    )
    state = "complete" if result.complete else "waiting for other shard jobs"
    console.print(
        f"{result.folder}: wrote {result.written} shards, kept {result.skipped}; {state}"
    )


@app.command()
def verify(dataset: DatasetArgument, root: RootOption = Path("datasets")) -> None:
    r"""Check every shard of a dataset against the sha256 in its manifest."""
    from zoo.data import Dataset

    data = Dataset.open(dataset, root=root, verify=False)
    console.print(f"{data.identifier}: {data.verify()} shards match their checksums")


@data_app.command("info")
def data_info(dataset: DatasetArgument, root: RootOption = Path("datasets")) -> None:
    r"""Print the manifest summary of a dataset."""
    from zoo.data import resolve_dataset
    from zoo.data.info import summary_table

    console.print(summary_table(resolve_dataset(dataset, root)))


@data_app.command("show")
def data_show(
    dataset: DatasetArgument,
    rows: Annotated[int, typer.Option(help="Rows drawn, 1 to 100.")] = 16,
    out: Annotated[
        Path | None, typer.Option(help="PNG to write [<name>-<version>-<split>.png].")
    ] = None,
    split: Annotated[str, typer.Option(help="train, val or test.")] = "test",
    root: RootOption = Path("datasets"),
) -> None:
    r"""Draw a grid of conditions with their residuals marked, as a PNG."""
    from zoo.data import resolve_dataset
    from zoo.data.show import show_dataset

    path = show_dataset(resolve_dataset(dataset, root), out=out, rows=rows, split=split)
    console.print(f"wrote {path}")


@app.command("train")
def train_command(
    dataset: DatasetArgument,
    family: Annotated[
        str, typer.Option(help="fixed-gaussian, gaussian, gmm, sged-mixture, discretized, flow.")
    ],
    out: Annotated[Path | None, typer.Option(help="Run folder [runs/<model-id>].")] = None,
    max_epochs: Annotated[int, typer.Option(help="Epochs at most.")] = 100,
    seed: Annotated[int, typer.Option(help="Seed of weights and shuffles.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out.")] = False,
    batch_size: Annotated[int, typer.Option(help="Rows per global batch.")] = 512,
    learning_rate: Annotated[float, typer.Option(help="Peak AdamW learning rate.")] = 1e-3,
    patience: Annotated[
        int, typer.Option(help="Early-stopping patience (epochs, in the second half).")
    ] = 20,
    memory_budget: Annotated[
        float,
        typer.Option(
            help="GB of float32 train + val rows that are loaded (peak: about their bytes more "
            "than the process alone); above it they stream, holding a 256 MiB shuffle buffer."
        ),
    ] = 1.0,
    streams: Annotated[
        int | None,
        typer.Option(help="Streams of a streamed split, which fix its order [one per process]."),
    ] = None,
    loader_workers: Annotated[
        int, typer.Option(help="Processes reading a streamed split ahead of each stream.")
    ] = 0,
    width: Annotated[int | None, typer.Option(help="Encoder width.")] = None,
    depth: Annotated[int | None, typer.Option(help="Encoder depth.")] = None,
    components: Annotated[
        int | None, typer.Option(help="gmm, sged-mixture: mixture components.")
    ] = None,
    background: Annotated[
        bool | None,
        typer.Option(help="gmm, sged-mixture, fixed-gaussian: uniform background term."),
    ] = None,
    bins: Annotated[
        int | None, typer.Option(help="discretized, flow: bins per dimension.")
    ] = None,
    transforms: Annotated[int | None, typer.Option(help="flow: coupling transforms.")] = None,
    coupling: Annotated[
        str | None, typer.Option(help="flow, K ≥ 2: affine (RealNVP) or spline couplings.")
    ] = None,
    init: Annotated[
        str | None,
        typer.Option(
            help="Start from this model's weights: a run folder, an export folder or a "
            "registry name of the same family and shapes (fine-tuning)."
        ),
    ] = None,
    standardisation: Annotated[
        str,
        typer.Option(help="With --init: keep the model's input standardisation, or refit it."),
    ] = "keep",
    registry: Annotated[
        str | None, typer.Option(help="Registry of --init names [$ZOO_REGISTRY, else shipped].")
    ] = None,
    root: RootOption = Path("datasets"),
) -> None:
    r"""Train a model family on a built dataset (torchrun-ready), or fine-tune a trained one."""
    from zoo.training.train import TrainConfig, train

    parent = None
    if init is not None:
        from zoo.export.parent import load_parent

        parent = load_parent(init, registry)

    options = {
        "width": width,
        "depth": depth,
        "components": components,
        "background": background,
        "bins": bins,
        "transforms": transforms,
        "coupling": coupling,
    }
    result = train(
        dataset,
        family,
        out=out,
        config=TrainConfig(
            max_epochs=max_epochs,
            batch_size=batch_size,
            learning_rate=learning_rate,
            patience=patience,
            seed=seed,
            memory_budget=memory_budget,
            streams=streams,
        ),
        hyperparameters={k: v for k, v in options.items() if v is not None},
        resume=resume,
        root=root,
        workers=loader_workers,
        parent=parent,
        standardisation=standardisation,
    )
    how = "stopped early" if result.stopped_early else "finished"
    console.print(
        f"{result.folder}: {how} after {result.epochs} epochs in {result.seconds:.1f} s, "
        f"best validation NLL {result.best_val_nll:.4f}"
    )


@app.command("eval")
def eval_command(
    models: Annotated[
        list[str],
        typer.Argument(
            help="Run folders, export folders or registry names (NAME[@VERSION]); two or more "
            "are compared row by row against the first."
        ),
    ],
    data: Annotated[str | None, typer.Option(help="Dataset [the first model's].")] = None,
    split: Annotated[str, typer.Option(help="train, val or test.")] = "test",
    out: Annotated[
        Path | None,
        typer.Option(
            help="Folder of the metrics [a run: itself; an export: evals/<model>.<data>.<split>; "
            "several: evals/<data>.<split>]."
        ),
    ] = None,
    json: Annotated[Path | None, typer.Option("--json", help="Also write metrics here.")] = None,
    registry: Annotated[
        str | None, typer.Option(help="Registry of names [$ZOO_REGISTRY, else the shipped one].")
    ] = None,
    root: RootOption = Path("datasets"),
) -> None:
    r"""Score models on a dataset: NLL by match class and terrain, gap to the true density,
    Hellinger, calibration, PNGs; an export is scored without torch."""
    from zoo.core.files import write_json
    from zoo.metrics.scoring import comparison_tables, metrics_table
    from zoo.training.scoring import evaluate_models

    scored = evaluate_models(models, data=data, split=split, out=out, root=root, registry=registry)
    if scored.comparison is None:
        console.print(metrics_table(scored.metrics[0]))
    else:
        for table in comparison_tables(scored.metrics, scored.comparison):
            console.print(table)
    if json is not None:
        write_json(json, scored.summary)
    console.print(f"wrote {scored.folder}")


@app.command("export")
def export_command(
    run: Annotated[
        Path,
        typer.Argument(
            help="A run folder written by zoo train, or an export folder of an earlier format "
            "to bring up to this one (it gains the unfamiliarity score)."
        ),
    ],
    onnx: Annotated[
        bool, typer.Option("--onnx", help="ONNX graphs, test data and a manifest.")
    ] = False,
    out: Annotated[
        Path | None,
        typer.Option(help="Export folder [export/<model-id>; an export folder: itself]."),
    ] = None,
    root: Annotated[
        Path, typer.Option(help="Folder of built datasets, for an export folder's own.")
    ] = Path("datasets"),
) -> None:
    r"""Export a trained run to ONNX graphs that zoo.runtime runs without torch."""
    if not onnx:
        raise InputError("say which format to export: --onnx (the only one)")
    from zoo.export import export_run, parity_table

    if (run / "manifest.json").is_file():
        from zoo.export.upgrade import upgrade_export

        result = upgrade_export(run, out=out, root=root)
    else:
        result = export_run(run, out=out)
    console.print(parity_table(result.manifest))
    if result.manifest["family"] != "fixed-gaussian" and result.manifest["unfamiliarity"] is None:
        console.print("the run's dataset is not in place: the export has no unfamiliarity score")
    if result.manifest.get("condition_range") is None:
        dataset = result.manifest["dataset"].get("identifier", "the run's dataset")
        console.print(
            f"{dataset} is not where the run was trained: the export records no range of "
            "its training conditions, and the runtime cannot flag conditions outside it"
        )
    console.print(f"wrote {result.folder}")


@app.command("ensemble")
def ensemble_command(
    runs: Annotated[list[Path], typer.Argument(help="Two or more finished runs of one dataset.")],
    out: Annotated[Path, typer.Option(help="The ensemble's run folder.")],
    weights: Annotated[
        str, typer.Option(help="equal, or fitted by EM on the validation split.")
    ] = "equal",
    model_id: Annotated[
        str | None, typer.Option(help="Its name in cards and exports [ensemble.<dataset>].")
    ] = None,
) -> None:
    r"""Combine finished runs into an ensemble run, which eval, export and fly take."""
    from zoo.training.ensemble import make_ensemble

    result = make_ensemble(runs, out, weights=weights, model_id=model_id)
    members = ", ".join(f"{nll:.4f}" for nll in result.member_val_nll)
    console.print(
        f"{result.folder}: {len(result.weights)} members, weights "
        f"{', '.join(f'{w:.3f}' for w in result.weights)}; validation NLL {result.val_nll:.4f} "
        f"(members {members})"
    )


@app.command("bench")
def bench_command(
    export: Annotated[
        str, typer.Argument(help="An export folder, or a registry model's NAME[@VERSION].")
    ],
    json: Annotated[
        Path | None,
        typer.Option("--json", help="Results file [EXPORT/bench.json; runs/bench/NAME.json]."),
    ] = None,
    threads: Annotated[int, typer.Option(help="Threads of onnxruntime and of torch.")] = 1,
    torch: Annotated[bool, typer.Option(help="Time torch eager too, if the run is here.")] = True,
    seconds: Annotated[float, typer.Option(help="Seconds per measurement.")] = 0.5,
    threads_sweep: Annotated[
        bool,
        typer.Option("--threads-sweep", help="Also time one model shared by 1, 2 and 4 threads."),
    ] = False,
) -> None:
    r"""Time every graph: the runtime against the bare session and torch eager, batch 1 and
    1,024, the floor, a TRN frame and the loaded model's memory."""
    from zoo.core.files import write_json
    from zoo.export.bench import bench, bench_table, thread_sweep, thread_table

    results = bench(export, threads=threads, torch_eager=torch, seconds=seconds)
    console.print(bench_table(results))
    if threads_sweep:
        results["threads_sweep"] = thread_sweep(export, seconds=2 * seconds)
        console.print(thread_table(results["threads_sweep"]))
    # A pulled model's folder is the cache's, checked against its sha256: never written to.
    local = Path(export).is_dir()
    default = Path(export) / "bench.json" if local else Path("runs/bench") / f"{export}.json"
    path = json if json is not None else default
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, results)
    console.print(f"wrote {path}")


@app.command("fly")
def fly_command(
    flight: Annotated[Path, typer.Argument(help="Flight recipe TOML, e.g. flights/tiny.toml.")],
    model: Annotated[
        list[str],
        typer.Option(help="An export folder or registry name (K = 2); repeat for more models."),
    ],
    out: Annotated[Path | None, typer.Option(help="Output folder [runs/fly.<flight>].")] = None,
    particles: Annotated[int, typer.Option(help="Particles of the filter.")] = 1000,
    stages: Annotated[int, typer.Option(help="Likelihood tempering stages per update.")] = 1,
    seed: Annotated[int, typer.Option(help="Seed of the filter's randomness.")] = 0,
    estimator: Annotated[
        list[str] | None,
        typer.Option(
            help="Also fly every model with: gsf (Gaussian-sum filter) or ekf (Kalman filter "
            "robustified by the background), each in its own loop, from the model's params; "
            "or fix each frame from the same matches with gtsam (Levenberg–Marquardt on GTSAM "
            "factors; needs the gtsam extra). Repeat for more."
        ),
    ] = None,
    components: Annotated[
        int, typer.Option(help="The Gaussian-sum filter's cap on its components.")
    ] = 8,
    frame_error: Annotated[
        float,
        typer.Option(
            help="The error, px per axis, a frame's landmarks share, which gsf and ekf model "
            "(0: independent landmarks)."
        ),
    ] = 0.02,
    unfamiliar_power: Annotated[
        float | None,
        typer.Option(
            help="The power, in (0, 1], of each landmark beyond the model's unfamiliarity "
            "threshold (1: none tempered) [FilterSettings' default]."
        ),
    ] = None,
) -> None:
    r"""Fly every model in the loop of a simulated TRN flight, with dead reckoning beside."""
    from zoo.estimators import FilterSettings, flight_table, fly

    settings = FilterSettings(
        particles=particles,
        stages=stages,
        seed=seed,
        components=components,
        frame_error=frame_error,
        **({} if unfamiliar_power is None else {"unfamiliar_power": unfamiliar_power}),
    )
    results = fly(flight, model, out=out, settings=settings, estimators=estimator or ())
    console.print(flight_table(results))
    console.print(f"wrote {results['out']}/flight.json, tracks.png, errors.png and cdf.png")


@app.command("card")
def card_command(
    run_dir: Annotated[Path, typer.Argument(help="A run folder (scored by zoo eval).")],
    export: Annotated[
        Path | None, typer.Option(help="Its export folder: the card becomes its README.md.")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Card file [cards/models/<id>.md].")] = None,
) -> None:
    r"""Write the model card of a run, from its files (and its export's)."""
    from zoo.registry.card import write_model_card

    for path in write_model_card(run_dir, export=export, out=out):
        console.print(f"wrote {path}")


DEMO_MODELS = ("fixed-gaussian.trn-loop", "gmm.trn-loop")
r"""The shipped TRN models ``zoo quickstart`` flies: today's fixed Gaussian + background and
the learned mixture, trained on surfaces at every offset of the search window."""

RegistryOption = Annotated[
    str | None,
    typer.Option(help="A registry folder or http(s) URL [$ZOO_REGISTRY, else pretrained/]."),
]


@app.command("models")
def models_command(
    registry: RegistryOption = None,
    local: Annotated[
        Path | None, typer.Option(help="List the export folders under this folder instead.")
    ] = None,
) -> None:
    r"""List a registry's models (family, data, test NLL, latency, size, cached versions)."""
    from zoo.registry.catalogue import (
        catalogue,
        catalogue_table,
        registry_catalogue,
        registry_table,
    )

    if local is not None:
        console.print(catalogue_table(catalogue(local), local))
        return
    console.print(registry_table(*registry_catalogue(registry)))


@app.command("pull")
def pull_command(
    name: Annotated[str, typer.Argument(help="NAME[@VERSION], e.g. gmm.trn-loop.")],
    registry: RegistryOption = None,
    force: Annotated[bool, typer.Option(help="Fetch again, even if cached.")] = False,
) -> None:
    r"""Fetch a registry's model into the cache (sha256-verified); print its folder."""
    from zoo.registry import pull

    console.print(str(pull(name, registry=registry, force=force)), highlight=False)


@app.command("publish")
def publish_command(
    export: Annotated[
        Path, typer.Argument(help="An export folder, with README.md and bench.json.")
    ],
    registry: Annotated[Path, typer.Option(help="The registry folder to add it to.")],
    version: Annotated[str, typer.Option(help="Its version, MAJOR.MINOR.PATCH.")] = "1.0.0",
    command: Annotated[
        str | None, typer.Option(help="The command that trained it, kept in the index.")
    ] = None,
) -> None:
    r"""Add an export folder to a registry folder; a published version never changes."""
    from zoo.registry import publish

    entry = publish(export, registry, version=version, command=command)
    name = entry["card"]["model_id"]
    console.print(
        f"{name}@{version}: {len(entry['files'])} files, {entry['bytes'] / 1e6:.2f} MB, "
        f"in {registry}"
    )


@app.command("reproduce")
def reproduce_command(
    table: Annotated[str, typer.Argument(help="table1 (simulation) or table2 (TRN).")],
    column: Annotated[
        list[str] | None, typer.Option(help="A column (dataset) to run; repeat for more.")
    ] = None,
    family: Annotated[
        list[str] | None,
        typer.Option(help="A row (its name, or a family no row is named) to run; repeat."),
    ] = None,
    root: Annotated[Path, typer.Option(help="Folder of the cells.")] = Path("runs/reproduce"),
    workers: Annotated[int, typer.Option(help="Cells trained at once, one core each.")] = 1,
    quick: Annotated[
        bool, typer.Option(help="Tiny datasets, two epochs: tests the path, never a result.")
    ] = False,
    data_root: Annotated[Path, typer.Option(help="Folder of datasets.")] = Path("datasets"),
) -> None:
    r"""Reproduce the paper's Table I or II: datasets, trainings, metrics, exports, cards."""
    from zoo.reproduce import reproduce

    result = reproduce(
        table,
        root=root,
        columns=column,
        rows=family,
        workers=workers,
        quick=quick,
        data_root=data_root,
        command=" ".join(
            [
                "zoo reproduce",
                table,
                *(f"--column {name}" for name in column or []),
                *(f"--family {name}" for name in family or []),
                *([f"--workers {workers}"] if workers > 1 else []),
                *(["--quick"] if quick else []),
            ]
        ),
    )
    console.print(result.markdown.read_text(), markup=False, highlight=False, soft_wrap=True)
    console.print(f"wrote {result.markdown} and {result.json}")


@app.command()
def quickstart(
    out: Annotated[Path, typer.Option(help="Folder for datasets/ and runs/.")] = Path("."),
    recipe: Annotated[Path, typer.Option(help="The quickstart recipe.")] = Path(
        "datasets/quickstart.toml"
    ),
    flight: Annotated[Path, typer.Option(help="The flight the shipped TRN models fly.")] = Path(
        "flights/tiny.toml"
    ),
    registry: RegistryOption = None,
) -> None:
    r"""The main job: build the quickstart data, train a gmm, evaluate it against the truth,
    export it to ONNX and bench it; then fly the shipped TRN models in a particle filter."""
    from zoo.core.files import write_json
    from zoo.core.run_folder import CONFIG
    from zoo.data import build_dataset, load_recipe
    from zoo.data.info import summary_table
    from zoo.export import export_run, parity_table
    from zoo.export.bench import bench, bench_table
    from zoo.metrics.scoring import metrics_table
    from zoo.training.evaluate import evaluate_run
    from zoo.training.train import TrainConfig, train

    result = build_dataset(load_recipe(recipe), root=out / "datasets", workers=2, cards_dir=None)
    console.print(summary_table(result.folder))
    run = out / "runs" / f"gmm.{result.folder.parent.name}"
    trained = train(
        result.folder,
        "gmm",
        out=run,
        config=TrainConfig(max_epochs=60, batch_size=256, learning_rate=3e-3),
        resume=(run / CONFIG).exists(),
    )
    console.print(
        f"{run}: {trained.epochs} epochs, best validation NLL {trained.best_val_nll:.4f}"
    )
    console.print(metrics_table(evaluate_run(run)))
    exported = export_run(run, out=out / "export" / run.name)
    console.print(parity_table(exported.manifest))
    results = bench(exported.folder, seconds=0.2)
    console.print(bench_table(results))
    write_json(exported.folder / "bench.json", results)
    console.print(f"wrote {exported.folder} and its bench.json")

    from zoo.estimators import flight_table, fly
    from zoo.registry import pull

    folders = [pull(name, registry=registry) for name in DEMO_MODELS]
    flown = fly(flight, folders, out=out / "runs" / "fly.quickstart")
    console.print(flight_table(flown))
    console.print(f"wrote {flown['out']}/flight.json, tracks.png, errors.png and cdf.png")


def _warning_line(message: Warning | str, *_: Any, **__: Any) -> None:
    r"""Shows a warning as one line, as errors are."""
    print(f"warning: {message}", file=sys.stderr)


def run(argv: list[str]) -> int:
    r"""Runs the command line on ``argv`` and returns the exit code; errors are one line, and
    SIGINT or SIGTERM ends a command with one line and exit code 130 or 143."""
    try:
        with stop_on_signals(), warnings.catch_warnings():
            warnings.showwarning = _warning_line
            app(argv, prog_name="zoo")
    except SystemExit as stop:  # how the parser reports success, --help and usage errors
        return stop.code if isinstance(stop.code, int) else int(stop.code is not None)
    except Interrupted as stop:
        print(f"stopped by {stop.signal_name}: {stop}", file=sys.stderr)
        return stop.exit_code
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except Exception as error:  # noqa: BLE001 - the contract is one line, never a traceback
        print(f"error: {type(error).__name__}: {error}", file=sys.stderr)
        return 1
    return 0


def main() -> None:
    r"""Console-script entry point."""
    sys.exit(run(sys.argv[1:]))
