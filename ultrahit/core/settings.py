"""Settings a run was made with, compared with the call that continues it.

Every resumable program (``generate``, ``train``, ``dagger``, ``table1``, the stop refit) keeps
the settings it started with beside its output and refuses a resume that would redefine what is
already saved; they all name the differences the same way.

The same programs change their configuration dataclasses field by field from the command line
(:func:`parse_overrides` and :func:`override`: ``--set heads.epochs=3``) and read them back from
what they saved (:func:`from_saved`), both against the fields' declared types; a field added
after runs were saved declares what those runs had (:func:`added_later`).
"""
from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

T = TypeVar("T")


def setting_changes(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """``"name (saved X, now Y)"`` for every setting that differs between a saved run and the
    call continuing it (a key missing on one side counts as ``None``), sorted by name."""
    return [f"{k} (saved {saved.get(k)!r}, now {now.get(k)!r})" for k in sorted(set(saved) | set(now))
            if saved.get(k) != now.get(k)]


# ----------------------------------------------------------------------------- typed overrides
#
# The commands that take a configuration dataclass (``train``'s preset, ``dagger``, ``table1``,
# ``stop-refit``) change it field by field from the command line (``--set heads.epochs=3``) and
# read it back from the JSON they saved; both go through the field types declared on the
# dataclass, so a value of the wrong type is refused before anything runs.

_BEFORE = "ultrahit.value_before"  # dataclass field metadata: the value saves made before the field existed had


def added_later(default: Any, *, before: Any) -> Any:
    """A dataclass field added after settings were saved without it: ``default`` for new
    configurations, ``before`` for a save that lacks it (the value that reproduces what such a
    run did), as :func:`values_before` and :func:`from_saved` read it."""
    return dataclasses.field(default=default, metadata={_BEFORE: before})


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_config(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def values_before(cls: type, prefix: str = "") -> dict[str, Any]:
    """``{dotted field: value}`` for every field of the dataclass ``cls`` (nested ones included)
    declared with :func:`added_later`: what a save without that field was made with."""
    out: dict[str, Any] = {}
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if _BEFORE in f.metadata:
            out[prefix + f.name] = f.metadata[_BEFORE]
        elif _is_config(hints[f.name]):
            out.update(values_before(hints[f.name], f"{prefix}{f.name}."))
    return out


def config_fields(cls: type, fixed: Iterable[str] = (), prefix: str = "") -> list[str]:
    """The dotted names of every settable field of the dataclass ``cls`` (nested dataclasses
    by their fields), less ``fixed``."""
    fixed = set(fixed)
    out: list[str] = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        name = prefix + f.name
        if name in fixed or not f.init:
            continue
        out += config_fields(hints[f.name], fixed, name + ".") if _is_config(hints[f.name]) else [name]
    return out


def _describe(tp: Any) -> str:
    """A type as a user reads it in an error."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is type(None):
        return "null"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is tuple:
        plural = lambda a: _describe(a).removeprefix("a ").removeprefix("an ") + "s"  # noqa: E731
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {plural(args[0])}"
        if len(set(args)) == 1:
            return f"a list of {len(args)} {plural(args[0])}"
        return f"a list of {len(args)} ({', '.join(_describe(a) for a in args)})"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp)))


class _Mismatch(Exception):
    pass


def _coerce(value: Any, tp: Any) -> Any:
    """``value`` (as JSON gives it) as the declared type ``tp``; :class:`_Mismatch` if it is not one."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if tp is type(None):
        if value is None:
            return None
        raise _Mismatch
    if origin in (typing.Union, types.UnionType):
        for a in sorted(args, key=lambda a: a is not type(None)):  # null first: it never converts
            try:
                return _coerce(value, a)
            except _Mismatch:
                continue
        raise _Mismatch
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise _Mismatch
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0]) for v in value)
        if len(value) != len(args):
            raise _Mismatch
        return tuple(_coerce(v, a) for v, a in zip(value, args))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _Mismatch
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _Mismatch
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise _Mismatch
    if tp is str:
        if isinstance(value, str):
            return value
        raise _Mismatch
    if isinstance(origin or tp, type) and not isinstance(value, origin or tp):
        if isinstance(value, str):  # a path-like field (os.PathLike) given as a string
            return value
        raise _Mismatch
    return value


