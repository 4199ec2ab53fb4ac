"""Typed settings: a value from a config file or ``--set KEY=VALUE`` converted to the type its
dataclass field declares, or refused with a message naming the field, the value and the type.

YAML (1.1, PyYAML's) reads ``1e-3`` as a string and ``3000.0`` as a float, so the value a user
writes is not always of the type the code needs; one conversion here serves every config
dataclass (``GenerateConfig``, ``SDSConfig``, ``GuidanceModels``, ``FitConfig``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import types
import typing
from collections.abc import Mapping
from typing import Any

__all__ = ["field_types", "convert_fields", "convert_value"]

_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")


class _Mismatch(Exception):
    """The value cannot be read as the type (internal)."""


def field_types(cls: type) -> dict[str, Any]:
    """Field name -> declared type (resolved from the annotations) of dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _describe(tp) -> str:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        text = " or ".join(_describe(a) for a in inner)
        return text + " or null" if len(inner) < len(args) else text
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}s"
        return f"a list of {len(args)} values ({', '.join(_describe(a) for a in args)})"
    if origin is list:
        return f"a list of {_describe(args[0])}s (or one comma-separated string)"
    if tp is dict or origin is dict:
        return "a mapping"
    return getattr(tp, "__name__", str(tp))


def convert_value(value: Any, tp) -> Any:
    """``value`` as type ``tp`` (a field annotation); raises ValueError when it cannot be."""
    try:
        return _convert(value, tp)
    except _Mismatch as exc:
        raise ValueError(f"expected {_describe(tp)}") from exc


def _convert(value: Any, tp) -> Any:
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for option in args:
            if option is type(None):
                continue
            try:
                return _convert(value, option)
            except _Mismatch:
                pass
        raise _Mismatch
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
            return value.strip().lower() in _TRUE
        raise _Mismatch
    if tp is int:
        if isinstance(value, bool):
            raise _Mismatch
        if isinstance(value, numbers.Integral):
            return int(value)
        number = _as_float(value)
        if not (math.isfinite(number) and number == int(number)):
            raise _Mismatch
        return int(number)
    if tp is float:
        return _as_float(value)
    if tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, numbers.Number) and not isinstance(value, bool):
            return str(value)  # prompt: 1984
        raise _Mismatch
    if origin is tuple:
        if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__iter__"):
            raise _Mismatch
        items = list(value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(x, args[0]) for x in items)
        if len(items) != len(args):
            raise _Mismatch
        return tuple(_convert(x, a) for x, a in zip(items, args, strict=True))
    if origin is list:
        if isinstance(value, str) and args[0] is str:
            return [p.strip() for p in value.split(",") if p.strip()]
        if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__iter__"):
            raise _Mismatch
        return [_convert(x, args[0]) for x in value]
    if tp is dict or origin is dict:
        if not isinstance(value, Mapping):
            raise _Mismatch
        return dict(value)
    return value  # a type this module does not know: kept as given


def _as_float(value: Any) -> float:
    if isinstance(value, bool):
        raise _Mismatch
    if isinstance(value, numbers.Real):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value.strip())  # "1e-3", which YAML leaves a string
        except ValueError:
            raise _Mismatch from None
    raise _Mismatch


def convert_fields(cls: type, data: Mapping[str, Any], error: type[Exception],
                   prefix: str = "") -> dict[str, Any]:
    """``data`` (field name -> value) with every value converted to the type dataclass
    ``cls`` declares for it. An unknown name or a value that cannot be converted raises
    ``error`` naming it (``prefix`` + name, e.g. ``sds_config.grad_clip``), the value and the
    type wanted, with the field's default as an example."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kinds = field_types(cls)
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise error(f"unknown setting{'s' if len(unknown) > 1 else ''} "
                    f"{', '.join(prefix + k for k in unknown)}; known settings: "
                    f"{', '.join(prefix + k for k in sorted(fields))}")
    out = {}
    for name, value in data.items():
        try:
            out[name] = convert_value(value, kinds[name])
        except ValueError as exc:
            f = fields[name]
            example = ""
            if f.default not in (dataclasses.MISSING, None, ""):
                default = list(f.default) if isinstance(f.default, tuple) else f.default
                # written as in a YAML file (JSON is YAML): true, [-180.0, 180.0], "gray"
                example = f", e.g. {prefix}{name}: {json.dumps(default)} (the default)"
            raise error(f"setting {prefix}{name} is {value!r} ({type(value).__name__}): "
                        f"{exc}{example}") from None
    return out
