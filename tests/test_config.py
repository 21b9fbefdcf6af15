"""mcd.config, the config base of mcd and synth: declared checks, dotted-key errors, dicts, files, overrides."""
from __future__ import annotations

import json
import pickle
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pytest

from mcd.config import (
    ConfigError, DictConfig, bounds, choices, config_from_dict, config_to_dict, load_config_file, merge_config, span,
)


@dataclass(frozen=True)
class Inner(DictConfig):
    weight: float = field(default=1.0, metadata=bounds(0.0))
    rate: float = field(default=0.5, metadata=bounds(0.0, 1.0, lo_open=True))
    window: tuple[float, float] = field(default=(0.2, 0.4), metadata=span(0.0, 1.0))


@dataclass(frozen=True)
class Outer(DictConfig):
    steps: int = field(default=10, metadata=bounds(1, 100))
    mode: Literal["fast", "exact"] = "fast"
    parts: tuple[str, ...] = field(default=("a",), metadata=choices("a", "b"))
    label: str | None = None
    flag: bool = False
    inner: Inner = field(default_factory=Inner)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.mode == "exact" and self.steps < 50:
            raise self.field_error("steps", f"expected >= 50 in exact mode, got {self.steps}")


@dataclass(frozen=True)
class HandChecked(DictConfig):
    """A class with its own ValueError checks (the style before the declared ones)."""

    gain: float = 1.0

    def __post_init__(self) -> None:
        if not self.gain > 0:
            raise ValueError(f"HandChecked.gain: expected > 0, got {self.gain}")


@dataclass(frozen=True)
class Sections(DictConfig):
    outer: Outer = field(default_factory=Outer)
    hand: HandChecked = field(default_factory=HandChecked)


# ----------------------------------------------------------------------------- declared checks
@pytest.mark.parametrize("kwargs, key", [
    ({"steps": 0}, "Outer.steps"),
    ({"steps": 101}, "Outer.steps"),
    ({"steps": 2.5}, "Outer.steps"),
    ({"steps": True}, "Outer.steps"),
    ({"mode": "slow"}, "Outer.mode"),
    ({"parts": ()}, "Outer.parts"),
    ({"parts": ("a", "c")}, "Outer.parts"),
    ({"label": 3}, "Outer.label"),
    ({"flag": 1}, "Outer.flag"),
    ({"inner": {"weight": 1.0}}, "Outer.inner"),
    ({"mode": "exact", "steps": 10}, "Outer.steps"),
])
def test_declared_checks_name_class_and_field(kwargs, key):
    with pytest.raises(ConfigError) as err:
        Outer(**kwargs)
    assert err.value.key == key
    assert str(err.value).startswith(f"{key}: expected")
    assert isinstance(err.value, ValueError)  # callers catching ValueError keep working


@pytest.mark.parametrize("kwargs, key, message", [
    ({"weight": -1.0}, "Inner.weight", "expected a value >= 0.0, got -1.0"),
    ({"weight": float("nan")}, "Inner.weight", "expected a finite number"),
    ({"rate": 0.0}, "Inner.rate", "expected a value in (0.0, 1.0], got 0.0"),
    ({"rate": 1.5}, "Inner.rate", "expected a value in (0.0, 1.0], got 1.5"),
    ({"window": (0.5, 0.1)}, "Inner.window", "low <= high"),
    ({"window": (0.5, 1.5)}, "Inner.window", "[0.0, 1.0], got 1.5"),
    ({"window": (0.5,)}, "Inner.window", "expected a list of 2 values"),
    ({"window": (0.1, "x")}, "Inner.window[1]", "expected a finite number, got 'x'"),
])
def test_bounds_and_spans(kwargs, key, message):
    with pytest.raises(ConfigError) as err:
        Inner(**kwargs)
    assert err.value.key == key and message in err.value.message


def test_values_are_stored_in_their_declared_form():
    cfg = Outer(steps=np.int64(20), parts=["a", "b"], inner=Inner(weight=2, window=[0, 1]))
    assert type(cfg.steps) is int and cfg.parts == ("a", "b")
    assert type(cfg.inner.weight) is float and cfg.inner.window == (0.0, 1.0)
    assert Outer(label=None).label is None and Outer(label="x").label == "x"
    with pytest.raises(AttributeError):
        cfg.steps = 3  # frozen


