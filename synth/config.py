"""Typed configuration of the dataset generator, named presets and YAML/JSON overrides.

A :class:`GeneratorConfig` is a tree of config classes (``mcd.config``). :func:`load_config`
starts from a preset (``quick``, ``standard``) and applies an override file or dict whose
keys mirror the tree, e.g.::

    sequences: 4
    render: {width: 1280, height: 720}
    keypoints: {sigma_px: 4.0}
    physics: {mjcf: {timestep: 0.002}}

Any unknown key or invalid value raises ``mcd.config.ConfigError`` naming the key by its
dotted path (``render.width``). Ranges are ``[low, high]`` pairs sampled uniformly per
sequence. Units: metres, seconds, degrees where the name says ``_deg``, pixels where it
says ``_px``.
"""
from __future__ import annotations

import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from mcd.config import ConfigError, DictConfig, bounds, choices, load_config_file, merge_config, span
from synth.physics.config import SimConfig

__all__ = [
    "CameraConfig",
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
    "SubjectConfig",
    "load_config",
    "preset",
]

Range = tuple[float, float]

FURNITURE = ("sofa", "beanbag", "bed", "stool")


@dataclass(frozen=True)
class SceneConfig(DictConfig):
    """furniture: furniture types cycled over the sequences (sequence i gets
    ``furniture[i % len]``). scene_occluders: add the recipe's table, cabinet and box.
    edge_length: soft-part mesh edge (m). random_materials: draw the soft materials from
    ``synth.scenes.MATERIAL_RANGES`` instead of the defaults. young_scale: every soft part's Young's
    modulus (drawn or default) multiplied by this (``mcd stress --axis stiffness``: ground truth
    softer or stiffer than any estimator's prior assumes)."""

    furniture: tuple[str, ...] = field(default=FURNITURE, metadata=choices(*FURNITURE))
    scene_occluders: bool = True
    edge_length: float = field(default=0.03, metadata=bounds(0.01, 0.1))
    random_materials: bool = True
    young_scale: float = field(default=1.0, metadata=bounds(0.05, 20.0))


@dataclass(frozen=True)
class SubjectConfig(DictConfig):
    """The simulated person: body model and resolution, and the ranges of the Anny phenotypes
    (each in [0, 1]) sampled per sequence.

    model "smplx" (the user's licensed files) needs ``model_path``, the folder holding
    ``SMPLX_<GENDER>.npz`` (or that file); ``smplx_gender`` picks the file, ``num_betas`` the
    shape coefficients, each drawn uniformly from ``betas`` per sequence (the phenotype ranges
    are then unused). SMPL-X has one resolution: ``resolution`` must stay "full".
    """

    model: Literal["anny", "smplx"] = "anny"
    resolution: Literal["full", "low"] = "full"
    model_path: str | None = None
    smplx_gender: Literal["neutral", "male", "female"] = "neutral"
    num_betas: int = field(default=10, metadata=bounds(1, 300))
    betas: Range = field(default=(-1.5, 1.5), metadata=span(-5.0, 5.0))
    gender: Range = field(default=(0.0, 1.0), metadata=span(0.0, 1.0))
    age: Range = field(default=(0.45, 0.9), metadata=span(0.0, 1.0))
    muscle: Range = field(default=(0.2, 0.8), metadata=span(0.0, 1.0))
    weight: Range = field(default=(0.2, 0.8), metadata=span(0.0, 1.0))
    height: Range = field(default=(0.2, 0.8), metadata=span(0.0, 1.0))
    proportions: Range = field(default=(0.3, 0.7), metadata=span(0.0, 1.0))

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.model == "smplx" and not self.model_path:
            raise self.field_error("model_path", "body.model 'smplx' needs the SMPL-X model folder "
                                   "(holding SMPLX_<GENDER>.npz) or file")
        if self.model == "smplx" and self.resolution != "full":
            raise self.field_error("resolution", "SMPL-X has one resolution: expected 'full'")


MOTIONS = ("sit_down", "seated_shift", "get_up", "lie_down")


@dataclass(frozen=True)
class MotionConfig(DictConfig):
    """kinds: motions (``synth.motion.MOTIONS``); each sequence cycles through those its
    furniture supports (sitting needs a seat, lying a lying surface). frames per sequence;
    fps: frame rate (Hz)."""

    kinds: tuple[str, ...] = field(default=MOTIONS, metadata=choices(*MOTIONS))
    frames: int = field(default=30, metadata=bounds(1, 10_000))
    fps: float = field(default=5.0, metadata=bounds(0.1, 240.0))


