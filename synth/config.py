"""Typed configuration of the dataset generator, named presets and YAML/JSON overrides.

A :class:`GeneratorConfig` is a tree of dataclasses. :func:`load_config` starts
from a preset (``quick``, ``standard``) and applies an override file or dict
whose keys mirror the tree, e.g.::

    sequences: 4
    render: {width: 1280, height: 720}
    keypoints: {sigma_px: 4.0}

Any unknown key or invalid value raises :class:`ConfigError` naming the key by
its dotted path (``render.width``). Ranges are ``[low, high]`` pairs sampled
uniformly per sequence. Units: metres, seconds, degrees where the name says
``_deg``, pixels where it says ``_px``.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = [
    "BodyConfig",
    "CameraConfig",
    "ConfigError",
    "FURNITURE",
    "GeneratorConfig",
    "KeypointConfig",
    "MaskConfig",
    "MOTIONS",
    "MotionConfig",
    "OcclusionConfig",
    "PRESETS",
    "RenderConfig",
    "SceneConfig",
    "apply_overrides",
    "config_to_dict",
    "load_config",
    "preset",
    "validate",
]

Range = tuple[float, float]

FURNITURE = ("sofa", "beanbag", "bed", "stool")


class ConfigError(ValueError):
    """An invalid generator configuration; ``key`` is the dotted path of the culprit."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(f"config key '{key}': {message}")


def _bounds(lo: float | None = None, hi: float | None = None, **extra) -> dict:
    """Field metadata: inclusive bounds checked on scalars and on both ends of ranges."""
    return {"min": lo, "max": hi, **extra}


@dataclass
class SceneConfig:
    """furniture: furniture types cycled over the sequences (sequence i gets
    ``furniture[i % len]``). scene_occluders: add the recipe's table, cabinet and box.
    edge_length: soft-part mesh edge (m). random_materials: draw the soft materials from
    ``synth.scenes.MATERIAL_RANGES`` instead of the defaults."""

    furniture: tuple[str, ...] = field(default=FURNITURE, metadata={"choices": FURNITURE, "nonempty": True})
    scene_occluders: bool = True
    edge_length: float = field(default=0.03, metadata=_bounds(0.01, 0.1))
    random_materials: bool = True


@dataclass
class BodyConfig:
    """Body model and the phenotype ranges (Anny phenotypes in [0, 1]) sampled per sequence."""

    model: Literal["anny"] = "anny"
    resolution: Literal["full", "low"] = "full"
    gender: Range = field(default=(0.0, 1.0), metadata=_bounds(0.0, 1.0))
    age: Range = field(default=(0.45, 0.9), metadata=_bounds(0.0, 1.0))
    muscle: Range = field(default=(0.2, 0.8), metadata=_bounds(0.0, 1.0))
    weight: Range = field(default=(0.2, 0.8), metadata=_bounds(0.0, 1.0))
    height: Range = field(default=(0.2, 0.8), metadata=_bounds(0.0, 1.0))
    proportions: Range = field(default=(0.3, 0.7), metadata=_bounds(0.0, 1.0))


MOTIONS = ("sit_down", "seated_shift", "get_up", "lie_down")


@dataclass
class MotionConfig:
    """kinds: motions (``synth.motion.MOTIONS``); each sequence cycles through those its
    furniture supports (sitting needs a seat, lying a lying surface). frames per sequence;
    fps: frame rate (Hz)."""

    kinds: tuple[str, ...] = field(default=MOTIONS, metadata={"choices": MOTIONS, "nonempty": True})
    frames: int = field(default=30, metadata=_bounds(1, 10_000))
    fps: float = field(default=5.0, metadata=_bounds(0.1, 240.0))


@dataclass
class CameraConfig:
    """Static camera around the person: distance (m) to the body's box centre, world height
    (m, floor at z = 0), vertical field of view (deg), azimuth (deg) relative to the body's
    facing direction; redrawn up to ``max_tries`` times until ``min_in_view`` of the body's
    vertices lie in the image in every frame and (checked by rendering the middle frame)
    the scene hides at most ``1 - min_visible`` of the body's silhouette."""

    distance: Range = field(default=(2.0, 4.0), metadata=_bounds(0.3, 50.0))
    height: Range = field(default=(0.8, 2.0), metadata=_bounds(0.05, 20.0))
    fov_deg: Range = field(default=(50.0, 70.0), metadata=_bounds(5.0, 150.0))
    azimuth_deg: Range = field(default=(-75.0, 75.0), metadata=_bounds(-180.0, 180.0))
    min_in_view: float = field(default=0.97, metadata=_bounds(0.0, 1.0))
    max_tries: int = field(default=200, metadata=_bounds(1, 100_000))
    min_visible: float = field(default=0.6, metadata=_bounds(0.0, 1.0))


