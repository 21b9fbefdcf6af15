"""synth.config, synth.generate and ``mcd generate``: config errors, presets, determinism, resume, preview."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from mcd.config import ConfigError, config_from_dict, config_to_dict
from synth.config import FURNITURE, GeneratorConfig, load_config, preset
from synth.generate import MOTION_SUPPORT, generate, plan_sequences
from validation.cli import main as mcd_main


# ----------------------------------------------------------------------------- config
@pytest.mark.parametrize("overrides, key", [
    ({"render": {"widht": 100}}, "render.widht"),
    ({"rendr": {}}, "rendr"),
    ({"render": {"width": -5}}, "render.width"),
    ({"render": {"width": 4000}}, "render.width"),
    ({"render": {"width": 320.5}}, "render.width"),
    ({"render": {"backend": "vulkan"}}, "render.backend"),
    ({"camera": {"distance": [4.0, 2.0]}}, "camera.distance"),
    ({"camera": {"distance": [2.0]}}, "camera.distance"),
    ({"camera": {"fov_deg": [50, "wide"]}}, "camera.fov_deg[1]"),
    ({"scene": {"furniture": ["sofa", "chair"]}}, "scene.furniture"),
    ({"scene": {"furniture": []}}, "scene.furniture"),
    ({"keypoints": {"dropout": 1.5}}, "keypoints.dropout"),
    ({"mask": {"mode": "blurry"}}, "mask.mode"),
    ({"sequences": True}, "sequences"),
    ({"scene": 3}, "scene"),
    ({"physics": {"mjcf": {"timestep": 0.5}}}, "physics.mjcf.timestep"),
    ({"physics": {"settle": {"force_tol": 0.0}}}, "physics.settle.force_tol"),
    ({"physics": {"n_spheres": 5}}, "physics.n_spheres"),
])
def test_bad_config_names_the_key(overrides, key):
    with pytest.raises(ConfigError) as err:
        load_config("quick", overrides)
    assert err.value.key == key
    assert str(err.value).startswith(f"{key}: ")


def test_config_files_yaml_and_json(tmp_path):
    yml = tmp_path / "o.yaml"
    yml.write_text("sequences: 3\nrender:\n  width: 400\n  height: 300\nkeypoints: {sigma_px: 4}\n")
    cfg = load_config("quick", yml, seed=9)
    assert (cfg.sequences, cfg.render.width, cfg.render.height, cfg.keypoints.sigma_px, cfg.seed) == (3, 400, 300,
                                                                                                     4.0, 9)
    js = tmp_path / "o.json"
    js.write_text(json.dumps({"mask": {"holes": [1, 3]}}))
    assert load_config("standard", js).mask.holes == (1, 3)
    bad = tmp_path / "bad.yaml"
    bad.write_text("render: {width: 10, height: 10}\n")
    with pytest.raises(ConfigError, match="render.width"):
        load_config("quick", bad)
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config("quick", broken)


def test_config_round_trips_through_its_dict():
    cfg = preset("standard")
    again = config_from_dict(GeneratorConfig, config_to_dict(cfg))
    assert again == cfg
    with pytest.raises(ConfigError, match="preset"):
        preset("huge")


def test_presets_meet_their_specification():
    quick = preset("quick")
    assert quick.sequences == 2 and quick.motion.frames <= 8
    assert (quick.render.width, quick.render.height) == (320, 240)
    std = preset("standard")
    assert std.sequences >= 12 and std.motion.frames >= 30 and std.motion.fps == 5.0
    plans = plan_sequences(std)
    assert {p.furniture for p in plans} == set(FURNITURE)
    assert len({(p.furniture, p.motion) for p in plans}) >= 6
    for name in ("gender", "age", "muscle", "weight", "height", "proportions"):
        lo, hi = getattr(std.body, name)
        assert hi > lo  # phenotypes vary per sequence
    assert std.camera.distance[1] > std.camera.distance[0] and std.camera.azimuth_deg[1] > std.camera.azimuth_deg[0]
    for p in plans:
        assert MOTION_SUPPORT[p.motion] != "lying" or p.furniture in ("bed", "beanbag")


def test_motion_without_fitting_furniture_is_a_config_error():
    cfg = load_config("quick", {"scene": {"furniture": ["bed"]}, "motion": {"kinds": ["sit_down"]}})
    with pytest.raises(ConfigError, match="motion.kinds"):
        plan_sequences(cfg)


def test_cli_reports_a_bad_config(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("occlusion: {fraction: [0.5, 0.2]}\n")
    assert mcd_main(["generate", "--preset", "quick", "--config", str(bad), "--out", str(tmp_path / "ds")]) == 2
    assert "occlusion.fraction" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


# ----------------------------------------------------------------------------- generation
def _tiny(**changes) -> GeneratorConfig:
    cfg = load_config("quick", {
        "motion": {"frames": 2},
        "render": {"width": 160, "height": 120},
        "occlusion": {"probability": 1.0, "fraction": [0.3, 0.3]},
    })
    return dataclasses.replace(cfg, **changes)


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_generation_is_deterministic_and_resumable(tmp_path):
    from mcd.io.dataset import read_dataset, read_sequence

    cfg = _tiny()
    full = tmp_path / "full"
    report = generate(cfg, full, progress=False, preview=True)
    assert len(report.written) == 2 and report.frames == 4
    digest = _digest(full)
    assert any(k.startswith("previews/") for k in digest)

    # Resume: one sequence, then an interrupted second attempt, then the rest.
    part = tmp_path / "part"
    first = generate(cfg, part, progress=False, preview=True, limit=1)
    assert len(first.written) == 1
    import mcd.io.dataset as dataset

    calls = {"n": 0}
    original = dataset._write_frame

    def dying_write(*args, **kwargs):  # the process "dies" while writing the second frame
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    dataset._write_frame = dying_write
    try:
        with pytest.raises(KeyboardInterrupt):
            generate(cfg, part, progress=False, preview=True)
    finally:
        dataset._write_frame = original
    assert len(read_dataset(part)) == 1  # nothing half-written is visible
    assert not [p for p in part.iterdir() if p.name.startswith(".")]
    rest = generate(cfg, part, progress=False, preview=True)
    assert rest.skipped == first.written and len(rest.written) == 1
    assert _digest(part) == digest  # identical files, resumed or not

    seq = read_sequence(full / report.written[0])
    assert seq.gt is not None and seq.gt.occlusion_fraction.shape == (2,)
    assert np.all(np.abs(seq.gt.occlusion_fraction.mean() - 0.3) < 0.1)
    assert seq.meta["generator"]["occlusion"]["requested"] == pytest.approx(0.3)

    with pytest.raises(ValueError, match="another config or seed"):
        generate(cfg, full, seed=cfg.seed + 1, progress=False)


@pytest.mark.slow
def test_rejected_attempts_are_redrawn(monkeypatch):
    import synth.generate as gen

    cfg = _tiny(sequences=1, max_attempts=2)
    plan = plan_sequences(cfg)[0]
    real = gen._simulate
    calls = []

    def refuse_first(build, model, motion, physics, rng):  # the physics refusing the first draw
        calls.append(motion.meta)
        if len(calls) == 1:
            raise gen.SequenceRejected("physics: refused for the test")
        return real(build, model, motion, physics, rng)

    monkeypatch.setattr(gen, "_simulate", refuse_first)
    seq = gen.generate_sequence(cfg, plan, gen._model(cfg))
    assert seq.meta["generator"]["attempt"] == 1
    assert seq.meta["generator"]["rejected"] == ["attempt 0: physics: refused for the test"]
    assert calls[0] != calls[1]  # the second attempt redrew the motion

    def refuse_all(*args):
        raise gen.SequenceRejected("physics: never")

    monkeypatch.setattr(gen, "_simulate", refuse_all)
    with pytest.raises(RuntimeError, match=f"all {cfg.max_attempts} attempts rejected"):
        gen.generate_sequence(cfg, plan, gen._model(cfg))


def test_a_sequence_that_always_fails_is_recorded_and_the_run_goes_on(monkeypatch, tmp_path):
    import json

    import synth.generate as gen

    cfg = _tiny(sequences=2, max_attempts=1)
    first = plan_sequences(cfg)[0].name
    real = gen._simulate

    def refuse_first_sequence(build, model, motion, physics, rng):
        if calls.setdefault("n", 0) == 0:
            calls["n"] = 1
            raise gen.SequenceRejected("physics: refused for the test")
        return real(build, model, motion, physics, rng)

    calls: dict = {}
    monkeypatch.setattr(gen, "_simulate", refuse_first_sequence)
    report = generate(cfg, tmp_path / "d", progress=False)
    assert list(report.failed) == [first]
    assert len(report.written) == 1
    assert json.loads((tmp_path / "d" / "failures.json").read_text()) == report.failed


def test_young_scale_multiplies_every_soft_modulus_and_nothing_else():
    import numpy as np

    from synth.config import GeneratorConfig, SceneConfig
    from synth.generate import _build_scene, plan_sequences

    def materials(scale, random_materials):
        cfg = GeneratorConfig(scene=SceneConfig(furniture=("sofa",), young_scale=scale,
                                                random_materials=random_materials))
        build = _build_scene(cfg, plan_sequences(cfg)[0], np.random.default_rng(3))
        return {p.name: p.material for p in build.soft_parts}

    for random_materials in (True, False):
        base, soft = materials(1.0, random_materials), materials(0.5, random_materials)
        assert base and set(base) == set(soft)
        for name, m in base.items():
            assert soft[name].young == pytest.approx(0.5 * m.young, rel=1e-12)
            assert (soft[name].poisson, soft[name].density) == (m.poisson, m.density)


@pytest.mark.slow
def test_oks_keypoint_noise_changes_only_the_keypoints(tmp_path):
    from mcd.io.dataset import read_sequence

    pixel = generate(_tiny(), tmp_path / "pixel", progress=False, limit=1)
    cfg = _tiny()
    cfg = dataclasses.replace(cfg, keypoints=dataclasses.replace(cfg.keypoints, noise_model="oks", oks_outliers=0.2))
    oks = generate(cfg, tmp_path / "oks", progress=False, limit=1)
    name = pixel.written[0]
    assert oks.written == [name]
    a, b = _digest(tmp_path / "pixel" / name), _digest(tmp_path / "oks" / name)
    changed = {k for k in a if a[k] != b.get(k)}
    # The same scene, body, physics, camera and images: only detections (and their record) differ.
    assert changed and all(k.endswith("_keypoints.json") or k == "sequence.json" for k in changed)
    seq = read_sequence(tmp_path / "oks" / name)
    assert len(seq.meta["generator"]["detector"]["outliers"]) == seq.num_frames