@dataclass(frozen=True)
class CameraConfig(DictConfig):
    """Static camera around the person: distance (m) to the body's box centre, world height
    (m, floor at z = 0), vertical field of view (deg), azimuth (deg) relative to the body's
    facing direction; redrawn up to ``max_tries`` times until ``min_in_view`` of the body's
    vertices lie in the image in every frame and (checked by rendering the middle frame)
    the scene hides at most ``1 - min_visible`` of the body's silhouette."""

    distance: Range = field(default=(2.0, 4.0), metadata=span(0.3, 50.0))
    height: Range = field(default=(0.8, 2.0), metadata=span(0.05, 20.0))
    fov_deg: Range = field(default=(50.0, 70.0), metadata=span(5.0, 150.0))
    azimuth_deg: Range = field(default=(-75.0, 75.0), metadata=span(-180.0, 180.0))
    min_in_view: float = field(default=0.97, metadata=bounds(0.0, 1.0))
    max_tries: int = field(default=200, metadata=bounds(1, 100_000))
    min_visible: float = field(default=0.6, metadata=bounds(0.0, 1.0))


@dataclass(frozen=True)
class RenderConfig(DictConfig):
    """Image size (pixels), GL backend, depth clip range (m); lighting ranges: ambient
    irradiance and the intensities of a key and a fill directional light (pyrender units:
    a surface facing a light of intensity I receives irradiance I / pi)."""

    width: int = field(default=640, metadata=bounds(16, 1920))
    height: int = field(default=480, metadata=bounds(16, 1080))
    backend: Literal["osmesa", "egl"] = "osmesa"
    znear: float = field(default=0.05, metadata=bounds(1e-3, 10.0))
    zfar: float = field(default=50.0, metadata=bounds(1.0, 1e4))
    ambient: Range = field(default=(0.3, 0.55), metadata=span(0.0, 5.0))
    key_light: Range = field(default=(2.5, 5.0), metadata=span(0.0, 50.0))
    fill_light: Range = field(default=(0.5, 1.5), metadata=span(0.0, 50.0))


@dataclass(frozen=True)
class KeypointConfig(DictConfig):
    """Synthetic OpenPose BODY_25 detector (see ``synth.detectors.detect_keypoints``).

    sigma_px: Gaussian pixel noise per coordinate. confidence: range of visible keypoints
    (high end for zero noise). dropout: probability a keypoint goes missing.
    swap_probability: probability per frame of a left/right swap of the whole body.
    occluded: what a keypoint hidden behind scene/occluders becomes: "low_confidence"
    (confidence in ``occluded_confidence``, noise x ``occluded_sigma_scale``) or "missing".
    occlusion_tolerance: a surface counts as in front of a keypoint when it is closer
    than the keypoint by more than this (m); keypoints sit inside the body.
    noise_model: "pixel" (sigma_px for every keypoint, independent per frame) or "oks" (a
        detector's error: per-keypoint sigma ``oks_scale`` x COCO's OKS sigma x the person's
        image scale, correlated over ``oks_correlation_s`` seconds, with ``oks_outliers`` of the
        keypoints on a wrong limb or the other side; ``synth.detectors.oks_noise_process``).
    oks_scale: the OKS model's factor on COCO's tabulated per-keypoint sigmas (docs/detectors.md).
    oks_outliers: share of keypoints that are outliers (OKS model).
    oks_correlation_s: correlation time of the OKS model's noise (s); 0 = independent frames.
    """

    sigma_px: float = field(default=2.0, metadata=bounds(0.0, 100.0))
    confidence: Range = field(default=(0.6, 0.95), metadata=span(0.0, 1.0))
    dropout: float = field(default=0.03, metadata=bounds(0.0, 1.0))
    swap_probability: float = field(default=0.02, metadata=bounds(0.0, 1.0))
    occluded: Literal["low_confidence", "missing"] = "low_confidence"
    occluded_confidence: Range = field(default=(0.05, 0.3), metadata=span(0.0, 1.0))
    occluded_sigma_scale: float = field(default=3.0, metadata=bounds(0.0, 100.0))
    occlusion_tolerance: float = field(default=0.03, metadata=bounds(0.0, 1.0))
    noise_model: Literal["pixel", "oks"] = "pixel"
    oks_scale: float = field(default=0.25, metadata=bounds(0.0, 20.0))
    oks_outliers: float = field(default=0.02, metadata=bounds(0.0, 1.0))
    oks_correlation_s: float = field(default=0.3, metadata=bounds(0.0, 60.0))


