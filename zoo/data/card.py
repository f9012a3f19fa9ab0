r"""Dataset cards: a datasheet in Markdown whose every number comes from the manifest.

References:
    | Datasheets for Datasets (Gebru et al., 2021)
    | https://arxiv.org/abs/1803.09010
"""

__all__ = ["CARD", "check_dataset_card", "dataset_card", "write_dataset_card"]

import re
from pathlib import Path
from typing import Any

from zoo.errors import InputError

CARD = "card.md"
_RECIPE_HASH = re.compile(r"^recipe_hash: ([0-9a-f]+)$", re.MULTILINE)

SOURCE_TEXT = {
    "sged-scalar": (
        "the analytic error simulator of Acharya et al. (2025), scalar-conditioned: mixtures of "
        "multivariate skewed generalised error distributions (MM-SGED) whose parameters are drawn "
        "at knots in (-1, 1) and interpolated by monotone cubic Hermite splines, so the density "
        "varies smoothly with the condition x"
    ),
    "sged-param": (
        "the analytic error simulator of Acharya et al. (2025), parameter-conditioned: one "
        "rotated multivariate SGED per row whose parameter vector is the condition"
    ),
    "sged-image": (
        "the analytic error simulator of Acharya et al. (2025), image-conditioned: one rotated "
        "2-D SGED per row, the condition an image of its true density over the residual bounds"
    ),
    "trn-surface": (
        "the TRN-style surface simulator (after Acharya et al. (2025), Section V): a landmark "
        "template cut from a reference map (procedural terrain or a user's orthophoto) is "
        "matched by normalised cross-correlation over the camera's search window, seen with a "
        "sub-pixel true offset, small rotation and scale errors, illumination change, shadows, "
        "clouds, content change, blur and sensor noise; the condition is the similarity surface "
        "re-centred on its peak and the residual the true minus the matched location in pixels"
    ),
    "trn-flight": (
        "the TRN-style surfaces of a simulated flight's own landmarks (after Acharya et al. "
        "(2025), Section V): landmarks drawn from the flight's database, the most textured "
        "templates of its map (procedural terrain or a user's orthophoto), are matched by "
        "normalised cross-correlation over the camera's search window as the flight matches "
        "them, seen with a sub-pixel true offset, small rotation and scale errors and the "
        "flight's camera effects; the condition is the similarity surface re-centred on its "
        "peak and the residual the true minus the matched location in pixels"
    ),
    "import": "a residual log recorded by a user's own system and imported unchanged",
}


def dataset_card(manifest: dict[str, Any]) -> str:
    r"""The dataset card of a manifest, with YAML front matter."""
    name, version, K = manifest["name"], manifest["version"], manifest["K"]
    splits = manifest["splits"]
    truth = manifest["truth"]
    recipe = manifest["recipe"]
    lower, upper = manifest["bounds"]["lower"], manifest["bounds"]["upper"]
    bounds = ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(lower, upper, strict=True))
    front = [
        "---",
        f"name: {name}",
        f"version: {version}",
        f"source: {manifest['source']}",
        f"K: {K}",
        f"condition_shape: {manifest['condition_shape']}",
        f"rows: {manifest['rows']}",
        f"bytes: {manifest['bytes']}",
        f"recipe_hash: {manifest['recipe_hash']}",
        f"ground_truth: {truth is not None}",
        "---",
    ]
    table = [
        "| split | rows | shards | MiB | out of bounds | residual mean | residual std "
        "| true NLL |",
        "| --- | ---: | ---: | ---: | ---: | --- | --- | --- |",
    ]
    for split, entry in splits.items():
        nll = entry["true_nll"]
        table.append(
            f"| {split} | {entry['rows']:,} | {len(entry['shards'])} | "
            f"{entry['bytes'] / 2**20:.2f} | {entry['out_of_bounds_fraction']:.4%} | "
            f"{_vector(entry['residual_mean'])} | {_vector(entry['residual_std'])} | "
            + (f"{nll['mean']:.3f} ± {nll['standard_error']:.3f} |" if nll else "n/a |")
        )
    truth_text = (
        f"Every row also stores its true density (an MM-SGED of up to {truth['modes']} modes) in "
        "the `truth/` group, with the true log density of its residual, so metrics can be "
        "computed against the truth. The true NLL (mean ± standard error, nats) is the "
        "perfect reference no model can beat in expectation."
        if truth
        else "There is no ground-truth density: metrics are computed from the residuals alone."
    )
    names = manifest.get("condition_names")
    lines = [
        *front,
        "",
        f"# Dataset card: {name}@{version}",
        "",
        "## Motivation",
        "",
        "Training and evaluating deep models of non-Gaussian aleatoric uncertainty: conditional "
        f"densities p(eps | x) of a {K}-dimensional residual eps given a condition x, as in "
        "*Deep Modeling of Non-Gaussian Aleatoric Uncertainty* (Acharya et al., IEEE RA-L 2025).",
        *(["", manifest["description"]] if manifest.get("description") else []),
        "",
        "## Composition",
        "",
        f"{manifest['rows']:,} (condition, residual) pairs; condition shape "
        f"{tuple(manifest['condition_shape'])}"
        + (f" ({', '.join(names)})" if names else "")
        + f", residual dimension K = {K}, residual bounds {bounds}. {truth_text}",
        "",
        *table,
        "",
        *_geometry(manifest),
        *_label_tables(manifest),
        "## Collection process",
        "",
        f"Generated by `zoo build-data` from {SOURCE_TEXT[manifest['source']]}. The recipe "
        f"(seed {recipe['seed']}, {recipe['shard_rows']:,} rows per shard) determines every "
        "byte: each shard draws from its own child of the recipe's seed, so any number of "
        "workers or shard jobs gives the same files.",
        "",
        "## Uses",
        "",
        "Maximum-likelihood training of conditional density models (`zoo train`) and their "
        "evaluation by NLL, Hellinger distance and calibration (`zoo eval`). Simulated residuals "
        "test whether a model family can represent skew, kurtosis, correlation, "
        "heteroscedasticity and multimodality; they are no substitute for a system's own logs.",
        "",
        "## Maintenance",
        "",
        f"Rebuild with `zoo build-data` from the committed recipe; check with `zoo verify "
        f"{name}@{version}`, which compares every shard with its sha256 in `manifest.json`. A "
        "change to the recipe must come with a new version: building an existing version from a "
        "different recipe is refused.",
        "",
    ]
    return "\n".join(lines)


