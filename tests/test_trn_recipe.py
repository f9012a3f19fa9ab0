"""trn-surface recipes: defaults, geometry and every bad field's error."""

import pytest

from zoo.data.recipe import parse_recipe
from zoo.errors import InputError
from zoo.trn import TRNConfig

VALID = {
    "name": "trn",
    "version": "1.0.0",
    "source": "trn-surface",
    "seed": 1,
    "splits": {"train": 10, "val": 5, "test": 5},
}


def test_defaults_and_geometry():
    recipe = parse_recipe(dict(VALID))
    assert recipe.K == 2 and recipe.bounds == ((-20.5, -20.5), (20.5, 20.5))
    config = TRNConfig.from_mapping(recipe.options)
    assert (config.template_size, config.window_size, config.surface_size) == (32, 64, 33)
    assert config.condition_size == 41 and config.patch_size >= 64 * 1.03 + 8
    assert TRNConfig.from_mapping(config.to_mapping()) == config
    # The bounds set the condition: 2B pixels, one per residual bin.
    narrow = parse_recipe({**VALID, "bounds": [-16.5, 16.5]})
    assert narrow.bounds == ((-16.5, -16.5), (16.5, 16.5)) and narrow.hash != recipe.hash
    small = parse_recipe({**VALID, "simulator": {"template_size": 16, "window_size": 32}})
    assert small.bounds[1] == (12.5, 12.5)
    assert parse_recipe({**VALID, "simulator": {"cloud": 0.5}}).hash != recipe.hash
    # A crop sets the condition's side alone: the bounds still hold every residual.
    loop = {"max_offset": 16.0}
    whole = parse_recipe({**VALID, "simulator": loop})
    cropped = parse_recipe({**VALID, "simulator": {**loop, "crop": 41}})
    assert cropped.bounds == whole.bounds == ((-32.5, -32.5), (32.5, 32.5))
    config = TRNConfig.from_mapping(cropped.options)
    assert (
        config.condition_size == 41 and TRNConfig.from_mapping(whole.options).condition_size == 65
    )
    assert TRNConfig.from_mapping(config.to_mapping()) == config and cropped.hash != whole.hash
    near = parse_recipe({**VALID, "simulator": {**loop, "near_fraction": 0.5}})
    config = TRNConfig.from_mapping(near.options)
    assert (config.near_fraction, config.near_offset) == (0.5, 4.0) and near.hash != whole.hash
    assert TRNConfig.from_mapping(config.to_mapping()) == config
    # Without near rows, near_offset plays no part: a recipe of offsets below it stays valid.
    small = parse_recipe({**VALID, "simulator": {"max_offset": 2.0}})
    assert TRNConfig.from_mapping(small.options).max_offset == 2.0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"simulator": {"template_size": 80}}, "must be smaller than window_size"),
        ({"simulator": {"template_size": 31}}, "must be even"),
        ({"simulator": {"max_offset": 40.0}}, "max_offset must lie in"),
        ({"simulator": {"wobble": 1}}, "unknown simulator field 'wobble'"),
        ({"simulator": {"terrain": {"desert": 1.0}}}, "unknown terrain 'desert'"),
        ({"simulator": {"terrain": {"urban": 0.0}}}, "positive sum"),
        ({"simulator": {"cloud": 1.5}}, "cloud is a probability"),
        ({"simulator": {"blur": [2.0, 1.0]}}, "blur must be a [low, high] pair"),
        ({"simulator": {"noise": 0.1}}, "noise must be a [low, high] pair"),
        ({"simulator": {"image": "x.png", "terrain": {"urban": 1.0}}}, "not both"),
        ({"K": 3}, "K must be 2"),
        ({"bounds": [-16.0, 16.0]}, "2B an odd number of pixels"),
        ({"bounds": [[-16.5, 16.5], [-12.5, 12.5]]}, "[-B, B] in both dimensions"),
        ({"bounds": [-10.5, 16.5]}, "[-B, B] in both dimensions"),
        ({"simulator": {"image": "absent.png"}}, "cannot read terrain image"),
        ({"simulator": {"near_fraction": 1.5}}, "near_fraction is a share in [0, 1]"),
        (
            {"simulator": {"near_fraction": 0.5, "near_offset": 6.0}},
            "near_offset must lie in [0, max_offset = 4]",
        ),
        ({"simulator": {"crop": 40}}, "crop must be an odd number of pixels of at least 3"),
        ({"simulator": {"crop": 1}}, "crop must be an odd number of pixels of at least 3"),
        ({"simulator": {"crop": "41"}}, "crop must be an odd number of pixels of at least 3"),
        ({"simulator": {"crop": True}}, "crop must be an odd number of pixels of at least 3"),
    ],
)
def test_bad_fields_are_refused(change, message, tmp_path):
    data = {**VALID, **change}
    with pytest.raises(InputError, match=message.replace("[", r"\[").replace("(", r"\(")):
        parse_recipe(data, folder=tmp_path)
