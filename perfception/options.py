"""What every config dataclass shares: field documentation read from the
class docstring, validation that names the field, and overrides applied to a
preset (nested configs included).

The configs are frozen dataclasses and the single source of truth for an
option: its name, type, default and help text (the ``Attributes:`` section of
the class docstring, Google style). :mod:`perfception.cli` turns them into
command-line options; this module has nothing to do with ``argparse``. One
codec writes every config as JSON and reads it back (:func:`config_to_json`,
:func:`config_from_json`, and the :class:`JsonConfig` mixin that gives a
config ``to_json`` / ``from_json``), nested configs and tuples included.

A field's range is declared with its default (:func:`positive`,
:func:`nonnegative`, :func:`fraction`, :func:`option`, as pydantic's
``Field(gt=0)``) and checked by :class:`JsonConfig`'s ``__post_init__``: a
config cannot exist with a value out of range, and ``--help`` shows the range.

>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Demo(JsonConfig):
...     '''Attributes:
...         size: edge length in voxels.
...     '''
...     size: int = positive(4)
>>> field_docs(Demo)["size"]
'edge length in voxels.'
>>> apply_overrides(Demo(), {"size": 8})
Demo(size=8)
>>> Demo(size=0)
Traceback (most recent call last):
...
perfception.options.ConfigError: size = 0: must be positive. Fix: give a value above 0.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import typing
from functools import cache
from pathlib import Path
from types import UnionType
from typing import Any, Literal, Union, get_args, get_origin

from .errors import InputError


class ConfigError(InputError):
    """A config value out of its range, with the field it belongs to
    (``field`` is dotted for nested configs: ``tsdf.voxel_size``), so the
    command line can name the option instead."""

    def __init__(self, field: str, value: Any, problem: str, fix: str = ""):
        self.field, self.value, self.reason = field, value, problem
        super().__init__(None, f"{field} = {value!r}: {problem}", fix)

    def nested(self, parent: str) -> ConfigError:
        """The same error, its field seen from an enclosing config."""
        return ConfigError(f"{parent}.{self.field}", self.value, self.reason, self.fix)


@cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: help}`` from the ``Attributes:`` section of ``cls``'s
    docstring (Google style; ``a, b: text`` documents both; continuation lines
    are indented deeper); a subclass inherits its bases' entries. Fields
    without an entry are left out."""
    inherited: dict[str, str] = {}
    for base in reversed(cls.__mro__[1:]):
        if dataclasses.is_dataclass(base):
            inherited.update(_own_field_docs(base))
    return {**inherited, **_own_field_docs(cls)}


def _own_field_docs(cls: type) -> dict[str, str]:
    doc = cls.__dict__.get("__doc__") or ""
    lines = doc.expandtabs().splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:")
    except StopIteration:
        return {}
    # The first line may sit right after the opening quotes: its indent is 0.
    entry = re.compile(r"^(\s*)([A-Za-z_][\w, ]*):\s*(.*)$")
    docs: dict[str, str] = {}
    names: list[str] = []
    indent = None
    for line in lines[start + 1 :]:
        if not line.strip():
            continue
        m = entry.match(line)
        depth = len(line) - len(line.lstrip())
        if m and (indent is None or depth <= indent):
            indent = depth
            names = [n.strip() for n in m.group(2).split(",")]
            for n in names:
                docs[n] = m.group(3).strip()
        elif names and indent is not None and depth > indent:
            for n in names:
                docs[n] = f"{docs[n]} {line.strip()}".strip()
        else:
            break
    return docs


def config_types(cls: type) -> dict[str, Any]:
    """The resolved type of every field of a dataclass (``from __future__
    import annotations`` leaves them as strings)."""
    return typing.get_type_hints(cls)


def literal_choices(tp: Any) -> tuple | None:
    """The allowed values of a ``Literal[...]`` (possibly ``| None``), or None."""
    if get_origin(tp) is Literal:
        return get_args(tp)
    args = [a for a in get_args(tp) if a is not type(None)]
    if len(args) == 1 and get_origin(args[0]) is Literal:
        return get_args(args[0])
    return None


RANGE = "perfception.range"


