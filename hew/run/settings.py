"""Typed settings: a value from a config file or ``--set KEY=VALUE`` converted to the type its
dataclass field declares, or refused with a message naming the field, the value and the type.

YAML (1.1, PyYAML's) reads ``1e-3`` as a string and ``3000.0`` as a float, so the value a user
writes is not always of the type the code needs; one conversion here serves every config
dataclass (``GenerateConfig``, ``SDSConfig``, ``GuidanceModels``, ``FitConfig``).

Checks of a field's value are declared beside its type, in the field's metadata
(:func:`setting`: ``check=("positive",)``, ``("nonnegative",)``, ``("unit_interval",)``,
``("range_pair", ...)``, ``choices=``), and one function, :func:`check_settings`, converts and
checks every field of a config, recursing into the component configs it holds, with errors
that name the dotted key (``deformation.lr_j must be a finite number >= 0, got -1``).
"""

from __future__ import annotations

import contextvars
import dataclasses
import json
import math
import numbers
import types
import typing
from collections.abc import Callable, Collection, Mapping
from typing import Any

__all__ = ["field_types", "convert_fields", "convert_value", "setting", "check_settings",
           "build_settings", "check_on_init", "merge_settings", "nest_keys", "leaf_keys",
           "settings_dict"]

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
        kind = kinds[name]
        if _is_component(kind) and isinstance(value, Mapping):
            # a component given as a mapping (a config file's nested section): what it leaves
            # out keeps the owner's default for it (a fit's learning rates, not the class's)
            f = fields[name]
            base = f.default_factory() if f.default_factory is not dataclasses.MISSING \
                else f.default if f.default is not dataclasses.MISSING else None
            defaults = settings_dict(base) if dataclasses.is_dataclass(base) else {}
            merged = merge_settings(defaults, value)
            out[name] = build_settings(kind, merged, error, f"{prefix}{name}.")
            continue
        out[name] = _converted(fields[name], kind, value, error, prefix)
    return out


def merge_settings(base: Mapping, over: Mapping) -> dict:
    """``base`` with ``over``'s entries, nested mappings merged (later settings win)."""
    out = dict(base)
    for k, v in over.items():
        both = isinstance(v, Mapping) and isinstance(out.get(k), Mapping)
        out[k] = merge_settings(out[k], v) if both else v
    return out


def _converted(f: dataclasses.Field, kind, value: Any, error: type[Exception], prefix: str):
    try:
        return convert_value(value, kind)
    except ValueError as exc:
        example = ""
        if f.default not in (dataclasses.MISSING, None, ""):
            default = list(f.default) if isinstance(f.default, tuple) else f.default
            # written as in a YAML file (JSON is YAML): true, [-180.0, 180.0], "gray"
            example = f", e.g. {prefix}{f.name}: {json.dumps(default)} (the default)"
        raise error(f"setting {prefix}{f.name} is {value!r} ({type(value).__name__}): "
                    f"{exc}{example}") from None


# --------------------------------------------------------------------------------------------
# Checks declared in field metadata, one function that runs them

def _finite(v) -> bool:
    return isinstance(v, numbers.Real) and math.isfinite(v)


# name -> (test of one value, what the message says it must be)
_CHECKS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "positive": (lambda v: _finite(v) and v > 0, "a finite number > 0"),
    "nonnegative": (lambda v: _finite(v) and v >= 0, "a finite number >= 0"),
    "unit_interval": (lambda v: _finite(v) and 0 <= v <= 1, "a number in [0, 1]"),
    "angle": (lambda v: _finite(v) and 0 < v < 180, "an angle in (0, 180) degrees"),
}


def setting(default: Any = dataclasses.MISSING, *, check: tuple[str, ...] = (),
            choices: Collection | Callable[[], Collection] | None = None,
            default_factory: Callable[[], Any] | Any = dataclasses.MISSING) -> Any:
    """A dataclass field whose value :func:`check_settings` checks: ``check`` names tests of
    ``_CHECKS`` ("positive", "nonnegative", "unit_interval", "angle"), and "range_pair" (a
    (low, high) pair of finite numbers, low <= high; the other tests then apply to each end);
    ``choices`` the allowed values (or a function returning them, for tables defined later).
    None passes every check (an optional setting left unset)."""
    unknown = [c for c in check if c not in _CHECKS and c != "range_pair"]
    if unknown:
        raise TypeError(f"unknown checks {unknown}; known: {sorted(_CHECKS)}, range_pair")
    metadata = {"check": tuple(check), "choices": choices}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def _is_component(kind) -> bool:
    return isinstance(kind, type) and dataclasses.is_dataclass(kind)


def _check_value(f: dataclasses.Field, kind, value: Any, key: str,
                 error: type[Exception]) -> None:
    if value is None:
        return
    choices = f.metadata.get("choices")
    if choices is not None:
        allowed = choices() if callable(choices) else choices
        if value not in allowed:
            raise error(f"{key} must be one of {', '.join(map(str, allowed))}, got {value!r}")
    checks = f.metadata.get("check", ())
    items = [value]
    if "range_pair" in checks:
        if not (len(value) == 2 and all(_finite(x) for x in value) and value[0] <= value[1]):
            raise error(f"{key} must be a (low, high) pair of finite numbers with low <= high, "
                        f"got {list(value)!r}")
        items = list(value)
    for name in checks:
        if name == "range_pair":
            continue
        test, wanted = _CHECKS[name]
        if kind is int and name in ("positive", "nonnegative"):
            wanted = "a positive integer" if name == "positive" else "an integer >= 0"
        for v in items:
            if not test(v):
                got = list(value) if isinstance(value, tuple) else value
                where = " (each end)" if len(items) > 1 else ""
                raise error(f"{key} must be {wanted}{where}, got {got!r}")


