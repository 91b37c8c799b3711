"""Stage options: a user's config merged over a stage's ``default_conf`` and checked against the
stage's declared constraints before any work starts (in the manner of scikit-learn's
``_parameter_constraints``), and the KEY=VALUE pairs of command-line options.

A constraint is one spec or a tuple of alternatives, e.g. ``(Number(0, None, low_open=True), None)``
for "a positive number or None". Unknown keys are errors, never silently ignored.
"""
from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass
from typing import Any

from pme_sfm.errors import InputError


def is_number(value) -> bool:
    """An int or float option value; True / False are not numbers here, though Python's bool is an int."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def real_number(value) -> float | None:
    """``value`` as a finite float if it is a number (not a bool), else None."""
    if not is_number(value):
        return None
    try:
        value = float(value)
    except OverflowError:  # an integer like 10**400
        return None
    return value if math.isfinite(value) else None


def whole_number(value) -> int | None:
    """``value`` as an int if it is an integer (or a float with no fraction), else None."""
    number = real_number(value)
    return int(number) if number is not None and number == int(number) else None


@dataclass(frozen=True)
class Number:
    """A finite int or float (not a bool) in [low, high] (ends open when ``*_open``); ``integer``:
    a whole number."""

    low: float | None = None
    high: float | None = None
    integer: bool = False
    low_open: bool = False
    high_open: bool = False

    def accepts(self, value) -> bool:
        number = real_number(value)
        if number is None or (self.integer and number != int(number)):
            return False
        if self.low is not None and (number <= self.low if self.low_open else number < self.low):
            return False
        return not (self.high is not None and (number >= self.high if self.high_open else number > self.high))

    def __str__(self) -> str:
        kind = "a whole number" if self.integer else "a number"
        low = "" if self.low is None else f"{'>' if self.low_open else '>='} {self.low:g}"
        high = "" if self.high is None else f"{'<' if self.high_open else '<='} {self.high:g}"
        return " ".join(p for p in (kind, low, "and" if low and high else "", high) if p)


@dataclass(frozen=True)
class OneOf:
    """One of the listed values (compared with ==, bools only with bools)."""

    values: tuple

    def accepts(self, value) -> bool:
        return any(value == v and isinstance(value, bool) == isinstance(v, bool) for v in self.values)

    def __str__(self) -> str:
        return "one of " + ", ".join(json.dumps(v) for v in self.values)


@dataclass(frozen=True)
class Kind:
    """A value of a Python type (``bool``, ``str``, ``dict``): for free-form options such as the
    pass-through dicts of pycolmap options."""

    type: type

    def accepts(self, value) -> bool:
        if self.type is not bool and isinstance(value, bool):
            return False
        return isinstance(value, self.type) and (self.type is not str or bool(value))

    def __str__(self) -> str:
        return {bool: "true or false", str: "a non-empty string", dict: "an object"}.get(
            self.type, f"a {self.type.__name__}")


@dataclass(frozen=True)
class ListOf:
    """A list whose items all satisfy ``item`` (a constraint), of length ``length`` or in
    [min_length, max_length]."""

    item: Any
    length: int | None = None
    min_length: int = 0
    max_length: int | None = None

    def accepts(self, value) -> bool:
        if not isinstance(value, (list, tuple)):
            return False
        n = len(value)
        if (self.length is not None and n != self.length) or n < self.min_length or \
                (self.max_length is not None and n > self.max_length):
            return False
        return all(accepts(self.item, v) for v in value)

    def __str__(self) -> str:
        size = f"{self.length} " if self.length is not None else ""
        return f"a list of {size}items, each {describe(self.item)}"


@dataclass(frozen=True)
class Items:
    """A list of fixed length whose i-th item satisfies the i-th constraint, e.g. [name, name, metres]."""

    items: tuple

    def accepts(self, value) -> bool:
        return isinstance(value, (list, tuple)) and len(value) == len(self.items) and \
            all(accepts(c, v) for c, v in zip(self.items, value))

    def __str__(self) -> str:
        return "[" + ", ".join(describe(c) for c in self.items) + "]"


BOOL, TEXT, OBJECT = Kind(bool), Kind(str), Kind(dict)
POSITIVE = Number(0, None, low_open=True)
FRACTION = Number(0, 1)
COUNT = Number(1, None, integer=True)          # a whole number >= 1
NON_NEGATIVE_INT = Number(0, None, integer=True)


def accepts(constraint, value) -> bool:
    if constraint is None:
        return value is None
    if isinstance(constraint, tuple):
        return any(accepts(c, value) for c in constraint)
    return constraint.accepts(value)


def describe(constraint) -> str:
    if constraint is None:
        return "null"
    if isinstance(constraint, tuple):
        return " or ".join(describe(c) for c in constraint)
    return str(constraint)


def check_options(config: dict, known, what: str) -> None:
    """InputError naming the keys of ``config`` that are not in ``known``; ``what`` names the stage."""
    if not isinstance(config, dict):
        raise InputError(f"{what}: options must be an object of key: value, got {type(config).__name__}")
    unknown = sorted(set(config) - set(known), key=str)
    if unknown:
        raise InputError(f"{what}: unknown option(s) {unknown}; known: {sorted(known)}")


def check_values(conf: dict, constraints: dict, what: str) -> None:
    """InputError for the first value of ``conf`` that its constraint refuses."""
    for key, value in conf.items():
        if key in constraints and not accepts(constraints[key], value):
            shown = json.dumps(value) if jsonable(value) else repr(value)
            raise InputError(f"{what}: {key} must be {describe(constraints[key])}, got {shown[:80]}")


def jsonable(value) -> bool:
    """Whether ``value`` can be written as JSON (finite numbers only)."""
    try:
        json.dumps(value, allow_nan=False)
        return True
    except (TypeError, ValueError, OverflowError):
        return False


def merge_options(config: dict | None, default_conf: dict, what: str, constraints: dict | None = None) -> dict:
    """A copy of ``default_conf`` updated by ``config`` (nested values copied, not shared); with
    ``constraints`` every value is checked (InputError naming the option and what it must be)."""
    config = {} if config is None else config
    check_options(config, default_conf, what)
    conf = {**copy.deepcopy(default_conf), **copy.deepcopy(dict(config))}
    if constraints is not None:
        check_values(conf, constraints, what)
    return conf


def parse_key_values(items: list[str] | None, option: str) -> dict:
    """["key=value", ...] -> dict; values parsed as JSON when they are JSON, else kept as strings."""
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise InputError(f"{option}: expected KEY=VALUE (VALUE in JSON or a plain string), got {item!r}")
        try:
            out[key] = json.loads(value)
        except (json.JSONDecodeError, RecursionError):
            out[key] = value  # a bare string
    return out


# ----------------------------------------------------------------------------- --config and --set

def parse_set_items(items: list[str] | None, option: str = "--set") -> dict:
    """["a.b=1", "c=x", ...] -> {"a": {"b": 1}, "c": "x"}: a dotted key reaches a nested option."""
    out: dict = {}
    for key, value in parse_key_values(items, option).items():
        parts = key.split(".")
        if not all(part.strip() for part in parts):
            raise InputError(f"{option}: {key!r} is not an option name (KEY or STAGE.KEY, dotted for nested options)")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"{option}: {key!r} sets an option inside {part!r}, which is given a value too")
        if isinstance(node.get(parts[-1]), dict):
            raise InputError(f"{option}: {key!r} is given a value and nested options too")
        node[parts[-1]] = value
    return out


def deep_merge(base: dict, update: dict) -> dict:
    """A copy of ``base`` with ``update`` merged in; nested objects are merged key by key."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def read_options_file(path) -> dict:
    """A --config file: a JSON object of options (checked by the stage like any other options)."""
    from pme_sfm.scene import load_json

    data = load_json(path, "a JSON object of options")
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object of options, got {type(data).__name__}")
    return data


def command_line_options(args, options_from_flags, read_file=read_options_file) -> dict:
    """The options a command runs with: the flags' defaults < ``--config FILE`` < ``--set KEY=VALUE`` < the
    flags the user typed (a typed flag wins when it changes its option from the default; typing a flag's
    default value leaves the option to --config / --set).

    ``options_from_flags(args)`` turns a parsed command line into options; called once more with every flag
    at its default (``args._flag_defaults``, set by the CLI), it tells which options the typed flags changed.
    """
    typed = options_from_flags(args)
    defaults = getattr(args, "_flag_defaults", None)
    untouched = typed if defaults is None else options_from_flags(type(args)(**{**vars(args), **defaults}))
    changed = {key: value for key, value in typed.items() if key not in untouched or untouched[key] != value}
    config_path = getattr(args, "config", None)
    from_file = read_file(config_path) if config_path is not None else {}
    conf = deep_merge(deep_merge(untouched, from_file), parse_set_items(getattr(args, "set", None)))
    return deep_merge(conf, changed)
