"""Appearance of a rendered sequence: per-label colours and lights sampled per sequence, and the
placed occluder boxes (:mod:`synth.render` draws them, :mod:`synth.occlusion` places them)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mcd.io.structures import SceneMesh
from synth.config import RenderConfig

__all__ = ["Appearance", "Light", "OccluderBox", "sample_appearance"]


@dataclass
class Light:
    """A directional light. direction: (3,) unit world vector the light travels along;
    color: (3,) RGB in [0, 1]; intensity: pyrender units (lux-like)."""

    direction: np.ndarray
    color: np.ndarray
    intensity: float


@dataclass
class Appearance:
    """Colours (RGB in [0, 1]) and lighting of one sequence.

    skin, top, bottom, shoes: (3,) body colours; long_sleeves / long_trousers / barefoot
    choose which body parts show skin. label_colors: scene class name -> (3,).
    background: (3,); ambient: ambient irradiance; lights: directional lights.
    """

    skin: np.ndarray
    top: np.ndarray
    bottom: np.ndarray
    shoes: np.ndarray
    long_sleeves: bool
    long_trousers: bool
    barefoot: bool
    label_colors: dict[str, np.ndarray]
    background: np.ndarray
    ambient: float
    lights: list[Light] = field(default_factory=list)

    def body_vertex_colors(self, part_labels, part_names) -> np.ndarray:
        """(V, 3) per-vertex colours from body part labels (V,) indexing ``part_names``."""
        labels = np.asarray(part_labels)
        colour_of = {}
        for name in part_names:
            if name.startswith(("head", "hand")):
                colour_of[name] = self.skin
            elif name.startswith("arm"):
                colour_of[name] = self.top if self.long_sleeves else self.skin
            elif name.startswith(("torso", "back")):
                colour_of[name] = self.top
            elif name.startswith(("gluteus", "thigh")):
                colour_of[name] = self.bottom
            elif name.startswith("lower_leg"):
                colour_of[name] = self.bottom if self.long_trousers else self.skin
            elif name.startswith(("foot", "sole")):
                colour_of[name] = self.skin if self.barefoot else self.shoes
            else:
                colour_of[name] = self.top
        table = np.stack([colour_of[n] for n in part_names])
        if labels.min() < 0 or labels.max() >= len(part_names):
            raise ValueError(f"part_labels: expected values in [0, {len(part_names)}), "
                             f"got [{labels.min()}, {labels.max()}]")
        return table[labels]

    def scene_vertex_colors(self, scene: SceneMesh) -> np.ndarray:
        """(N, 3) per-vertex colours of a scene mesh from its semantic labels."""
        table = np.stack([self.label_colors.get(n, np.full(3, 0.6)) for n in scene.label_names])
        return table[np.asarray(scene.labels)]

    def to_dict(self) -> dict:
        """JSON-ready summary (stored in the sequence metadata)."""
        return {
            "skin": self.skin.tolist(), "top": self.top.tolist(), "bottom": self.bottom.tolist(),
            "shoes": self.shoes.tolist(), "long_sleeves": self.long_sleeves,
            "long_trousers": self.long_trousers, "barefoot": self.barefoot,
            "label_colors": {k: v.tolist() for k, v in self.label_colors.items()},
            "background": self.background.tolist(), "ambient": self.ambient,
            "lights": [{"direction": l.direction.tolist(), "color": l.color.tolist(), "intensity": l.intensity}
                       for l in self.lights],
        }


# Skin tones from light to dark (sRGB / 255), spanning the Fitzpatrick scale.
_SKIN_TONES = np.array([
    [255, 224, 196], [241, 194, 167], [224, 172, 138], [198, 134, 98],
    [161, 102, 70], [120, 74, 48], [85, 52, 36],
]) / 255.0
_FABRIC = np.array([
    [120, 40, 40], [60, 80, 120], [70, 110, 70], [150, 140, 120], [90, 90, 95],
    [180, 160, 60], [110, 60, 120], [200, 200, 190], [40, 40, 45], [160, 90, 50],
]) / 255.0
_WOOD = np.array([[140, 100, 60], [100, 70, 45], [180, 140, 95], [70, 50, 35], [200, 180, 150]]) / 255.0
_FLOOR = np.array([[150, 120, 90], [120, 120, 120], [180, 170, 150], [90, 70, 55], [200, 200, 200]]) / 255.0


def _jitter(rng: np.random.Generator, rgb: np.ndarray, amount: float) -> np.ndarray:
    return np.clip(rgb * rng.uniform(1.0 - amount, 1.0 + amount, size=3), 0.0, 1.0)


def _pick(rng: np.random.Generator, palette: np.ndarray, amount: float = 0.12) -> np.ndarray:
    return _jitter(rng, palette[rng.integers(len(palette))], amount)


def _label_palette(name: str) -> np.ndarray:
    n = name.lower()
    if "floor" in n or "ground" in n:
        return _FLOOR
    if any(k in n for k in ("frame", "leg", "wood", "base", "rigid", "stool", "table")):
        return _WOOD
    return _FABRIC


def _random_light_direction(rng: np.random.Generator, elevation_deg: tuple[float, float]) -> np.ndarray:
    az = rng.uniform(-math.pi, math.pi)
    el = math.radians(rng.uniform(*elevation_deg))
    # The light travels downward: from the sky position towards the scene.
    return -np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def sample_appearance(rng: np.random.Generator, label_names, cfg: RenderConfig) -> Appearance:
    """Skin tone, clothing, furniture colours (per scene class in ``label_names``) and lighting."""
    skin = _jitter(rng, _SKIN_TONES[rng.integers(len(_SKIN_TONES))], 0.06)
    lights = [
        Light(_random_light_direction(rng, (35.0, 80.0)), _jitter(rng, np.ones(3), 0.08),
              float(rng.uniform(*cfg.key_light))),
        Light(_random_light_direction(rng, (10.0, 50.0)), _jitter(rng, np.ones(3), 0.08),
              float(rng.uniform(*cfg.fill_light))),
    ]
    return Appearance(
        skin=skin,
        top=_pick(rng, _FABRIC, 0.2),
        bottom=_pick(rng, _FABRIC, 0.2),
        shoes=_pick(rng, _WOOD[[1, 3]], 0.2),
        long_sleeves=bool(rng.random() < 0.5),
        long_trousers=bool(rng.random() < 0.6),
        barefoot=bool(rng.random() < 0.3),
        label_colors={n: _pick(rng, _label_palette(n)) for n in label_names},
        background=_pick(rng, _FLOOR, 0.3),
        ambient=float(rng.uniform(*cfg.ambient)),
        lights=lights,
    )


# ----------------------------------------------------------------------------- occluders
@dataclass
class OccluderBox:
    """An upright box standing in the world (z up).

    center: (3,) world centre (m); size: (3,) full extents along its local x (right),
    y (forward) and z (up) axes (m); yaw: rotation about world z (rad) of the local
    axes; color: (3,) RGB in [0, 1].
    """

    center: np.ndarray
    size: np.ndarray
    yaw: float
    color: np.ndarray

    def pose(self) -> np.ndarray:
        """(4, 4) box-to-world transform."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = self.center
        return T

    def to_dict(self) -> dict:
        return {"center": np.asarray(self.center).tolist(), "size": np.asarray(self.size).tolist(),
                "yaw": float(self.yaw), "color": np.asarray(self.color).tolist()}
