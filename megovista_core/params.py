"""Typed parameters, pycolmap-options style: kw-only frozen dataclasses that check themselves.

Every stage's parameters (and every nested group of them) is a ``@dataclass(frozen=True,
kw_only=True)`` subclass of :class:`Params`. Construction checks each field against its
annotation (``float`` takes an ``int``, never a ``bool``; ``tuple[float, ...]`` takes a list;
nested groups must be their dataclass) and then calls the class's own :meth:`Params.validate`
for ranges; a bad value raises :class:`~megovista_core.errors.InputError` whose ``field`` is the
dotted path of the field (``gates.max_scale_error``). :meth:`Params.from_dict` builds the whole
tree from a plain, possibly partial, nested mapping (JSON from a user or an upload), so
``{"gates": {"max_scale_error": 0.03}}`` changes one leaf and keeps every other default.

Example:
    >>> @dataclass(frozen=True, kw_only=True)
    ... class Gates(Params):
    ...     max_scale_error: float = 0.02
    >>> @dataclass(frozen=True, kw_only=True)
    ... class Qc(Params):
    ...     gates: Gates = field(default_factory=Gates)
    >>> Qc.from_dict({"gates": {"max_scale_error": 0.03}}).gates.max_scale_error
    0.03
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from pathlib import Path
from typing import Any, Literal, Mapping, TypeVar, Union

from megovista_core.errors import InputError

P = TypeVar("P", bound="Params")


class Params:
    """Base of the parameters dataclasses (see the module docstring)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            hint = _hints(type(self)).get(f.name)
            if hint is not None:
                _check(getattr(self, f.name), hint, f.name)
        try:
            self.validate()
        except InputError:
            raise
        except (TypeError, ValueError) as e:
            raise InputError(str(e), field=None) from None

    def validate(self) -> None:
        """Range checks of this class (override; raise :func:`bad` for a field)."""

    @classmethod
    def from_dict(cls: type[P], data: Mapping[str, Any] | None, where: str = "") -> P:
        """Build from a plain nested mapping; missing fields keep their defaults.

        Args:
            data: ``{field: value}``; a nested group takes a mapping (or an instance).
            where: dotted prefix for error messages (the stage name, say).

        Raises:
            InputError: an unknown field, a value of the wrong type or out of range; its
                ``field`` is the dotted path.
        """
        return _build(cls, data or {}, where)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (tuples as lists, paths as strings), nested."""
        return to_plain(self)

    def replace(self: P, overrides: Mapping[str, Any], where: str = "") -> P:
        """A copy with a (possibly nested, partial) mapping of overrides applied."""
        return _build(type(self), merge_overrides(self.to_dict(), overrides), where)


def bad(field_name: str, message: str) -> InputError:
    """The error a :meth:`Params.validate` raises for one field."""
    return InputError(f"{field_name}: {message}", field=field_name)


def _prefixed(e: InputError, where: str) -> InputError:
    """``e`` raised for a field of a nested group, re-said with the group's dotted path."""
    if not where:
        return e
    path = ".".join(p for p in (where, e.field or "") if p)
    message = e.message
    if e.field and message.startswith(e.field):
        message = path + message[len(e.field):]
    return InputError(message, topic=e.topic, field=path, rule=e.rule)


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except (NameError, TypeError):  # an annotation that does not resolve: no checks
        return {}


def _is_params(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, Params) and dataclasses.is_dataclass(tp)


def _describe(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _check(value: Any, tp: Any, name: str) -> None:
    if not _matches(value, tp):
        raise InputError(f"{name} must be {_describe(tp)}, got {value!r}"[:300], field=name)


def _matches(value: Any, tp: Any) -> bool:
    if tp is Any or tp is object:
        return True
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        return any(_matches(value, a) for a in args)
    if tp is type(None):
        return value is None
    if origin is Literal:
        return value in args
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if tp is Path:
        return isinstance(value, Path)
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        return len(args) == len(value) and all(_matches(v, a) for v, a in zip(value, args))
    if origin in (list, typing.Sequence):
        return isinstance(value, (list, tuple)) and (not args or all(_matches(v, args[0]) for v in value))
    if origin in (dict, Mapping, typing.Mapping) or tp in (dict, Mapping):
        return isinstance(value, Mapping)
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True  # something exotic: trust the class's validate()


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """A plain (JSON) value converted towards ``tp``: mappings into nested groups, lists
    into tuples, strings into paths, integers into floats."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                out = _coerce(value, a, where)
            except InputError:
                continue
            if _matches(out, a):
                return out
        return value
    if _is_params(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, Mapping):
            return _build(tp, value, where)
        raise InputError(f"{where} must be an object of {tp.__name__}'s fields, got {value!r}"[:300],
                         field=where)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp is Path and isinstance(value, str):
        return Path(value)
    if origin is tuple and isinstance(value, (list, tuple)):
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) == len(value):
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    return value


def _build(cls: type[P], data: Mapping[str, Any] | P, where: str) -> P:
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise InputError(f"{where or cls.__name__} must be an object, got {data!r}"[:300],
                         field=where or None)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        path = ".".join(p for p in (where, unknown[0]) if p)
        raise InputError(f"unknown parameter {path}; {cls.__name__} has "
                         f"{', '.join(sorted(fields)) or 'no fields'}", field=path)
    hints = _hints(cls)
    kwargs = {}
    for name, value in data.items():
        path = ".".join(p for p in (where, name) if p)
        kwargs[name] = _coerce(value, hints.get(name, Any), path)
    try:
        return cls(**kwargs)
    except InputError as e:
        raise _prefixed(e, where) from None
    except (TypeError, ValueError) as e:
        raise InputError(f"bad parameters {where or cls.__name__}: {e}", field=where or None) from None


def to_plain(obj: Any) -> Any:
    """Dataclasses (parameters, summaries), mappings, tuples and paths as plain JSON values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def merge_overrides(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Nested mappings merged leaf by leaf (``over`` wins)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge_overrides(out[k], v)
        else:
            out[k] = v
    return out
