"""Recipe parsing: defaults, hashing and every bad field's error."""

import pytest

from zoo.data.recipe import load_recipe, parse_recipe
from zoo.errors import InputError

VALID = {
    "name": "demo",
    "version": "1.0.0",
    "source": "sged-scalar",
    "seed": 3,
    "K": 2,
    "splits": {"train": 10, "val": 5, "test": 5},
}


def test_defaults_are_filled_and_hashed():
    recipe = parse_recipe(dict(VALID))
    assert recipe.shard_rows == 25_000
    assert recipe.bounds == ((-4.0, -4.0), (4.0, 4.0))
    assert recipe.options["modes"] == 3 and recipe.options["knots"] == 8
    assert set(recipe.options) >= {"loc", "scale", "skew", "kurtosis", "rotation"}
    # Spelling out a default changes nothing; changing a value changes the hash.
    explicit = parse_recipe({**VALID, "shard_rows": 25_000})
    assert explicit.hash == recipe.hash
    assert parse_recipe({**VALID, "seed": 4}).hash != recipe.hash


def test_per_dimension_bounds():
    recipe = parse_recipe({**VALID, "bounds": [[-1, 1], [-2, 3]]})
    assert recipe.bounds == ((-1.0, -2.0), (1.0, 3.0))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"colour": "red"}, "unknown field 'colour'"),
        ({"source": "sged-magic"}, "unknown source 'sged-magic'"),
        ({"simulator": {"wobble": 1}}, "unknown simulator field 'wobble'"),
        ({"simulator": {"skew": [-1.0, 0.5]}}, "skew"),
        ({"simulator": {"skew": [0.0, 1.2]}}, "skew"),
        ({"simulator": {"kurtosis": [0.0, 2.0]}}, "kurtosis"),
        ({"simulator": {"scale": [-0.1, 2.0]}}, "scale"),
        ({"simulator": {"scale": [2.0, 1.0]}}, "scale"),
        ({"K": 0}, "K must be at least 1"),
        ({"K": "two"}, "field 'K' must be int"),
        ({"version": "v1"}, "MAJOR.MINOR.PATCH"),
        ({"name": "Has Space"}, "name"),
        ({"splits": {"train": 10, "val": 5}}, "missing field 'test'"),
        ({"splits": {"train": 0, "val": 5, "test": 5}}, "at least 1 row"),
        ({"bounds": [1.0, -1.0]}, "below its upper bound"),
        ({"bounds": [[-1, 1], [-1, 1], [-1, 1]]}, "3 [low, high] pairs but K is 2"),
        ({"source": "sged-image"}, "K must be 2"),
        ({"import": {"path": "x.npz"}}, "takes no [import] table"),
    ],
)
def test_bad_fields_are_refused(change, message):
    data = {**VALID, **change}
    if change.get("source") == "sged-image":
        data["K"] = 3
    with pytest.raises(InputError, match=message.replace("[", r"\[")):
        parse_recipe(data)


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(InputError, match="cannot read recipe"):
        load_recipe(tmp_path / "absent.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text('name = "x\n')
    with pytest.raises(InputError, match="does not parse"):
        load_recipe(broken)


def test_image_source_defaults_to_ranges_its_pixels_resolve():
    image = parse_recipe({**VALID, "source": "sged-image"})
    assert image.options["scale"] == [0.25, 0.8]
    assert parse_recipe(dict(VALID)).options["scale"] == [0.1, 0.8]
