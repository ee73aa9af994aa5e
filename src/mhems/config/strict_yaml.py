"""The YAML dialect of mhems' own files (``params/*.yaml``, overlays, YAML inside bags).

PyYAML's ``SafeLoader`` with these rules, each an error naming the file and the line:

* **no anchors or aliases** (``&a`` / ``*a``, hence no merge keys ``<<``): a parameter file
  has no use for them, and nested aliases expand exponentially (a few hundred bytes can
  stand for gigabytes: the "billion laughs");
* **no duplicate keys** in a mapping (PyYAML keeps the last one silently);
* **keys are strings** of at most :data:`MAX_KEY_CHARS` characters (quote ``"on"``,
  ``"1"`` if you mean them);
* nesting at most :data:`MAX_DEPTH` levels, integers at most 4300 digits (Python's limit);
* ``1.6e5`` is a float (YAML 1.2), not the string PyYAML 1.1 makes of it.

>>> from mhems.config.strict_yaml import load_strict
>>> load_strict("a: 1\\nb: [2, 3]\\n", "inline")
{'a': 1, 'b': [2, 3]}
"""

from __future__ import annotations

import re
from typing import Any

import yaml

from mhems.errors import short_repr

__all__ = ["MAX_DEPTH", "MAX_KEY_CHARS", "StrictLoader", "YamlRuleError", "format_yaml_error", "load_strict"]

MAX_DEPTH = 64
MAX_KEY_CHARS = 200


class YamlRuleError(ValueError):
    """A YAML text is invalid or breaks a rule of :mod:`mhems.config.strict_yaml`; ``line`` is
    1-based (None if unknown)."""

    def __init__(self, message: str, line: int | None = None) -> None:
        super().__init__(message)
        self.line = line


class _RuleBroken(yaml.MarkedYAMLError):
    """Raised inside the loader for a broken rule (as opposed to invalid YAML)."""


class StrictLoader(yaml.SafeLoader):
    """``SafeLoader`` without anchors, aliases and duplicate keys (see the module doc)."""

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            raise _RuleBroken(None, None, f"alias *{event.anchor}: anchors and aliases are not allowed "
                                f"(write the value out)", event.start_mark)
        anchor = getattr(event, "anchor", None)
        if anchor is not None:
            raise _RuleBroken(None, None, f"anchor &{anchor}: anchors and aliases are not allowed "
                                f"(write the value out)", event.start_mark)
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise _RuleBroken(None, None, f"nested more than {MAX_DEPTH} levels deep", event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            first: dict[str, int] = {}
            for key_node, _value_node in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    raise _RuleBroken(None, None, "merge keys (<<) are not allowed", key_node.start_mark)
                key = self.construct_object(key_node, deep=True)
                if not isinstance(key, str):
                    raise _RuleBroken(None, None, f"key {short_repr(key, 40)} is not a string "
                                           f"(quote it if you mean it)", key_node.start_mark)
                if len(key) > MAX_KEY_CHARS:
                    raise _RuleBroken(None, None, f"key {short_repr(key, 40)} is longer than "
                                           f"{MAX_KEY_CHARS} characters", key_node.start_mark)
                line = key_node.start_mark.line + 1
                if key in first:
                    raise _RuleBroken(None, None, f"duplicate key {short_repr(key, 60)} (first on line "
                                           f"{first[key]})", key_node.start_mark)
                first[key] = line
        return super().construct_mapping(node, deep=deep)

    def construct_yaml_int(self, node: Any) -> int:
        try:
            return super().construct_yaml_int(node)
        except ValueError:  # more digits than int() converts (sys.get_int_max_str_digits)
            raise _RuleBroken(None, None, f"integer of {len(node.value)} characters is too long",
                                   node.start_mark) from None


StrictLoader.add_constructor("tag:yaml.org,2002:int", StrictLoader.construct_yaml_int)
# YAML 1.2 floats: PyYAML (1.1) wants a dot in the mantissa and reads 1e5 as a string
StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+][0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."),
)


def format_yaml_error(exc: yaml.YAMLError) -> tuple[str, int | None, int | None]:
    """One line (no PyYAML snippet), the 1-based line and column of a YAML error."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    context = getattr(exc, "context", None)
    text = f"{context}: {problem}" if context and context not in problem else problem
    text = " ".join(str(text).split())
    if mark is None:
        return text, None, None
    return text, mark.line + 1, mark.column + 1


def load_strict(text: str, where: str) -> Any:
    """Parse one YAML document under the rules of this module.

    Parameters
    ----------
    text
        The YAML text.
    where
        What to name in messages (a file path).

    Raises
    ------
    YamlRuleError
        On one line: ``"<where>:<line>:<column>: not valid YAML: <problem>"`` or, for a
        broken rule, ``"<where>:<line>:<column>: <rule>"``.
    """
    try:
        return yaml.load(text, Loader=StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        message, line, column = format_yaml_error(exc)
        prefix = f"{where}:{line}:{column}" if line is not None else f"{where}"
        what = "" if isinstance(exc, _RuleBroken) else "not valid YAML: "
        raise YamlRuleError(f"{prefix}: {what}{message}", line) from None
    except RecursionError:  # deep flow nesting that the composer check did not reach
        raise YamlRuleError(f"{where}: nested too deeply") from None
