r"""Tests for the zoo.sim.ranges module."""

import dataclasses

import pytest

from zoo.sim import DEFAULT_BOUNDS, DEFAULT_RANGES, IMAGE_RANGES, SGEDRanges


def test_defaults():
    assert DEFAULT_BOUNDS == (-4.0, 4.0)
    assert DEFAULT_RANGES == SGEDRanges()
    assert hash(DEFAULT_RANGES) == hash(SGEDRanges())
    assert IMAGE_RANGES.scale[0] >= (DEFAULT_BOUNDS[1] - DEFAULT_BOUNDS[0]) / 32

    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULT_RANGES.loc = (0.0, 1.0)


def test_from_mapping():
    r = SGEDRanges.from_mapping({"loc": [-1, 1], "kurtosis": [2, 2]})

    assert r.loc == (-1.0, 1.0)
    assert isinstance(r.loc[0], float)
    assert r.kurtosis == (2.0, 2.0)
    assert r.scale == DEFAULT_RANGES.scale

    r = SGEDRanges.from_mapping({"loc": [-1, 1]}, base=IMAGE_RANGES)
    assert r.scale == IMAGE_RANGES.scale
    assert SGEDRanges.from_mapping({}) == DEFAULT_RANGES


def test_unknown_field():
    with pytest.raises(ValueError, match="unknown simulator field 'foo'"):
        SGEDRanges.from_mapping({"loc": [0, 1], "foo": [0, 1]})


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("loc", (1.0, -1.0), r"loc must satisfy low <= high, got \(1.0, -1.0\)"),
        ("rotation", (0.0, float("inf")), "rotation must satisfy low <= high"),
        ("weight_logit", (0.0, 1.0, 2.0), "weight_logit must be a pair"),
        ("scale", "ab", "scale must be a pair"),
        ("scale", (0.0, 1.0), "scale must be positive, got low = 0.0"),
        ("skew", (-1.0, 0.5), r"skew must lie in \(-1, 1\)"),
        ("skew", (0.0, 1.0), r"skew must lie in \(-1, 1\)"),
        ("kurtosis", (-1.0, 2.0), "kurtosis must be positive, got low = -1.0"),
    ],
)
def test_invalid(field, value, message):
    with pytest.raises(ValueError, match=message):
        SGEDRanges(**{field: value})
    with pytest.raises(ValueError, match=message):
        SGEDRanges.from_mapping({field: value})