@dataclasses.dataclass(frozen=True)
class Range:
    """The values a numeric option may take: above ``above`` (exclusive), at
    least ``at_least``, at most ``at_most``; ``None`` always passes (an option
    that is off)."""

    above: float | None = None
    at_least: float | None = None
    at_most: float | None = None

    def check(self, name: str, value: Any) -> None:
        if value is None or isinstance(value, tuple):
            return
        if self.at_least == 0 and self.at_most == 1:
            if not 0 <= value <= 1:
                raise ConfigError(name, value, "must lie in [0, 1]", "give a share between 0 and 1")
            return
        if self.above is not None and not value > self.above:
            if self.above == 0:
                raise ConfigError(name, value, "must be positive", "give a value above 0")
            raise ConfigError(name, value, f"must be above {self.above:g}", f"give more than {self.above:g}")
        if self.at_least is not None and not value >= self.at_least:
            if self.at_least == 0:
                raise ConfigError(name, value, "must not be negative", "give 0 or more")
            raise ConfigError(name, value, f"must be at least {self.at_least:g}", f"give {self.at_least:g} or more")
        if self.at_most is not None and not value <= self.at_most:
            raise ConfigError(name, value, f"must be at most {self.at_most:g}", f"give {self.at_most:g} or less")

    def __str__(self) -> str:
        if self.at_least == 0 and self.at_most == 1:
            return "0 to 1"
        parts = [f"> {self.above:g}" if self.above is not None else ""]
        parts += [f">= {self.at_least:g}" if self.at_least is not None else ""]
        parts += [f"<= {self.at_most:g}" if self.at_most is not None else ""]
        return ", ".join(p for p in parts if p)


def option(
    default: Any = dataclasses.MISSING,
    *,
    above: float | None = None,
    at_least: float | None = None,
    at_most: float | None = None,
):
    """A dataclass field with ``default`` (none: a required field) and its :class:`Range`."""
    return dataclasses.field(default=default, metadata={RANGE: Range(above, at_least, at_most)})


def positive(default: Any = dataclasses.MISSING):
    """A field whose value must be above 0 (or None)."""
    return option(default, above=0)


def nonnegative(default: Any = dataclasses.MISSING):
    """A field whose value must be 0 or more (or None)."""
    return option(default, at_least=0)


def fraction(default: Any = dataclasses.MISSING):
    """A field whose value must lie in [0, 1] (or be None)."""
    return option(default, at_least=0, at_most=1)


@cache
def field_ranges(cls: type) -> dict[str, Range]:
    """``{field: Range}`` of a config class; a subclass that gives a field a
    new default keeps the range its base declared."""
    ranges: dict[str, Range] = {}
    for base in reversed(cls.__mro__):
        for f in base.__dict__.get("__dataclass_fields__", {}).values():
            if RANGE in f.metadata:
                ranges[f.name] = f.metadata[RANGE]
    return ranges