# ----------------------------------------------------------------------------- dicts and dotted keys
def test_round_trip_through_a_dict_and_json():
    cfg = Sections(outer=Outer(mode="exact", steps=60, parts=("b", "a"), label="x", inner=Inner(rate=0.25)))
    d = cfg.to_dict()
    assert d["outer"]["parts"] == ["b", "a"] and d["outer"]["inner"]["window"] == [0.2, 0.4]
    assert Sections.from_dict(json.loads(json.dumps(d))) == cfg
    assert config_from_dict(Sections, {}) == Sections()
    assert config_to_dict(cfg) == d


@pytest.mark.parametrize("data, key", [
    ({"outer": {"inner": {"rate": 0.0}}}, "outer.inner.rate"),
    ({"outer": {"inner": {"window": [0.1, "x"]}}}, "outer.inner.window[1]"),
    ({"outer": {"inner": {"wieght": 1.0}}}, "outer.inner.wieght"),
    ({"outr": {}}, "outr"),
    ({"outer": 3}, "outer"),
    ({"outer": {"mode": "exact"}}, "outer.steps"),
    ({"hand": {"gain": -1.0}}, "hand.gain"),
])
def test_file_errors_name_the_dotted_key(data, key):
    with pytest.raises(ConfigError) as err:
        config_from_dict(Sections, data)
    assert err.value.key == key
    assert str(err.value).startswith(f"{key}: ")
    if key.endswith(("wieght", "outr")):
        assert "unknown key" in str(err.value) and "known keys here" in str(err.value)


def test_merge_applies_nested_overrides():
    base = Sections(outer=Outer(label="kept"))
    merged = merge_config(base, {"outer": {"steps": 42, "inner": {"weight": 3}}})
    assert (merged.outer.steps, merged.outer.label, merged.outer.inner.weight, merged.outer.inner.rate) == (42, "kept",
                                                                                                          3.0, 0.5)
    assert merged.hand == base.hand
    with pytest.raises(ConfigError, match=r"^outer\.inner\.nope: unknown key"):
        merge_config(base, {"outer": {"inner": {"nope": 1}}})
    with pytest.raises(ConfigError, match="expected a mapping"):
        merge_config(base, [1])


def test_config_error_survives_pickling():  # raised in worker processes
    err = pickle.loads(pickle.dumps(ConfigError("render.width", "expected a value in [16, 1920], got 5")))
    assert (err.key, err.message, str(err)) == ("render.width", "expected a value in [16, 1920], got 5",
                                                "render.width: expected a value in [16, 1920], got 5")


# ----------------------------------------------------------------------------- the methods' config
@pytest.mark.parametrize("data, key", [
    ({"stage1": {"optimize_shape": "no"}}, "stage1.optimize_shape"),  # a non-empty string once read as true
    ({"stage1": {"camera_iterations": 2.5}}, "stage1.camera_iterations"),
    ({"stage1": {"anneal": []}}, "stage1.anneal"),
    ({"stage1": {"anneal": [{"pose_prior_weight": -1.0, "shape_prior_weight": 1.0, "hyperbend_weight": 1.0,
                             "iterations": 5}]}}, "stage1.anneal[0].pose_prior_weight"),
    ({"stage2": {"rescale_range": [1.1, 1.4]}}, "stage2.rescale_range"),
    ({"stage2": {"lr_milestones": [0.5, 1.0]}}, "stage2.lr_milestones"),
    ({"stage2": {"raycast": {"contact_threshold": 0.0}}}, "stage2.raycast.contact_threshold"),
    ({"stage3": {"energy": {"rho_px": 0.0}}}, "stage3.energy.rho_px"),
    ({"stage3": {"control_target": "vertex"}}, "stage3.control_target"),
    ({"prox": {"contact_parts": ["tail"]}}, "prox.contact_parts"),
    ({"posa": {"contact_threshold": 0.0}}, "posa.contact_threshold"),
    ({"contacts": {"kind": "magic"}}, "contacts.kind"),
    ({"body": {"kind": "smpl"}}, "body.kind"),
    ({"seed": 1.5}, "seed"),
])
def test_fit_config_errors_name_the_dotted_key(data, key):
    from mcd.pipeline import FitConfig

    with pytest.raises(ConfigError) as err:
        config_from_dict(FitConfig, data)
    assert err.value.key == key and err.value.message.startswith("expected")


