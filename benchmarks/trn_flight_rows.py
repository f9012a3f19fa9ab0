"""trn-flight rows per CPU second on a 2048 px map, procedural and an orthophoto, by stage.

The rate is rows per CPU second (`time.process_time`) of the `trn-flight` source's `rows` in
this process, best of the repeats, with the recipe's default offsets (uniform over the whole
±16 px search range, so nearly every block grows its scene patches); the one-off build of the
map and its landmark database (`Flight.from_recipe`) is timed apart. The orthophoto is
scikit-image's moon (512 px) mirrored out to 2048 px, or, without scikit-image, a procedural
map saved as `.npy`. The stage table splits a row's CPU time into cropping the patches, the
camera (`zoo.trn.camera.capture`), NCC and matching (re-centring, refinement, classes). Prints
tables and writes benchmarks/results/trn_flight_rows.json.

    OMP_NUM_THREADS=1 python benchmarks/trn_flight_rows.py [--rows 4096] [--repeats 3]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from zoo.core.machine import describe_machine  # noqa: E402
from zoo.data.recipe import load_recipe  # noqa: E402
from zoo.data.sources import FlightRows  # noqa: E402
from zoo.trn import CLASSES, ncc_surface, recentre, refine  # noqa: E402
from zoo.trn.camera import capture  # noqa: E402
from zoo.trn.flight import scene_growth  # noqa: E402
from zoo.trn.matching import classify, second_peak  # noqa: E402
from zoo.trn.source import _BLOCK as BLOCK  # noqa: E402
from zoo.trn.terrain_map import TerrainMap, crop  # noqa: E402

TARGET = 2_000
SIZE = 2048

FLIGHT = """name = "bench"
seed = 17
frames = 2
[map]
{map}
[camera]
footprint = 640
"""
RECIPE = """name = "bench"
version = "1.0.0"
source = "trn-flight"
seed = 1
[splits]
train = 1
val = 1
test = 1
[flight]
recipe = "flight.toml"
"""


def orthophoto(path: Path) -> str:
    """Writes the 2048 px orthophoto to `path`; returns where it came from."""
    try:
        from skimage.data import moon
    except ImportError:
        terrain = TerrainMap.procedural(np.random.default_rng(3), SIZE, 512)
        np.save(path, terrain.reference)
        return "procedural map saved as .npy (scikit-image not installed)"
    image = moon().astype(np.float32) / 255
    np.save(path, np.pad(image, (0, SIZE - image.shape[0]), mode="symmetric"))
    return "skimage.data.moon(), 512 px, mirrored out to 2048 px"


def open_source(folder: Path, map_table: str) -> tuple[FlightRows, dict[str, float]]:
    """The source of a recipe over the map, and the CPU and wall seconds its build took."""
    (folder / "flight.toml").write_text(FLIGHT.format(map=map_table))
    (folder / "data.toml").write_text(RECIPE)
    recipe = load_recipe(folder / "data.toml")
    cpu, wall = time.process_time(), time.perf_counter()
    source = FlightRows(recipe)
    build = {"cpu_s": time.process_time() - cpu, "wall_s": time.perf_counter() - wall}
    return source, build


def per_core(source: FlightRows, rows: int, repeats: int) -> float:
    """Best rows per CPU second of `rows` rows of the source."""
    source.rows("train", 0, 64, np.random.SeedSequence(0))
    best = 0.0
    for repeat in range(repeats):
        seed = np.random.SeedSequence(1 + repeat)
        start = time.process_time()
        source.rows("train", 0, rows, seed)
        best = max(best, rows / (time.process_time() - start))
    return best


def stages(source: FlightRows, rows: int, repeats: int) -> dict[str, float]:
    """CPU microseconds per row of each stage, in the source's blocks, best of repeats."""
    surfaces = source.simulator
    config, flight, offsets = surfaces.config, surfaces.flight, surfaces.offsets
    T, W, P, C = (
        config.template_size,
        config.window_size,
        config.patch_size,
        surfaces.condition_shape[0],
    )
    corner = (P - T) // 2
    names = ("crop", "camera", "ncc", "matching")
    best = dict.fromkeys(names, math.inf)
    for repeat in range(repeats):
        rng = np.random.default_rng(100 + repeat)
        spent = np.zeros(len(names))
        for _ in range(rows // BLOCK):
            clock = [time.process_time()]
            landmark = rng.integers(len(flight.landmarks), size=BLOCK)
            offset = offsets.draw(rng, BLOCK)
            angle = np.radians(rng.uniform(-config.rotation, config.rotation, BLOCK))
            scale = 1 + rng.uniform(-config.scale, config.scale, BLOCK)
            grow = scene_growth(config, offset)
            points = flight.landmarks[landmark]
            reference = crop(flight.map.reference, points, P)
            scene = crop(flight.map.scene, points, P + 2 * grow)
            clock.append(time.process_time())
            window = capture(rng, scene, W, offset, angle, scale, config.effects)
            clock.append(time.process_time())
            surface = ncc_surface(reference[:, corner : corner + T, corner : corner + T], window)
            clock.append(time.process_time())
            condition, peak = recentre(surface, C)
            residual = (W - T) / 2 + offset - peak - refine(condition)
            classify(residual, condition[:, C // 2, C // 2], second_peak(surface, peak))
            clock.append(time.process_time())
            spent += np.diff(clock)
        for name, value in zip(names, spent, strict=True):
            best[name] = min(best[name], 1e6 * value / (rows // BLOCK * BLOCK))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=4096, help="rows per measurement")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs")
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/trn_flight_rows.json")
    )
    args = parser.parse_args()

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for name in ("procedural", "orthophoto"):
            (folder / name).mkdir()
        maps = {
            "procedural": (f"size = {SIZE}\ntile = 512", "procedural terrain, 512 px tiles"),
            "orthophoto": ('image = "ortho.npy"', orthophoto(folder / "orthophoto/ortho.npy")),
        }
        for name, (table, what) in maps.items():
            source, build = open_source(folder / name, table)
            draw = source.simulator.draw(np.random.default_rng(7), args.rows)
            results[name] = {
                "map": what,
                "map_size": source.geometry["map_size"],
                "landmarks": source.geometry["landmarks"],
                "offsets": source.geometry["max_offset"],
                "map_build": build,
                "rows": args.rows,
                "rows_per_cpu_s": per_core(source, args.rows, args.repeats),
                "stages_cpu_us_per_row": stages(source, args.rows, args.repeats),
                "class_mix": {
                    label: float(np.mean(draw.match_class == i)) for i, label in enumerate(CLASSES)
                },
            }

    console = Console()
    table = Table(title=f"trn-flight rows on a {SIZE} px map (offsets within ±16 px, 1 thread)")
    columns = ("map", "landmarks", "build CPU s", "rows / CPU s", "target", "inliers")
    for column in columns:
        table.add_column(column, justify="left" if column == "map" else "right")
    for name, result in results.items():
        table.add_row(
            name,
            f"{result['landmarks']:,}",
            f"{result['map_build']['cpu_s']:.2f}",
            f"{result['rows_per_cpu_s']:,.0f}",
            f"≥ {TARGET:,}",
            f"{result['class_mix']['inlier']:.1%}",
        )
    console.print(table)
    stage_table = Table(title=f"CPU µs per row by stage (blocks of {BLOCK} rows)")
    stage_table.add_column("map")
    for key in ("crop", "camera", "ncc", "matching"):
        stage_table.add_column(key, justify="right")
    for name, result in results.items():
        stage_table.add_row(
            name, *(f"{value:.0f}" for value in result["stages_cpu_us_per_row"].values())
        )
    console.print(stage_table)
    info = {
        **describe_machine(),
        "load_average": list(os.getloadavg()),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "numpy": np.__version__,
    }
    console.print(f"machine: {info['cpu']}, {info['cores']} cores")
    output = {"machine": info, "map_size": SIZE, "target_rows_per_cpu_s": TARGET, **results}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(output, indent=2) + "\n")
    console.print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