def check_settings(config: Any, error: type[Exception], prefix: str = "") -> None:
    """Convert every field of dataclass ``config`` to its declared type (in place), then run
    the checks its metadata declares (:func:`setting`), recursing into component configs (a
    field typed as a dataclass; a mapping there is built into one), then the config's
    ``check_rules()`` (rules between its fields) where it has one; a component's rules raising
    their own error type (the guidance's ``SDSConfig``) are re-raised as ``error`` with the
    component's key. The first bad value raises ``error`` naming its dotted key (``prefix`` +
    name)."""
    kinds = field_types(type(config))
    for f in dataclasses.fields(config):
        kind, value, key = kinds[f.name], getattr(config, f.name), prefix + f.name
        if _is_component(kind):
            if isinstance(value, Mapping):
                value = build_settings(kind, value, error, key + ".")
            elif not isinstance(value, kind):
                raise error(f"{key} must be a {kind.__name__} or a mapping of its settings, "
                            f"got {type(value).__name__}")
            check_settings(value, error, key + ".")
            setattr(config, f.name, value)
            continue
        value = _converted(f, kind, value, error, prefix)
        setattr(config, f.name, value)
        _check_value(f, kind, value, key, error)
    rules = getattr(config, "check_rules", None)
    if callable(rules):  # rules between fields, after each field's own checks
        try:
            rules()
        except ValueError as exc:
            if isinstance(exc, error) or not prefix:
                raise
            # a component's own error type (the guidance's), re-labelled with its place
            raise error(f"{prefix.rstrip('.')}: {exc}") from None


def build_settings(cls: type, data: Mapping[str, Any], error: type[Exception],
                   prefix: str = "") -> Any:
    """A ``cls`` from ``data`` (field name -> value, components as nested mappings), every
    value converted and checked as :func:`check_settings` does, the errors naming
    ``prefix`` + the key."""
    values = convert_fields(cls, data, error, prefix)
    token = _BUILDING.set(True)  # the checks below name the dotted keys, not __post_init__'s
    try:
        config = cls(**values)
    finally:
        _BUILDING.reset(token)
    check_settings(config, error, prefix)
    return config


_BUILDING = contextvars.ContextVar("hew_settings_building", default=False)


def check_on_init(config: Any, error: type[Exception]) -> None:
    """``check_settings(config, error)`` for a config's ``__post_init__``; skipped while
    :func:`build_settings` builds it (which then checks it with the dotted keys)."""
    if not _BUILDING.get():
        check_settings(config, error)


def settings_dict(config: Any) -> dict[str, Any]:
    """A config as plain nested data (components as mappings, tuples as lists): what a config
    file or a checkpoint holds."""
    def plain(v):
        if isinstance(v, Mapping):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        return v

    return plain(dataclasses.asdict(config))


def leaf_keys(cls: type, prefix: str = "") -> list[str]:
    """Every settable key of dataclass ``cls``, components' fields dotted
    (``deformation.lr_j``); a component typed as a plain mapping is one key."""
    kinds = field_types(cls)
    keys: list[str] = []
    for f in dataclasses.fields(cls):
        if _is_component(kinds[f.name]):
            keys += leaf_keys(kinds[f.name], f"{prefix}{f.name}.")
        else:
            keys.append(prefix + f.name)
    return keys


def nest_keys(cls: type, data: Mapping[str, Any], error: type[Exception],
              renamed: Mapping[str, str] | None = None, where: str = "",
              prefix: str = "") -> dict[str, Any]:
    """``data`` (a config file's mapping, ``--set`` assignments) in the nested form of
    dataclass ``cls``: keys of ``renamed`` (an older flat name -> its dotted key) renamed where
    ``cls`` has that setting, dotted keys (``deformation.lr_j``) split into nested mappings,
    nested mappings merged. A key that names no setting raises ``error`` with the list of valid
    keys (``where``, e.g. a file name, leads the message; ``prefix``: the dotted place of ``cls``
    inside the config it belongs to)."""
    kinds = field_types(cls)
    valid = leaf_keys(cls, prefix)
    out: dict[str, Any] = {}
    for key, value in data.items():
        if renamed and key in renamed and renamed[key] in valid and key not in kinds:
            key = renamed[key]
        parts = str(key).split(".")
        target, kind = out, cls
        for depth, part in enumerate(parts):
            sub = field_types(kind) if _is_component(kind) else {}
            if part not in sub:
                lead = f"{where}: " if where else ""
                raise error(f"{lead}unknown setting {prefix}{key}; valid settings: "
                            f"{', '.join(valid)}")
            kind = sub[part]
            if depth == len(parts) - 1:
                if _is_component(kind) and isinstance(value, Mapping):
                    # a nested section: its own keys checked the same way
                    nested = nest_keys(kind, value, error, None, where,
                                       f"{prefix}{'.'.join(parts)}.")
                    earlier = target.get(part)
                    target[part] = merge_settings(earlier, nested) \
                        if isinstance(earlier, Mapping) else nested
                else:
                    target[part] = value
            else:
                target = target.setdefault(part, {})
                if not isinstance(target, dict):
                    raise error(f"{where + ': ' if where else ''}{'.'.join(parts[:depth + 1])}"
                                f" is given twice, as a value and as a section")
    return out