def parse_overrides(specs: Iterable[str], flag: str = "--set") -> dict[str, Any]:
    """``["heads.epochs=3", "device=cpu"]`` -> ``{"heads.epochs": 3, "device": "cpu"}``: each value
    is JSON (numbers, true/false, null, lists), or else the bare string as written."""
    out: dict[str, Any] = {}
    for spec in specs:
        name, sep, text = str(spec).partition("=")
        name = name.strip()
        if not sep or not name:
            raise ValueError(f"{flag} takes FIELD=VALUE (a dotted field name, a JSON value or a bare string), "
                             f"e.g. {flag} heads.epochs=3; got {spec!r}")
        try:
            out[name] = json.loads(text)
        except json.JSONDecodeError:
            out[name] = text.strip()
    return out


def override(config: T, changes: Mapping[str, Any], flag: str = "--set", fixed: Iterable[str] = ()) -> T:
    """``config`` (a dataclass) with ``changes`` (``{dotted field: value}``) applied, each value
    checked against its field's declared type (a list becomes a tuple, an integer a float);
    the dataclasses' own checks then run on the result. An unknown field, one in ``fixed`` or a
    value of the wrong type is a one-line ``ValueError`` naming the field and what is allowed."""
    fixed = tuple(fixed)
    allowed = config_fields(type(config), fixed)
    tree: dict[str, Any] = {}
    for path, value in changes.items():
        if isinstance(value, dict) and any(f.startswith(path + ".") for f in allowed):  # a group as one JSON object
            for k, v in value.items():
                tree = _insert(tree, f"{path}.{k}", v, config, allowed, fixed, flag)
            continue
        tree = _insert(tree, path, value, config, allowed, fixed, flag)
    return _apply(config, tree)


def _insert(tree: dict[str, Any], path: str, value: Any, config: Any, allowed: list[str], fixed: tuple[str, ...],
            flag: str) -> dict[str, Any]:
    if path in fixed:
        raise ValueError(f"{flag}: {path} cannot be set here; allowed: {', '.join(allowed)}")
    if path not in allowed:
        group = [f for f in allowed if f.startswith(path + ".")]
        if group:
            raise ValueError(f"{flag}: {path} is a group of settings; set one of its fields ({', '.join(group)}) "
                             f"or give it a JSON object")
        raise ValueError(f"{flag}: unknown field {path!r} of {type(config).__name__}; allowed: {', '.join(allowed)}")
    cls, node, parts = type(config), tree, path.split(".")
    for p in parts[:-1]:
        cls = _hints(cls)[p]
        node = node.setdefault(p, {})
    tp = _hints(cls)[parts[-1]]
    try:
        node[parts[-1]] = _coerce(value, tp)
    except _Mismatch:
        raise ValueError(f"{flag} {path}: expected {_describe(tp)}, got {value!r}") from None
    return tree


def _apply(config: T, tree: Mapping[str, Any]) -> T:
    changes = {k: _apply(getattr(config, k), v) if isinstance(v, dict) and dataclasses.is_dataclass(getattr(config, k))
               else v for k, v in tree.items()}
    return dataclasses.replace(config, **changes) if changes else config  # type: ignore[type-var]


def from_saved(cls: type[T], saved: Mapping[str, Any], what: str = "saved settings") -> T:
    """The dataclass ``cls`` a JSON save describes (nested dataclasses from nested objects, lists
    as tuples): a field the save lacks takes its :func:`added_later` value, else its default.
    An unknown field or a value of the wrong type is a one-line ``ValueError``."""
    if not isinstance(saved, Mapping):
        raise ValueError(f"{what}: expected an object of {cls.__name__} fields, got {saved!r}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(saved) - names)
    if unknown:
        raise ValueError(f"{what}: unknown field(s) {', '.join(unknown)} of {cls.__name__}; "
                         f"known: {', '.join(sorted(names))}")
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name not in saved:
            if _BEFORE in f.metadata:
                kwargs[f.name] = f.metadata[_BEFORE]
            continue
        tp, value = hints[f.name], saved[f.name]
        if _is_config(tp):
            kwargs[f.name] = from_saved(tp, value, f"{what} {f.name}")
            continue
        try:
            kwargs[f.name] = _coerce(value, tp)
        except _Mismatch:
            raise ValueError(f"{what}: {f.name} must be {_describe(tp)}, got {value!r}") from None
    try:
        return cls(**kwargs)
    except TypeError as e:  # a field without a default that the save lacks
        raise ValueError(f"{what}: {e}") from None
