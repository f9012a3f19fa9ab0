r"""The human-readable summary of a dataset's manifest that ``zoo data info`` prints."""

__all__ = ["summary_table"]

from pathlib import Path

from rich.table import Table

from zoo.data.manifest import read_manifest


def summary_table(folder: Path) -> Table:
    r"""A table of what the dataset in ``folder`` holds, from its manifest and its files.

    Raises:
        InputError: The folder holds no finished dataset.
    """
    manifest = read_manifest(folder)
    disk_bytes = sum(path.stat().st_size for path in folder.iterdir() if path.is_file())
    table = Table(title=f"{manifest['name']}@{manifest['version']}", show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    lower, upper = manifest["bounds"]["lower"], manifest["bounds"]["upper"]
    table.add_row("source", manifest["source"])
    table.add_row("K", str(manifest["K"]))
    table.add_row("condition shape", str(tuple(manifest["condition_shape"])))
    if manifest.get("condition_names"):
        table.add_row("condition names", ", ".join(manifest["condition_names"]))
    table.add_row(
        "bounds", ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(lower, upper, strict=True))
    )
    truth = manifest["truth"]
    modes = truth and truth["modes"]
    table.add_row("ground truth", f"MM-SGED, {modes} mode{'s' * (modes > 1)}" if truth else "none")
    for split, entry in manifest["splits"].items():
        nll = entry["true_nll"]
        table.add_row(
            split,
            f"{entry['rows']:,} rows in {len(entry['shards'])} shards, "
            f"{entry['bytes'] / 2**20:.2f} MiB, "
            f"{entry['out_of_bounds_fraction']:.3%} out of bounds"
            + (f", true NLL {nll['mean']:.3f} ± {nll['standard_error']:.3f}" if nll else ""),
        )
    geometry = manifest.get("geometry")
    if geometry:
        table.add_row(
            "matching",
            f"{geometry['template_size']} px template in a {geometry['window_size']} px window, "
            f"surface {geometry['surface_shape'][0]}², re-centred {geometry['recentring']}",
        )
    for key, names in (manifest.get("labels") or {}).items():
        counts = {name: 0 for name in names}
        for entry in manifest["splits"].values():
            for name in names:
                counts[name] += entry["labels"][key][name]
        total = sum(counts.values())
        table.add_row(
            key.replace("_", " "),
            ", ".join(f"{name} {count / total:.1%}" for name, count in counts.items()),
        )
    table.add_row("bytes on disk", f"{disk_bytes:,} ({disk_bytes / 2**20:.2f} MiB)")
    table.add_row("recipe hash", manifest["recipe_hash"])
    recipe = manifest["recipe"]
    options = ", ".join(f"{key}={value}" for key, value in recipe["options"].items())
    table.add_row(
        "recipe",
        f"seed={recipe['seed']}, shard_rows={recipe['shard_rows']}, {options}",
    )
    return table