@dataclass(frozen=True)
class MaskConfig(DictConfig):
    """Person-mask detector (see ``synth.detectors.degrade_mask``).

    mode: "exact" (the rendered visible-person mask) or "degraded".
    morph_px: range of the erosion (< 0) / dilation (> 0) radius. boundary_noise_px:
    amplitude of the boundary displacement; boundary_noise_scale_px: its correlation
    length along the boundary. holes: range of the number of holes; hole_radius_px: range
    of their radii.
    """

    mode: Literal["exact", "degraded"] = "degraded"
    morph_px: Range = field(default=(-2.0, 2.0), metadata=span(-50.0, 50.0))
    boundary_noise_px: float = field(default=1.5, metadata=bounds(0.0, 50.0))
    boundary_noise_scale_px: float = field(default=8.0, metadata=bounds(1.0, 500.0))
    holes: tuple[int, int] = field(default=(0, 2), metadata=span(0, 100))
    hole_radius_px: Range = field(default=(2.0, 5.0), metadata=span(0.5, 200.0))


@dataclass(frozen=True)
class OcclusionConfig(DictConfig):
    """Occluder boxes placed between camera and person (see ``synth.occlusion``).

    probability: chance that a sequence gets an occluder. fraction: range of the requested
    hidden fraction of the target (absolute: 0.3 = 30 %); one static box per sequence meets
    it on average over the frames, and the achieved fraction of every frame is stored in
    ``GroundTruth.occlusion_fraction``. target: "body" (the body pixels visible without the
    occluder) or "contact" (body vertices in contact with the scene, by projection).
    sides: where the occluder enters the view from.
    """

    probability: float = field(default=0.0, metadata=bounds(0.0, 1.0))
    fraction: Range = field(default=(0.2, 0.5), metadata=span(0.0, 0.95))
    target: Literal["body", "contact"] = "body"
    sides: tuple[str, ...] = field(default=("left", "right", "bottom"),
                                   metadata=choices("left", "right", "bottom"))


@dataclass(frozen=True)
class GeneratorConfig(DictConfig):
    """Everything a generated dataset depends on (with the master ``seed``).

    max_attempts: draws per sequence before giving up when the physics refuses or cannot
    certify a motion or no camera sees the body (``synth.generate.generate_sequence``).
    body: the person; physics: the ground-truth simulation (``synth.physics.config``).
    """

    name: str = "custom"
    sequences: int = field(default=2, metadata=bounds(1, 100_000))
    seed: int = field(default=0, metadata=bounds(0, 2**63 - 1))
    max_attempts: int = field(default=4, metadata=bounds(1, 100))
    scene: SceneConfig = field(default_factory=SceneConfig)
    body: SubjectConfig = field(default_factory=SubjectConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    keypoints: KeypointConfig = field(default_factory=KeypointConfig)
    mask: MaskConfig = field(default_factory=MaskConfig)
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)
    physics: SimConfig = field(default_factory=SimConfig)


# ----------------------------------------------------------------------------- presets
def _quick() -> GeneratorConfig:
    return GeneratorConfig(
        name="quick",
        sequences=2,
        scene=SceneConfig(furniture=("sofa", "stool"), edge_length=0.05),
        body=SubjectConfig(resolution="low"),
        motion=MotionConfig(kinds=("seated_shift",), frames=6, fps=5.0),
        render=RenderConfig(width=320, height=240),
        occlusion=OcclusionConfig(probability=0.5),
    )


def _standard() -> GeneratorConfig:
    return GeneratorConfig(
        name="standard",
        sequences=12,
        scene=SceneConfig(furniture=FURNITURE),
        body=SubjectConfig(resolution="full"),
        motion=MotionConfig(frames=30, fps=5.0),
        occlusion=OcclusionConfig(probability=0.25),
    )


PRESETS: dict[str, typing.Callable[[], GeneratorConfig]] = {"quick": _quick, "standard": _standard}


def preset(name: str) -> GeneratorConfig:
    """A fresh copy of the named preset."""
    if name not in PRESETS:
        raise ConfigError("preset", f"expected one of {sorted(PRESETS)}, got {name!r}")
    return PRESETS[name]()


# ----------------------------------------------------------------------------- overrides
def load_config(preset_name: str = "quick", overrides: str | Path | dict | None = None,
                seed: int | None = None) -> GeneratorConfig:
    """Preset + overrides (a YAML/JSON file path or a dict) + an optional seed override."""
    cfg = preset(preset_name)
    if overrides is not None:
        cfg = merge_config(cfg, overrides if isinstance(overrides, dict) else load_config_file(overrides))
    if seed is not None:
        cfg = merge_config(cfg, {"seed": seed})
    return cfg
