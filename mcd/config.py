"""The one config system of ``mcd`` and ``synth``: frozen dataclasses <-> plain dicts (JSON/YAML files).

A config class is a frozen dataclass deriving from :class:`DictConfig`. Each field declares what
it accepts: its annotation gives the type (bool, int, float, str, ``Literal[...]``, ``X | None``,
``tuple[X, ...]``, fixed-length tuples, nested configs) and its metadata the allowed values::

    width: int = field(default=640, metadata=bounds(16, 1920))
    fov_deg: tuple[float, float] = field(default=(50.0, 70.0), metadata=span(5.0, 150.0))
    furniture: tuple[str, ...] = field(default=FURNITURE, metadata=choices(*FURNITURE))

``DictConfig.__post_init__`` checks every field against both (an int is accepted for a float and
stored as a float, a list becomes a tuple) and raises :class:`ConfigError` naming ``Class.field``.
A class that checks more (relations between fields) defines ``__post_init__``, calls
``super().__post_init__()`` first and raises ``self.field_error(name, message)`` itself.

:func:`config_from_dict` builds a config from a nested dict (missing keys keep their defaults),
:func:`merge_config` applies nested overrides to a config, :func:`load_config_file` reads a YAML
or JSON file. Errors name the culprit by its dotted path (``stage2.obs_weight: expected ...``),
unknown keys included; a class's own ``ValueError`` is re-raised as a ConfigError prefixed
with the path of that class's section.
"""
from __future__ import annotations

import dataclasses
import json
import math
import numbers
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar

__all__ = ["ConfigError", "DictConfig", "bounds", "choices", "config_from_dict", "config_to_dict",
           "load_config_file", "merge_config", "span"]

C = TypeVar("C")


class ConfigError(ValueError):
    """An invalid setting. key: its dotted path (``render.width``, ``MjcfOptions.timestep``, or
    ``''`` for a whole file or mapping); message: what was expected and what arrived."""

    def __init__(self, key: str, message: str):
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}" if key else message)

    def __reduce__(self):  # picklable across worker processes despite the two arguments
        return type(self), (self.key, self.message)