def test_fit_config_round_trip():
    from mcd.pipeline import FitConfig

    cfg = FitConfig()
    assert FitConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


# ----------------------------------------------------------------------------- the reader
def test_yaml_and_json_files(tmp_path):
    yml = tmp_path / "c.yaml"
    yml.write_text("outer:\n  steps: 7\n  parts: [b]\n  inner: {window: [0.1, 0.3]}\n")
    js = tmp_path / "c.json"
    js.write_text(json.dumps({"outer": {"steps": 7, "parts": ["b"], "inner": {"window": [0.1, 0.3]}}}))
    assert load_config_file(yml) == load_config_file(js)
    cfg = config_from_dict(Sections, load_config_file(yml))
    assert cfg.outer.steps == 7 and cfg.outer.parts == ("b",) and cfg.outer.inner.window == (0.1, 0.3)
    empty = tmp_path / "empty.yml"
    empty.write_text("")
    assert load_config_file(empty) == {}
    for name, text, message in (("broken.json", "{", "not valid JSON"), ("broken.yaml", "a: [1", "not valid YAML"),
                                ("list.yaml", "- 1\n", "expected a mapping at the top level")):
        (tmp_path / name).write_text(text)
        with pytest.raises(ConfigError, match=message) as err:
            load_config_file(tmp_path / name)
        assert name in str(err.value)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config_file(tmp_path / "missing.yaml")


# ----------------------------------------------------------------------------- physics in the generator config
def test_physics_overrides_reach_the_simulation(tmp_path, monkeypatch):
    import synth.generate as gen
    import synth.physics.simulate as simulate
    from synth.config import load_config
    from synth.physics.config import SimConfig

    file = tmp_path / "physics.yaml"
    file.write_text("physics:\n  n_spheres: 500\n  mjcf: {timestep: 0.002, contact_solref: [0.004, 1.0]}\n"
                    "  settle: {force_tol: 0.01}\n")
    cfg = load_config("quick", file)
    assert isinstance(cfg.physics, SimConfig)
    assert (cfg.physics.n_spheres, cfg.physics.mjcf.timestep, cfg.physics.settle.force_tol) == (500, 0.002, 0.01)
    assert cfg.physics.mjcf.dof == "trilinear"  # untouched settings keep the preset's
    assert config_to_dict(cfg)["physics"]["mjcf"]["contact_solref"] == [0.004, 1.0]  # dataset.json records it

    seen = {}

    def fake_simulate(build, model, motion, config, seed):
        seen["config"] = config
        raise ValueError("stop here")

    monkeypatch.setattr(simulate, "simulate_sequence", fake_simulate)
    with pytest.raises(gen.SequenceRejected, match="stop here"):
        gen._simulate(None, None, None, cfg.physics, np.random.default_rng(0))
    assert seen["config"] is cfg.physics


def test_physics_settings_build_the_scene_model():
    import torch

    from mcd.body import load_body_model
    from synth.config import load_config
    from synth.physics.proxies import ProxyBuilder
    from synth.physics.simulate import BodySimulation
    from synth.scenes import build_scene, default_recipe

    cfg = load_config("quick", {"physics": {"mjcf": {"timestep": 0.002, "contact_solref": [0.004, 1.0]},
                                            "body_damping": 500.0}})
    build = build_scene(default_recipe("stool", occluders=False), edge_length=0.06)
    model = load_body_model("anny", resolution="low")
    shape = np.full(model.shape_dim, 0.5)
    with torch.no_grad():
        params = model.default_params(1)
        params.shape = params.shape.new_tensor(shape)[None]
        vertices = model(params).vertices[0].double().numpy() + [0.0, 0.0, 1.0]
    sim = BodySimulation(build, ProxyBuilder(model, shape, n_spheres=cfg.physics.n_spheres), vertices, cfg.physics)
    assert sim.model.opt.timestep == pytest.approx(0.002)
    assert sim.model.dof_damping[sim.body.dof_adr] == pytest.approx(500.0)