@dataclass
class RenderConfig:
    """Image size (pixels), GL backend, depth clip range (m); lighting ranges: ambient
    irradiance and the intensities of a key and a fill directional light (pyrender units:
    a surface facing a light of intensity I receives irradiance I / pi)."""

    width: int = field(default=640, metadata=_bounds(16, 1920))
    height: int = field(default=480, metadata=_bounds(16, 1080))
    backend: Literal["osmesa", "egl"] = "osmesa"
    znear: float = field(default=0.05, metadata=_bounds(1e-3, 10.0))
    zfar: float = field(default=50.0, metadata=_bounds(1.0, 1e4))
    ambient: Range = field(default=(0.3, 0.55), metadata=_bounds(0.0, 5.0))
    key_light: Range = field(default=(2.5, 5.0), metadata=_bounds(0.0, 50.0))
    fill_light: Range = field(default=(0.5, 1.5), metadata=_bounds(0.0, 50.0))


@dataclass
class KeypointConfig:
    """Synthetic OpenPose BODY_25 detector (see ``synth.detectors.detect_keypoints``).

    sigma_px: Gaussian pixel noise per coordinate. confidence: range of visible keypoints
    (high end for zero noise). dropout: probability a keypoint goes missing.
    swap_probability: probability per frame of a left/right swap of the whole body.
    occluded: what a keypoint hidden behind scene/occluders becomes: "low_confidence"
    (confidence in ``occluded_confidence``, noise x ``occluded_sigma_scale``) or "missing".
    occlusion_tolerance: a surface counts as in front of a keypoint when it is closer
    than the keypoint by more than this (m); keypoints sit inside the body.
    """

    sigma_px: float = field(default=2.0, metadata=_bounds(0.0, 100.0))
    confidence: Range = field(default=(0.6, 0.95), metadata=_bounds(0.0, 1.0))
    dropout: float = field(default=0.03, metadata=_bounds(0.0, 1.0))
    swap_probability: float = field(default=0.02, metadata=_bounds(0.0, 1.0))
    occluded: Literal["low_confidence", "missing"] = "low_confidence"
    occluded_confidence: Range = field(default=(0.05, 0.3), metadata=_bounds(0.0, 1.0))
    occluded_sigma_scale: float = field(default=3.0, metadata=_bounds(0.0, 100.0))
    occlusion_tolerance: float = field(default=0.03, metadata=_bounds(0.0, 1.0))


@dataclass
class MaskConfig:
    """Person-mask detector (see ``synth.detectors.degrade_mask``).

    mode: "exact" (the rendered visible-person mask) or "degraded".
    morph_px: range of the erosion (< 0) / dilation (> 0) radius. boundary_noise_px:
    amplitude of the boundary displacement; boundary_noise_scale_px: its correlation
    length along the boundary. holes: range of the number of holes; hole_radius_px: range
    of their radii.
    """

    mode: Literal["exact", "degraded"] = "degraded"
    morph_px: Range = field(default=(-2.0, 2.0), metadata=_bounds(-50.0, 50.0))
    boundary_noise_px: float = field(default=1.5, metadata=_bounds(0.0, 50.0))
    boundary_noise_scale_px: float = field(default=8.0, metadata=_bounds(1.0, 500.0))
    holes: tuple[int, int] = field(default=(0, 2), metadata=_bounds(0, 100))
    hole_radius_px: Range = field(default=(2.0, 5.0), metadata=_bounds(0.5, 200.0))


@dataclass
class OcclusionConfig:
    """Occluder boxes placed between camera and person (see ``synth.occlusion``).

    probability: chance that a sequence gets an occluder. fraction: range of the requested
    hidden fraction of the target (absolute: 0.3 = 30 %); one static box per sequence meets
    it on average over the frames, and the achieved fraction of every frame is stored in
    ``GroundTruth.occlusion_fraction``. target: "body" (the body pixels visible without the
    occluder) or "contact" (body vertices in contact with the scene, by projection).
    sides: where the occluder enters the view from.
    """

    probability: float = field(default=0.0, metadata=_bounds(0.0, 1.0))
    fraction: Range = field(default=(0.2, 0.5), metadata=_bounds(0.0, 0.95))
    target: Literal["body", "contact"] = "body"
    sides: tuple[str, ...] = field(default=("left", "right", "bottom"),
                                   metadata={"choices": ("left", "right", "bottom"), "nonempty": True})


@dataclass
class GeneratorConfig:
    """Everything a generated dataset depends on (with the master ``seed``).

    max_attempts: draws per sequence before giving up when the physics refuses or cannot
    certify a motion or no camera sees the body (``synth.generate.generate_sequence``).
    """

    name: str = "custom"
    sequences: int = field(default=2, metadata=_bounds(1, 100_000))
    seed: int = field(default=0, metadata=_bounds(0, 2**63 - 1))
    max_attempts: int = field(default=4, metadata=_bounds(1, 100))
    scene: SceneConfig = field(default_factory=SceneConfig)
    body: BodyConfig = field(default_factory=BodyConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    keypoints: KeypointConfig = field(default_factory=KeypointConfig)
    mask: MaskConfig = field(default_factory=MaskConfig)
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)