def check_fields(cfg: Any) -> None:
    """Raise :class:`ConfigError` for the first field out of its declared
    :class:`Range` or not one of its ``Literal`` choices. Every float field
    must be finite (NaN passes no comparison, so a range check alone would let
    it through where no range is given). :class:`JsonConfig` calls it after
    ``__init__``; a config's own ``__post_init__`` calls
    ``super().__post_init__()`` first."""
    for name, tp in config_types(type(cfg)).items():
        choices = literal_choices(tp)
        value = getattr(cfg, name)
        if choices is not None and value not in choices and value is not None:
            raise ConfigError(name, value, "not an allowed value", f"use one of {', '.join(map(str, choices))}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(name, value, "is not a finite number", "give a number")
    for name, r in field_ranges(type(cfg)).items():
        r.check(name, getattr(cfg, name))


def apply_overrides(cfg: Any, overrides: dict[str, Any]) -> Any:
    """``cfg`` with ``overrides`` (``{field: value}``; a nested config's
    overrides as a dict of its own) replaced. Every value given is applied,
    ``None`` included. A range error names the dotted field."""
    known = {f.name for f in dataclasses.fields(cfg)}
    changes = {}
    for name, value in overrides.items():
        if name not in known:
            raise ConfigError(name, value, f"{type(cfg).__name__} has no such option", "check the spelling")
        current = getattr(cfg, name)
        if isinstance(value, dict) and dataclasses.is_dataclass(current):
            try:
                value = apply_overrides(current, value)
            except ConfigError as e:
                raise e.nested(name) from None
        changes[name] = value
    return dataclasses.replace(cfg, **changes)


def short_names(groups: dict[str, type]) -> dict[str, str]:
    """``{leaf: "group.leaf"}`` for every field of each nested config in
    ``groups`` (``{"optim": SgdConfig}``): the flat name an option had before
    the options were nested, and its short flag."""
    return {f.name: f"{group}.{f.name}" for group, cls in groups.items() for f in dataclasses.fields(cls)}


def nest(data: dict, short: dict[str, str]) -> dict:
    """``data`` with options given by their flat names (``short``, from
    :func:`short_names`) moved into their groups; the nested form wins."""
    out: dict = {}
    for key, value in data.items():
        if key in short:
            group, leaf = short[key].split(".")
            out.setdefault(group, {}).setdefault(leaf, value)
        elif isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = {**out[key], **value}
        else:
            out[key] = value
    return out


# --- JSON codec ----------------------------------------------------------------


def config_to_json(cfg: Any) -> dict:
    """A config as plain JSON values (nested configs as objects, tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def config_from_json(cls: type, data: dict, where: str = "", base: Any = None) -> Any:
    """The ``cls`` config that :func:`config_to_json` wrote as ``data``.

    Types come from the annotations: nested configs, tuples (of any depth) and
    paths are rebuilt. A field ``data`` lacks (an option newer than the file)
    takes its value in ``base`` (default: the class's default), a nested
    config's from its parent's default (a trainer's ``optim`` batch size, not
    the SGD config's own); a key ``cls`` lacks (an option since removed) is
    ignored. A value of the wrong kind, or out of range, is a
    :class:`ConfigError` naming the dotted field."""
    if not isinstance(data, dict):
        raise ConfigError(where or cls.__name__, data, "is not a JSON object", "write the config as an object")
    types = config_types(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.init and f.name in data:
            inner = getattr(base, f.name) if base is not None else _default_of(f)
            kwargs[f.name] = _decode(types[f.name], data[f.name], f"{where}{f.name}", inner)
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ConfigError as e:
        raise (e.nested(where.rstrip(".")) if where else e) from None


def _default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _decode(tp: Any, value: Any, where: str, default: Any = None) -> Any:
    if get_origin(tp) in (Union, UnionType):
        if value is None and type(None) in get_args(tp):
            return None
        rest = [a for a in get_args(tp) if a is not type(None)]
        tp = rest[0] if len(rest) == 1 else Any
    if dataclasses.is_dataclass(tp):
        base = default if dataclasses.is_dataclass(default) and isinstance(default, tp) else None
        return config_from_json(type(base) if base is not None else tp, value, where + ".", base)
    if tp is tuple or get_origin(tp) is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(where, value, "is not a list", "write a JSON list")
        args = get_args(tp)
        if not args:
            return _frozen(value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_decode(args[0], v, where) for v in value)
        if len(args) != len(value):
            raise ConfigError(where, value, f"needs {len(args)} values", f"write a list of {len(args)}")
        return tuple(_decode(a, v, where) for a, v in zip(args, value))
    if tp is Path:
        return Path(value)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp in (int, float, str, bool) and not (isinstance(value, tp) and (tp is bool or not isinstance(value, bool))):
        raise ConfigError(where, value, f"is not a{'n' if tp is int else ''} {tp.__name__}", "fix the value")
    return value


def _frozen(value: Any) -> Any:
    return tuple(_frozen(v) for v in value) if isinstance(value, (list, tuple)) else value


class JsonConfig:
    """The base of every config dataclass: ``to_json`` and ``from_json`` (the
    codec above), and the range check (:func:`check_fields`) after ``__init__``."""

    def __post_init__(self):
        check_fields(self)

    def to_json(self) -> dict:
        return config_to_json(self)

    @classmethod
    def from_json(cls, data: dict):
        return config_from_json(cls, data)
