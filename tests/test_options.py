"""Option ranges declared beside their fields (perfception/options.py)."""

from __future__ import annotations

import dataclasses
import importlib
import math
from dataclasses import dataclass

import pytest

from perfception.options import ConfigError, JsonConfig, field_ranges, fraction, nonnegative, option, positive

#: every module that defines a shipped config
CONFIG_MODULES = (
    "perfception.dataset.engine",
    "perfception.dataset.job",
    "perfception.export.job",
    "perfception.geometry.depth_init.stage",
    "perfception.geometry.depth_init.tsdf",
    "perfception.geometry.poses",
    "perfception.geometry.synthetic.objects",
    "perfception.geometry.synthetic.room",
    "perfception.learn.augment",
    "perfception.learn.classification.train",
    "perfception.learn.segmentation.train",
    "perfception.radiance.config",
    "perfception.radiance.evaluate.render_job",
)


@dataclass(frozen=True)
class Toy(JsonConfig):
    count: int = positive(3)
    weight: float = nonnegative(0.0)
    share: float | None = fraction(0.5)
    side: int = option(8, at_least=2)
    free: float = -1.0


@dataclass(frozen=True)
class ToyChild(Toy):
    count: int = 7  # a new default, the base's range


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("count", 0, "count = 0: must be positive"),
        ("weight", -0.5, "weight = -0.5: must not be negative"),
        ("share", 1.5, r"share = 1.5: must lie in \[0, 1\]"),
        ("side", 1, "side = 1: must be at least 2"),
        ("free", math.nan, "free = nan: is not a finite number"),
    ],
)
def test_a_value_out_of_its_declared_range_is_refused_naming_the_field(field, value, message):
    with pytest.raises(ConfigError, match=message):
        Toy(**{field: value})
    assert Toy(share=None).share is None  # an option that is off passes


def test_a_subclass_with_a_new_default_keeps_its_bases_range():
    assert ToyChild().count == 7
    with pytest.raises(ConfigError, match="count = 0"):
        ToyChild(count=0)
    assert set(field_ranges(ToyChild)) == {"count", "weight", "share", "side"}


def _shipped_configs():
    for name in CONFIG_MODULES:
        module = importlib.import_module(name)
        for obj in vars(module).values():
            if isinstance(obj, type) and issubclass(obj, JsonConfig) and obj.__module__ == name:
                yield obj


def _outside(r) -> float:
    if r.above is not None:
        return r.above
    if r.at_least is not None:
        return r.at_least - 0.5
    return r.at_most + 0.5


def test_every_shipped_config_refuses_each_ranged_field_just_outside_its_range():
    checked = 0
    for cls in _shipped_configs():
        base = cls() if all(f.default is not dataclasses.MISSING for f in dataclasses.fields(cls)) else None
        if base is None:
            continue
        for name, r in field_ranges(cls).items():
            bad = _outside(r)
            with pytest.raises(ConfigError, match=rf"^{name} = "):
                dataclasses.replace(base, **{name: bad})
            checked += 1
    assert checked > 80  # the ranges of every config, not a handful