# ----------------------------------------------------------------------------- field metadata
def bounds(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False) -> dict:
    """Field metadata: the value (every element of a tuple) lies between ``lo`` and ``hi``,
    inclusive unless ``lo_open`` / ``hi_open``; None leaves that side unbounded."""
    return {"lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open}


def span(lo: float | None = None, hi: float | None = None) -> dict:
    """Field metadata of a ``[low, high]`` range sampled between its ends: low <= high, both in [lo, hi]."""
    return {**bounds(lo, hi), "span": True}


def choices(*values: Any) -> dict:
    """Field metadata: the value is one of ``values``; for a ``tuple[str, ...]`` field, a
    non-empty tuple of them."""
    return {"choices": values}


# ----------------------------------------------------------------------------- checks
def _join(path: str, key: str) -> str:
    if not path or not key:
        return path or key
    return f"{path}{key}" if key.startswith("[") else f"{path}.{key}"


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _check_type(value: Any, tp: Any, key: str) -> Any:
    """``value`` in the form the annotation ``tp`` stores it (int -> float, list -> tuple), or ConfigError."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, tp):
            raise ConfigError(key, f"expected a {tp.__name__}, got {value!r}")
        return value
    if _is_union(tp):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is not type(None):
                try:
                    return _check_type(value, arg, key)
                except ConfigError as exc:
                    errors.append(exc)
        if len(errors) == 1:
            first = errors[0]
            raise ConfigError(first.key, first.message + (" (or null)" if type(None) in args else ""))
        raise ConfigError(key, f"expected a value of type {tp}, got {value!r}")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise ConfigError(key, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a mapping, got {value!r}")
        return dict(value)
    if origin is Literal:
        allowed = typing.get_args(tp)
        if value not in allowed or type(value) not in {type(a) for a in allowed}:
            raise ConfigError(key, f"expected one of {list(allowed)}, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check_type(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(key, f"expected a list of {len(args)} values, got {value!r}")
        return tuple(_check_type(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    raise NotImplementedError(f"config field {key}: unsupported annotation {tp!r}")  # a bug in the config class


def _check_meta(value: Any, meta: typing.Mapping, key: str) -> None:
    """Raise ConfigError unless ``value`` meets the field metadata (:func:`bounds`, :func:`span`, :func:`choices`)."""
    if "choices" in meta:
        allowed = meta["choices"]
        if isinstance(value, tuple):
            if not value:
                raise ConfigError(key, f"expected a non-empty list of values among {list(allowed)}")
            bad = [v for v in value if v not in allowed]
            if bad:
                raise ConfigError(key, f"expected values among {list(allowed)}, got {bad}")
        elif value not in allowed:
            raise ConfigError(key, f"expected one of {list(allowed)}, got {value!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None or hi is not None:
        lo_open, hi_open = meta.get("lo_open", False), meta.get("hi_open", False)
        if lo is None:
            allowed = f"{'<' if hi_open else '<='} {hi}"
        elif hi is None:
            allowed = f"{'>' if lo_open else '>='} {lo}"
        else:
            allowed = f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
        for v in value if isinstance(value, tuple) else (value,):
            if not isinstance(v, numbers.Real):
                continue
            too_low = lo is not None and (v <= lo if lo_open else v < lo)
            too_high = hi is not None and (v >= hi if hi_open else v > hi)
            if too_low or too_high:
                raise ConfigError(key, f"expected a value {allowed}, got {v!r}")
    if meta.get("span") and value is not None and value[0] > value[1]:
        raise ConfigError(key, f"expected a [low, high] range with low <= high, got {list(value)}")


def _check_fields(cfg: Any) -> None:
    """Check every field of the dataclass ``cfg`` against its annotation and metadata, storing
    the converted value (int -> float, list -> tuple); ConfigError names ``Class.field``."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        key = f"{type(cfg).__name__}.{f.name}"
        value = _check_type(getattr(cfg, f.name), hints[f.name], key)
        _check_meta(value, f.metadata, key)
        if value is not getattr(cfg, f.name):
            object.__setattr__(cfg, f.name, value)


# ----------------------------------------------------------------------------- dicts
def config_to_dict(cfg: Any) -> Any:
    """A JSON-ready copy of a dataclass config (tuples become lists, nested configs dicts)."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: config_to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [config_to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: config_to_dict(v) for k, v in cfg.items()}
    return cfg


def _structure(tp: Any, value: Any, path: str) -> Any:
    """Nested mappings -> nested configs and lists -> tuples, following the annotation ``tp``."""
    if dataclasses.is_dataclass(tp):
        return value if isinstance(value, tp) else config_from_dict(tp, value, path)
    if typing.get_origin(tp) is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_structure(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            return tuple(value)  # the field check reports the length
        return tuple(_structure(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if _is_union(tp) and value is not None:
        for arg in typing.get_args(tp):
            if ((dataclasses.is_dataclass(arg) and isinstance(value, dict))
                    or (typing.get_origin(arg) is tuple and isinstance(value, (list, tuple)))):
                return _structure(arg, value, path)
    return value


def config_from_dict(cls: type[C], data: Any, path: str = "") -> C:
    """Build the config class ``cls`` from a nested dict; missing keys keep their defaults.

    path: dotted path of this section in the file, for the error messages. Raises ConfigError
    on a non-mapping, an unknown key or an invalid value.
    """
    if not isinstance(data, dict):
        raise ConfigError(path, f"expected a mapping of {cls.__name__} settings, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in data if k not in names]
    if unknown:
        raise ConfigError(_join(path, str(unknown[0])), f"unknown key; known keys here: {sorted(names)}")
    kwargs = {k: _structure(hints[k], v, _join(path, k)) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(_rebase(exc.key, cls, path), exc.message) from exc
    except (TypeError, ValueError) as exc:
        # A class's own check "Class.field: message" names the field too.
        head, sep, message = str(exc).partition(": ")
        if sep and " " not in head and _owned(head, cls):
            raise ConfigError(_rebase(head, cls, path), message) from exc
        raise ConfigError(path, str(exc)) from exc


def _owned(key: str, cls: type) -> bool:
    """Whether ``key`` is ``Class``, ``Class.field...`` or ``Class[i]...`` of ``cls``."""
    name = cls.__name__
    return key == name or key.startswith((f"{name}.", f"{name}["))


def _rebase(key: str, cls: type, path: str) -> str:
    """A key raised by ``cls`` (``Class.field``, ``Class`` or already relative) as a dotted path below ``path``."""
    if _owned(key, cls):
        key = key[len(cls.__name__):].removeprefix(".")
    return _join(path, key)


def merge_config(cfg: C, overrides: Any) -> C:
    """``cfg`` with ``overrides`` (a nested dict of the same layout) applied; ConfigError as
    :func:`config_from_dict`."""
    if not isinstance(overrides, dict):
        raise ConfigError("", f"overrides: expected a mapping of settings, got {overrides!r}")

    def merge(base: dict, new: dict) -> dict:
        out = dict(base)
        for k, v in new.items():
            out[k] = merge(base[k], v) if isinstance(base.get(k), dict) and isinstance(v, dict) else v
        return out

    return config_from_dict(type(cfg), merge(config_to_dict(cfg), overrides))


def load_config_file(path: str | Path) -> dict:
    """Read a YAML (``.yaml``, ``.yml``) or JSON config file into a dict; ConfigError naming the file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError("", f"{path}: cannot read config file ({exc})") from exc
    is_yaml = path.suffix.lower() in (".yaml", ".yml")
    try:
        if is_yaml:
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as exc:  # noqa: BLE001 - re-raised naming the file
        raise ConfigError("", f"{path}: not valid {'YAML' if is_yaml else 'JSON'} ({exc})") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("", f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


class DictConfig:
    """Base of the config classes (frozen dataclasses): field checks from the annotations and
    metadata (checked on construction), ``to_dict`` for files and ``from_dict`` back."""

    def __post_init__(self) -> None:
        _check_fields(self)

    def field_error(self, name: str, message: str) -> ConfigError:
        """The ConfigError of an invalid field ``name`` (checks in a subclass's ``__post_init__``)."""
        return ConfigError(f"{type(self).__name__}.{name}", message)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples become lists, nested configs dicts)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: Any):
        """Inverse of :meth:`to_dict`: missing keys keep their defaults; ConfigError naming an
        unknown key or invalid value."""
        return config_from_dict(cls, data)
