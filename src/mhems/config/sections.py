"""The section schema loader of every YAML file of ``params/`` (plant, nodes, dp,
strategies, settings, overrides, ...).

A section is a frozen dataclass whose fields carry their unit and rules (``field_spec``:
range, choices, monotonic, whether ``.inf`` is allowed). ``load_sections`` checks a parsed
file against a mapping of sections: an unknown or missing section or key, a wrong type or a
value out of range is a ``ParameterError`` naming the file and the dotted key.

Example
-------
>>> from dataclasses import dataclass
>>> from mhems.config import field_spec, load_sections
>>> @dataclass(frozen=True)
... class Grid:
...     step_j: float = field_spec("J", gt=0)
>>> load_sections("inline", {"grid": {"step_j": 500}}, {"grid": Grid})
{'grid': Grid(step_j=500.0)}
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import field, fields
from pathlib import Path
from typing import Any

from mhems.config.strict_yaml import YamlRuleError, load_strict
from mhems.errors import ParameterError, short_repr
from mhems.textfiles import read_text_file


def field_spec(unit: str = "-", *, gt: float | None = None, ge: float | None = None,
          lt: float | None = None, le: float | None = None, source: str = "",
          choices: tuple[str, ...] | None = None, increasing: bool = False, allow_inf: bool = False) -> Any:
    """Field with validation metadata (range, choices, monotonic, whether +inf is allowed) and its unit."""
    return field(metadata=dict(unit=unit, gt=gt, ge=ge, lt=lt, le=le, source=source,
                               choices=choices, increasing=increasing, allow_inf=allow_inf))



#: Size limit of a YAML parameter file [bytes]: plant.yaml is about 5 kB, and PyYAML (pure
#: Python) needs about 2.5 s for 128 KiB of the densest YAML.
MAX_YAML_BYTES = 128 * 1024


def read_yaml(path: Path) -> Any:
    """Parse a parameter YAML file; every error names the file (and the line).

    The file must be UTF-8 (a byte-order mark is accepted) and follow the rules of
    :mod:`mhems.config.strict_yaml`: no anchors or aliases, no duplicate keys, string keys;
    ``1.6e5`` is a float.

    Raises
    ------
    ParameterError
        If the file cannot be read, is not UTF-8, is larger than ``MAX_YAML_BYTES`` or is
        not valid YAML under those rules.
    """
    text = read_text_file(path, what="parameter file", error=ParameterError, max_bytes=MAX_YAML_BYTES)
    try:
        return load_strict(text, str(path))
    except YamlRuleError as exc:
        raise ParameterError(str(exc)) from None


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _as_float(where: str, value: int | float) -> float:
    try:
        return float(value)
    except OverflowError:  # an int beyond the float range
        raise ParameterError(f"{where}: must be finite, got an integer of {len(str(abs(value)))} digits") from None


def _check_value(where: str, meta: dict, value: float) -> None:
    if not math.isfinite(value) and not ((meta["unit"] == "g" or meta.get("allow_inf")) and value == math.inf):
        raise ParameterError(f"{where}: must be finite, got {value!r}")
    for key, op, word in (("gt", float.__gt__, ">"), ("ge", float.__ge__, ">="),
                          ("lt", float.__lt__, "<"), ("le", float.__le__, "<=")):
        bound = meta[key]
        if bound is not None and not op(float(value), float(bound)):
            raise ParameterError(f"{where}: must be {word} {bound}, got {value!r}")


def check_value(where: str, tp: Any, meta: dict, value: Any) -> Any:
    """Check one YAML value against its annotation and metadata; return the typed value
    (``typing.Any``: returned as it is, for the caller to check)."""
    if tp is typing.Any:
        return value
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return check_value(where, args[0], meta, value)
    if tp is str:
        if not isinstance(value, str):
            raise ParameterError(f"{where}: expected a string, got {type(value).__name__} {short_repr(value)}")
        if meta["choices"] and value not in meta["choices"]:
            raise ParameterError(f"{where}: unknown value {short_repr(value)}; expected one of {meta['choices']}")
        return value
    if tp is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ParameterError(f"{where}: expected an integer, got {type(value).__name__} {short_repr(value)}")
        _check_value(where, meta, _as_float(where, value))
        return value
    if tp is float:
        if not _is_number(value):
            raise ParameterError(f"{where}: expected a number, got {type(value).__name__} {short_repr(value)}")
        value = _as_float(where, value)
        _check_value(where, meta, value)
        return value
    if origin is tuple:
        inner = typing.get_args(tp)[0]
        if not isinstance(value, list) or not value:
            raise ParameterError(f"{where}: expected a non-empty list, got {short_repr(value)}")
        out = tuple(check_value(f"{where}[{i}]", inner, {**meta, "increasing": False}, v)
                    for i, v in enumerate(value))
        if meta["increasing"] and any(b <= a for a, b in zip(out, out[1:])):
            raise ParameterError(f"{where}: must be strictly increasing, got {short_repr(list(out))}")
        return out
    raise TypeError(f"no converter for {tp}")  # programming error, not user input


def check_sections(path: Path, raw: Any, names: typing.Iterable[str], *, missing_hint: str = "") -> None:
    """``raw`` is a mapping with exactly the sections ``names``; else ParameterError naming
    the file and the first unknown or missing section (``missing_hint`` appended)."""
    names = list(names)
    if not isinstance(raw, dict):
        raise ParameterError(f"{path}: expected a mapping of sections {names}")
    _exact_keys(f"{path}: ", raw, names, "section", missing_hint)


def _exact_keys(prefix: str, raw: dict, names: list[str], what: str, missing_hint: str = "") -> None:
    """ParameterError ``<prefix><key>: unknown <what>`` / ``missing <what>`` unless the keys
    of ``raw`` are exactly ``names``."""
    unknown = sorted(set(raw) - set(names), key=str)
    if unknown:
        raise ParameterError(f"{prefix}{unknown[0]}: unknown {what} (known: {', '.join(names)})")
    missing = [n for n in names if n not in raw]
    if missing:
        raise ParameterError(f"{prefix}{missing[0]}: missing {what}{missing_hint}")


def load_sections(path: Path, raw: Any, sections: typing.Mapping[str, type]) -> dict[str, Any]:
    """The one loader of every sectioned YAML file of ``params/`` (plant, nodes, dp,
    strategies, ...): ``raw`` must hold exactly the sections of ``sections`` (name ->
    dataclass of ``field_spec`` fields), each checked by :func:`load_section`.

    Raises
    ------
    ParameterError
        ``"<path>: <section>[.<key>]: ..."`` for an unknown or missing section or key, or a
        bad value.
    """
    check_sections(path, raw, sections)
    return {name: load_section(path, name, cls, raw[name]) for name, cls in sections.items()}


def load_section(path: Path, name: str, cls: type, raw: Any) -> Any:
    """Check the mapping ``raw`` of section ``name`` against the dataclass ``cls``; return it.

    Raises
    ------
    ParameterError
        ``"<path>: <name>.<key>: ..."`` for an unknown, missing or bad key (values in the
        message are cut to 80 characters).
    """
    if not isinstance(raw, dict):
        raise ParameterError(f"{path}: {name}: expected a mapping, got {short_repr(raw)}")
    hints = typing.get_type_hints(cls)
    _exact_keys(f"{path}: {name}.", raw, [f.name for f in fields(cls)], "key")
    values = {f.name: check_value(f"{path}: {name}.{f.name}", hints[f.name], dict(f.metadata), raw[f.name])
              for f in fields(cls)}
    return cls(**values)
