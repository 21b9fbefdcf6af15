"""Typed configs <-> plain dicts (JSON/YAML files), for any nest of frozen dataclasses.

``config_from_dict`` rejects unknown keys and wraps a field's own validation error
with its dotted path (``stage2.obs_weight: ...``), so a bad file names the key.
"""
from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import Any, TypeVar

C = TypeVar("C")


def config_to_dict(cfg: Any) -> Any:
    """A JSON-ready copy of a dataclass config (tuples become lists)."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: config_to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [config_to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: config_to_dict(v) for k, v in cfg.items()}
    return cfg


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return config_from_dict(tp, value, path)
    if origin is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        return tuple(value)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None:
            return None
        for arg in typing.get_args(tp):
            if arg is not type(None):
                try:
                    return _convert(arg, value, path)
                except (TypeError, ValueError):
                    continue
        return value
    return value


def config_from_dict(cls: type[C], data: Any, path: str = "") -> C:
    """Build ``cls`` from a dict; missing keys keep their defaults."""
    where = path or cls.__name__
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a mapping of settings, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        key = f"{path}.{unknown[0]}" if path else unknown[0]
        raise ValueError(f"{key}: unknown setting; known at {where}: {sorted(names)}")
    kwargs = {k: _convert(hints[k], v, f"{path}.{k}" if path else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        if path and not str(exc).startswith(path):
            raise ValueError(f"{path}: {exc}") from exc
        raise


class DictConfig:
    """Mixin of the typed configs: ``to_dict`` for files, ``from_dict`` back (unknown keys raise)."""

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples become lists, nested configs dicts)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: Any):
        """Inverse of :meth:`to_dict`: missing keys keep their defaults; TypeError for a non-dict,
        ValueError naming the unknown key(s)."""
        if not isinstance(data, dict):
            raise TypeError(f"{cls.__name__}.from_dict: expected a dict, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown key(s) {unknown}; known: {sorted(known)}")
        return config_from_dict(cls, data)


def merge_config(cfg: C, overrides: dict) -> C:
    """``cfg`` with ``overrides`` (a nested dict of the same layout) applied."""
    base = config_to_dict(cfg)

    def merge(a: dict, b: dict, path: str) -> dict:
        out = dict(a)
        for k, v in b.items():
            if k not in a:
                key = f"{path}.{k}" if path else k
                raise ValueError(f"{key}: unknown setting; known: {sorted(a)}")
            out[k] = merge(a[k], v, f"{path}.{k}" if path else k) if isinstance(a[k], dict) and isinstance(v, dict) else v
        return out

    return config_from_dict(type(cfg), merge(base, overrides, ""))


def load_config_file(path: str | Path) -> dict:
    """Read a YAML or JSON config file into a dict (clear error naming the file)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read config file ({exc})") from exc
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as exc:  # noqa: BLE001 - re-raised naming the file
        raise ValueError(f"{path}: not valid {'YAML' if path.suffix in ('.yaml', '.yml') else 'JSON'} ({exc})") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data