# ----------------------------------------------------------------------------- presets
def _quick() -> GeneratorConfig:
    return GeneratorConfig(
        name="quick",
        sequences=2,
        scene=SceneConfig(furniture=("sofa", "stool"), edge_length=0.05),
        body=BodyConfig(resolution="low"),
        motion=MotionConfig(kinds=("seated_shift",), frames=6, fps=5.0),
        render=RenderConfig(width=320, height=240),
        occlusion=OcclusionConfig(probability=0.5),
    )


def _standard() -> GeneratorConfig:
    return GeneratorConfig(
        name="standard",
        sequences=12,
        scene=SceneConfig(furniture=FURNITURE),
        body=BodyConfig(resolution="full"),
        motion=MotionConfig(frames=30, fps=5.0),
        occlusion=OcclusionConfig(probability=0.25),
    )


PRESETS: dict[str, typing.Callable[[], GeneratorConfig]] = {"quick": _quick, "standard": _standard}


def preset(name: str) -> GeneratorConfig:
    """A fresh copy of the named preset."""
    if name not in PRESETS:
        raise ConfigError("preset", f"expected one of {sorted(PRESETS)}, got {name!r}")
    cfg = PRESETS[name]()
    validate(cfg)
    return cfg


# ----------------------------------------------------------------------------- overrides
def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _coerce(value: Any, tp: Any, key: str, meta: dict) -> Any:
    """Check ``value`` against the annotation ``tp``; return it in the dataclass's form."""
    origin = typing.get_origin(tp)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if not _is_number(value):
            raise ConfigError(key, f"expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    if tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a mapping, got {value!r}")
        return dict(value)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(key, f"expected one of {list(choices)}, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            items = tuple(_coerce(v, args[0], f"{key}[{i}]", {}) for i, v in enumerate(value))
            if meta.get("nonempty") and not items:
                raise ConfigError(key, "expected a non-empty list")
            bad = [v for v in items if "choices" in meta and v not in meta["choices"]]
            if bad:
                raise ConfigError(key, f"expected values among {list(meta['choices'])}, got {bad}")
            return items
        if len(value) != len(args):
            raise ConfigError(key, f"expected a [low, high] pair, got {value!r}")
        items = tuple(_coerce(v, a, f"{key}[{i}]", {}) for i, (v, a) in enumerate(zip(value, args)))
        if items[0] > items[1]:
            raise ConfigError(key, f"expected low <= high, got {list(items)}")
        return items
    raise TypeError(f"config field {key}: unsupported annotation {tp!r}")  # a bug in this module


def _check_bounds(value: Any, key: str, meta: dict) -> None:
    lo, hi = meta.get("min"), meta.get("max")
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if not _is_number(v):
            continue
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise ConfigError(key, f"expected a value in [{lo}, {hi}], got {v!r}")


def validate(cfg: Any, prefix: str = "") -> None:
    """Check every field of a config tree (types, bounds, choices); raise ConfigError."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        key = f"{prefix}{f.name}"
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(hints[f.name]):
            validate(value, key + ".")
            continue
        value = _coerce(value, hints[f.name], key, dict(f.metadata))
        _check_bounds(value, key, dict(f.metadata))


def apply_overrides(cfg: Any, overrides: dict, prefix: str = "") -> Any:
    """A copy of ``cfg`` with ``overrides`` (nested dict mirroring the config tree) applied."""
    if not isinstance(overrides, dict):
        raise ConfigError(prefix.rstrip(".") or "(root)", f"expected a mapping, got {overrides!r}")
    cfg = copy.deepcopy(cfg)
    hints = typing.get_type_hints(type(cfg))
    known = {f.name: f for f in dataclasses.fields(cfg)}
    for name, value in overrides.items():
        key = f"{prefix}{name}"
        if name not in known:
            raise ConfigError(key, f"unknown key; known keys here: {sorted(known)}")
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            setattr(cfg, name, apply_overrides(getattr(cfg, name), value, key + "."))
        else:
            meta = dict(known[name].metadata)
            value = _coerce(value, tp, key, meta)
            _check_bounds(value, key, meta)
            setattr(cfg, name, value)
    return cfg


def _read_file(path: Path) -> dict:
    text = path.read_text()
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError("(file)", f"{path} is not valid JSON: {exc}") from exc
    else:
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError("(file)", f"{path} is not valid YAML: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("(root)", f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def load_config(preset_name: str = "quick", overrides: str | Path | dict | None = None,
                seed: int | None = None) -> GeneratorConfig:
    """Preset + overrides (a YAML/JSON file path or a dict) + an optional seed override."""
    cfg = preset(preset_name)
    if overrides is not None:
        data = overrides if isinstance(overrides, dict) else _read_file(Path(overrides))
        cfg = apply_overrides(cfg, data)
    if seed is not None:
        cfg = apply_overrides(cfg, {"seed": seed})
    validate(cfg)
    return cfg


def config_to_dict(cfg: Any) -> dict:
    """JSON-ready nested dict (tuples become lists); ``apply_overrides`` accepts it back."""
    def plain(v):
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return {f.name: (config_to_dict(getattr(cfg, f.name)) if dataclasses.is_dataclass(getattr(cfg, f.name))
                     else plain(getattr(cfg, f.name))) for f in dataclasses.fields(cfg)}