def check_dataset_card(recipe_hash: str, name: str, version: str, cards_dir: Path) -> None:
    r"""Checks that the card of ``name@version`` in ``cards_dir``, if there is one, is of the
    recipe of ``recipe_hash``: a changed recipe (a new crop, other offsets) must come with a
    new version, and the card of the one that was built stays as it is.

    Raises:
        InputError: The card holds another recipe's hash.
    """
    path = cards_dir / f"{name}-{version}.md"
    if not path.is_file():
        return
    found = _RECIPE_HASH.search(path.read_text())
    if found is not None and found.group(1) != recipe_hash:
        raise InputError(
            f"{path} is the card of another recipe of {name}@{version} (hash "
            f"{found.group(1)[:12]}…, this recipe's {recipe_hash[:12]}…): give the changed "
            "recipe a new version"
        )


def write_dataset_card(manifest: dict[str, Any], folder: Path, cards_dir: Path | None) -> None:
    r"""Writes the card beside the manifest and, if given, into ``cards_dir``."""
    text = dataset_card(manifest)
    (folder / CARD).write_text(text)
    if cards_dir is not None:
        cards_dir.mkdir(parents=True, exist_ok=True)
        (cards_dir / f"{manifest['name']}-{manifest['version']}.md").write_text(text)


def _geometry(manifest: dict[str, Any]) -> list[str]:
    r"""A paragraph on the matching geometry of a TRN dataset, empty for other sources."""
    geometry = manifest.get("geometry")
    if not geometry:
        return []
    offsets = f"±{geometry['max_offset']:g} px of the window centre per axis"
    if geometry.get("near_fraction"):
        offsets = (
            f"±{geometry['near_offset']:g} px of the window centre per axis in "
            f"{geometry['near_fraction']:.0%} of the rows, ±{geometry['max_offset']:g} px in "
            "the others"
        )
    side = geometry["condition_shape"][0]
    bins = round(manifest["bounds"]["upper"][0] - manifest["bounds"]["lower"][0])
    pixels = (
        f"{side}² pixels, one per residual bin of 1 px"
        if side == bins
        else f"{side}² pixels about the peak, within residual bounds {bins} px wide"
    )
    flight = (
        f"The landmarks are drawn uniformly from the {geometry['landmarks']:,} of flight "
        f"{geometry['flight']}'s database, on its {geometry['map_size'][0]}×"
        f"{geometry['map_size'][1]} px {geometry['map']} map. "
        if "flight" in geometry
        else ""
    )
    return [
        f"{flight}Templates of {geometry['template_size']} px are matched over search windows of "
        f"{geometry['window_size']} px (a {geometry['search_range']} px search range, "
        f"{geometry['surface_shape'][0]}² placements); the true landmark lies within "
        f"{offsets}. Conditions are the "
        f"surfaces re-centred on their peaks ({geometry['recentring']}), "
        f"{pixels}. A match is an "
        f"outlier when its peak is more than {geometry['outlier_radius']:g} px from the truth, "
        f"multi-peak when a second peak of at least {geometry['strong_peak']:g} reaches "
        f"{geometry['multi_peak_ratio']:.0%} of the highest.",
        "",
    ]


def _label_tables(manifest: dict[str, Any]) -> list[str]:
    r"""One table per label (match class, terrain): the fraction of each split's rows."""
    lines: list[str] = []
    for key, names in (manifest.get("labels") or {}).items():
        title = key.replace("_", " ")
        lines += [
            f"| {title} | " + " | ".join(manifest["splits"]) + " |",
            "| --- |" + " ---: |" * len(manifest["splits"]),
        ]
        for name in names:
            cells = [
                f"{entry['labels'][key][name] / entry['rows']:.1%}"
                for entry in manifest["splits"].values()
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _vector(values: list[float]) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in values) + "]"
