"""``mcd stress``: every method's accuracy as one difficulty is turned up.

::

    mcd stress --axis keypoint_noise --levels 0 2 5 10 --out out/stress            # quick preset
    mcd stress --axis occlusion --levels 0 0.2 0.4 0.6 --preset standard --out out/stress
    mcd stress --axis init_rotation --levels 0 15 30 --data DIR --methods smplifyx mcd_full --out out/stress
    mcd stress --axis keypoint_noise_oks --preset standard --sequences 4 --out out/stress  # 4 standard sequences

Axes (level unit in brackets):

* ``occlusion`` [fraction]: an occluder box hides this fraction of the contact regions (the
  generator's ``occlusion`` control, target "contact"); the data are regenerated per level.
* ``stiffness`` [x]: the ground truth's Young's moduli multiplied by this (the generator's
  ``scene.young_scale``) while the methods keep their priors; the data are regenerated per level.
* ``init_rotation`` [deg]: the Stage-1 start (the Stage-1 bodies every later stage and baseline
  starts from) turned by this angle about its root joint, about one random axis per sequence.
* ``init_translation`` [m]: the Stage-1 start moved by this distance in one random direction per sequence.
* ``keypoint_noise`` [px]: Gaussian noise of this sigma added to each detected keypoint coordinate;
  keypoints pushed out of the image become missing (a detector reports none there).
* ``keypoint_noise_oks`` [x]: the OKS detector-noise model (docs/detectors.md) with this ``oks_scale``
  added to the detections: per-joint sigma level x COCO's OKS sigma x the person's image scale (from
  its mask), correlated over time, with the generator's default share of outliers (wrong limb,
  swapped side).
* ``mask_noise`` [px]: the person masks degraded by :func:`synth.detectors.degrade_mask` with
  erosion/dilation up to the level, boundary noise of the level's amplitude and up to level/2 holes.
* ``contact_noise`` [rate]: the noisy-oracle body-contact estimator flipping each label with this
  probability (``FitConfig.contacts``, see :func:`contact_noise_overrides`).

Perturbations are seeded per sequence and axis, not per level (common random numbers: a level
scales the same draws), so curves are smooth in the level and runs are reproducible.

The Stage-1 start is perturbed through the pipeline's own hook, ``FitConfig.init_perturbation``
(:mod:`mcd.stages.start_perturbation`: applied after Stage 1, recorded in every result's config).
A plug-in method (docs/methods.md) sees the perturbed data and inputs of every axis; of the two
``init_*`` ones it receives the setting in its config, which the built-in Stage 1 applies.

Writes ``OUT/stress_<axis>.json`` (per method and level: every evaluate metric, failures) and
``OUT/stress_<axis>.png`` (PJE and non-collision against the level). A failing fit or evaluation is
recorded for its level and never stops the run; no NaN reaches the files (non-finite numbers are
recorded as failures and stored as null).
"""
from __future__ import annotations

import dataclasses
import io
import math
import sys
import traceback
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mcd.config import config_to_dict, merge_config
from mcd.io import FrameInputs, LazyFrames, Sequence, package_versions, write_results
from mcd.io._files import atomic_write_bytes, write_json
from mcd.pipeline import FitConfig, fit_sequence, resolve_methods
from validation.bench import generate_data, load_bench_config
from validation.evaluate import METRIC_KEYS, evaluate
from validation.fit import iter_sequence_dirs, load_sequence
from validation.report import display_name, method_color, ordered_methods


@dataclass(frozen=True)
class Axis:
    """One stress axis: ``kind`` says what a level changes ("data": regenerates the dataset,
    "inputs": the loaded sequence, "start": the Stage-1 start, "config": the FitConfig)."""

    name: str
    unit: str
    kind: str
    default_levels: tuple[float, ...]
    max_level: float


AXES: dict[str, Axis] = {a.name: a for a in (
    Axis("occlusion", "fraction of contact regions hidden", "data", (0.0, 0.2, 0.4, 0.6), 0.95),
    Axis("stiffness", "x the ground truth's Young's modulus", "data", (0.5, 1.0, 2.0), 20.0),
    Axis("init_rotation", "deg", "start", (0.0, 15.0, 30.0, 60.0), 180.0),
    Axis("init_translation", "m", "start", (0.0, 0.1, 0.25, 0.5), 10.0),
    Axis("keypoint_noise", "px", "inputs", (0.0, 2.0, 5.0, 10.0), 1000.0),
    Axis("keypoint_noise_oks", "x COCO's OKS sigmas", "inputs", (0.0, 0.25, 0.5, 1.0), 20.0),
    Axis("mask_noise", "px", "inputs", (0.0, 2.0, 5.0, 10.0), 50.0),
    Axis("contact_noise", "label flip rate", "config", (0.0, 0.05, 0.1, 0.2), 1.0),
)}
#: Issue 8 section 4 targets checked per level: (name, method, reference, largest level or None).
TARGETS = (("mcd_full PJE <= smplifyx PJE", "mcd_full", "smplifyx", None),
           ("mcd_full PJE <= mcd_s1s2 PJE up to 40% occlusion", "mcd_full", "mcd_s1s2", 0.4))
PLOT_METRICS = (("pje_mm", "PJE (mm)"), ("non_collision_pct", "non-collision (%)"))


@dataclass
class StressReport:
    """Outcome of :func:`run_stress`: the JSON content and the files written."""

    content: dict
    json_path: Path
    png_path: Path

    @property
    def failures(self) -> int:
        return int(self.content["failures"])


def log(message: str) -> None:
    print(f"[mcd stress] {message}", file=sys.stderr, flush=True)


def check_levels(axis: str, levels) -> list[float]:
    """The levels as floats, checked for the axis (finite, >= 0, <= the axis maximum)."""
    if axis not in AXES:
        raise ValueError(f"axis: expected one of {sorted(AXES)}, got {axis!r}")
    out = [float(v) for v in levels]
    if not out:
        raise ValueError(f"levels: expected at least one level for {axis}, got none")
    bad = [v for v in out if not (math.isfinite(v) and 0.0 <= v <= AXES[axis].max_level)]
    if bad:
        raise ValueError(f"levels: {axis} takes levels in [0, {AXES[axis].max_level}] ({AXES[axis].unit}), got {bad}")
    return out


def sequence_rng(seed: int, axis: str, sequence: str, *extra: int) -> np.random.Generator:
    """The random stream of one sequence on one axis (``extra``: e.g. a frame index), independent of the level."""
    return np.random.default_rng([int(seed), zlib.crc32(axis.encode()), zlib.crc32(sequence.encode()), *extra])


# ----------------------------------------------------------------------------- input perturbations
def perturb_keypoints(keypoints: np.ndarray, sigma_px: float, image_size: tuple[int, int],
                      rng: np.random.Generator) -> np.ndarray:
    """(T, 25, 3) detections with N(0, sigma_px^2) added to x and y of the detected ones.

    Keypoints pushed outside the image [-0.5, W - 0.5] x [-0.5, H - 0.5] get confidence 0 (missing).
    """
    kp = _check_keypoints(keypoints)
    if not sigma_px >= 0:
        raise ValueError(f"sigma_px: expected >= 0, got {sigma_px}")
    noise = rng.standard_normal(kp[..., :2].shape).astype(np.float32)
    detected = kp[..., 2] > 0
    kp[..., :2] += np.where(detected[..., None], sigma_px * noise, 0.0).astype(np.float32)
    return _drop_outside(kp, image_size)


def perturb_keypoints_oks(keypoints: np.ndarray, scales: np.ndarray, oks_scale: float, fps: float,
                          image_size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(T, 25, 3) detections moved by the OKS noise model (``synth.detectors.oks_noise_process``).

    scales: (T,) the person's image scale per frame (px, ``person_scale`` of its mask). A detected
    keypoint moves to the detected position of its source (itself, or for an outlier a wrong limb
    or its other side's joint, when that one is detected) plus ``oks_scale`` x its OKS sigma x the
    scale times the unit noise. Outlier share and correlation time: the generator's defaults.
    oks_scale 0 leaves the detections as they are (the axis' reference level, outliers included).
    """
    from synth.config import KeypointConfig
    from synth.detectors import OKS_SIGMAS_BODY25, oks_noise_process

    kp = _check_keypoints(keypoints)
    T = len(kp)
    s = np.asarray(scales, np.float64)
    if s.shape != (T,) or not np.isfinite(s).all() or (s < 0).any():
        raise ValueError(f"scales: expected ({T},) finite person scales >= 0 (px), got shape {s.shape}")
    if not oks_scale >= 0:
        raise ValueError(f"oks_scale: expected >= 0, got {oks_scale}")
    if oks_scale == 0:
        return kp
    defaults = KeypointConfig()
    oks = oks_noise_process(T, fps, defaults.oks_outliers, defaults.oks_correlation_s, rng)
    detected = kp[..., 2] > 0
    frames = np.arange(T)[:, None]
    source = np.where(detected[frames, oks.source], oks.source, np.arange(25))  # an undetected source: itself
    sigma = oks_scale * OKS_SIGMAS_BODY25[None] * s[:, None]
    moved = kp[frames, source, :2] + oks.unit * sigma[..., None]
    kp[..., :2] = np.where(detected[..., None], moved, kp[..., :2]).astype(np.float32)
    return _drop_outside(kp, image_size)


def _check_keypoints(keypoints: np.ndarray) -> np.ndarray:
    kp = np.array(keypoints, dtype=np.float32, copy=True)
    if kp.ndim != 3 or kp.shape[1:] != (25, 3):
        raise ValueError(f"keypoints: expected (T, 25, 3) BODY_25, got {kp.shape}")
    return kp


def _drop_outside(kp: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Keypoints pushed outside the image [-0.5, W - 0.5] x [-0.5, H - 0.5] get confidence 0 (missing)."""
    W, H = image_size
    outside = (kp[..., 0] < -0.5) | (kp[..., 0] > W - 0.5) | (kp[..., 1] < -0.5) | (kp[..., 1] > H - 0.5)
    kp[..., 2] = np.where(outside, 0.0, kp[..., 2])
    kp[..., :2] = np.where(outside[..., None], np.clip(kp[..., :2], -0.5, [W - 0.5, H - 0.5]), kp[..., :2])
    return kp


def mask_noise_config(level_px: float):
    """The :class:`synth.config.MaskConfig` of a mask_noise level (px); level 0 is the exact mask."""
    from synth.config import MaskConfig

    if level_px == 0:
        return MaskConfig(mode="exact")
    return MaskConfig(mode="degraded", morph_px=(-level_px, level_px), boundary_noise_px=level_px,
                      holes=(0, int(math.ceil(level_px / 2))),
                      hole_radius_px=(max(0.5, level_px / 2), max(0.5, level_px)))


def perturb_sequence(seq: Sequence, axis: str, level: float, seed: int) -> Sequence:
    """A copy of ``seq`` whose detections (keypoint_noise, keypoint_noise_oks) or person masks
    (mask_noise) are perturbed.

    The frames stay lazy: each is read and perturbed on access, a mask from its own random stream
    (seed, axis, sequence, frame), so the result does not depend on the access order.
    """
    from synth.detectors import degrade_mask, person_scale

    if axis not in ("keypoint_noise", "keypoint_noise_oks", "mask_noise"):
        raise ValueError(f"axis: expected keypoint_noise, keypoint_noise_oks or mask_noise, got {axis!r}")
    frames = seq.frames
    size = (int(seq.camera.width), int(seq.camera.height))
    if axis.startswith("keypoint_noise"):
        rng = sequence_rng(seed, axis, seq.name)
        if axis == "keypoint_noise":
            kp = perturb_keypoints(seq.keypoints_array(), level, size, rng)
        elif level == 0:  # the data as they are: no need to read every mask for the person scales
            kp = seq.keypoints_array()
        else:
            scales = np.array([person_scale(f.person_mask) for f in frames])
            kp = perturb_keypoints_oks(seq.keypoints_array(), scales, level, float(seq.fps), size, rng)

        def load(t: int) -> FrameInputs:
            return dataclasses.replace(frames[t], keypoints=kp[t])
    else:
        kp = seq.keypoints_array()
        cfg = mask_noise_config(level)

        def load(t: int) -> FrameInputs:
            f = frames[t]
            rng = sequence_rng(seed, axis, seq.name, t)
            return dataclasses.replace(f, person_mask=degrade_mask(np.asarray(f.person_mask, bool), cfg, rng))
    return dataclasses.replace(seq, frames=LazyFrames(load, kp))


# ----------------------------------------------------------------------------- configs per level
def contact_noise_overrides(level: float, seed: int) -> dict:
    """FitConfig overrides of a contact_noise level (the flip rate): the noisy-oracle estimator."""
    return {"contacts": {"kind": "noisy_oracle", "noisy": {"flip_rate": level, "seed": seed}}}


def level_fit_config(base: FitConfig, axis: str, level: float) -> FitConfig:
    """The FitConfig of a level: contact_noise's estimator, or init_*'s start perturbation."""
    if axis in ("init_rotation", "init_translation"):
        key = "rotation_deg" if axis == "init_rotation" else "translation_m"
        return merge_config(base, {"init_perturbation": {key: level, "seed": base.seed}})
    if axis != "contact_noise":
        return base
    try:
        return merge_config(base, contact_noise_overrides(level, base.seed))
    except ValueError as exc:
        raise ValueError(f"axis contact_noise: the FitConfig has no noisy-oracle contact setting "
                         f"({exc}); expected FitConfig.contacts.kind and FitConfig.contacts.noisy.flip_rate") from exc


def data_overrides(axis: str, base: dict, level: float) -> dict:
    """Generator overrides of one level of a data axis (``occlusion``, ``stiffness``)."""
    if axis == "occlusion":
        return occlusion_overrides(base, level)
    if axis == "stiffness":
        if not level > 0:
            raise ValueError(f"axis stiffness: expected a positive modulus factor, got {level}")
        return {**base, "scene": {**(base.get("scene") or {}), "young_scale": float(level)}}
    raise ValueError(f"axis {axis!r} does not regenerate the data")


def occlusion_overrides(base: dict, level: float) -> dict:
    """Generator overrides of an occlusion level: every sequence gets an occluder hiding ``level`` of
    its contact regions (none at level 0)."""
    occ = {"probability": 0.0} if level == 0 else {"probability": 1.0, "fraction": [level, level], "target": "contact"}
    merged = {k: v for k, v in base.items()}
    merged["occlusion"] = {**(base.get("occlusion") or {}), **occ}
    return merged


# ----------------------------------------------------------------------------- the run
def _finite_metrics(row: dict | None) -> tuple[dict, list[str]]:
    """The evaluate row's metrics with non-finite numbers replaced by None (and named)."""
    out, bad = {}, []
    for key in METRIC_KEYS:
        v = None if row is None else row.get(key)
        if isinstance(v, float) and not math.isfinite(v):
            bad.append(key)
            v = None
        out[key] = v
    return out, bad


def _fit_level(sequences: list[Path], axis: str, level: float, methods: list[str], cfg: FitConfig,
               root: Path, progress: bool) -> dict[str, list[dict]]:
    """Fit every method on every sequence of one level into ``root/<method>``; return failures per method."""
    from tqdm import tqdm

    failures: dict[str, list[dict]] = {m: [] for m in methods}
    kind = AXES[axis].kind
    bar = tqdm(total=len(sequences) * len(methods), desc=f"{axis}={level:g}", disable=not progress, file=sys.stderr)
    for seq_dir in sequences:
        try:
            seq = load_sequence(seq_dir)
            # The level's results are scored against the unperturbed data they were derived from.
            fingerprint = seq.fingerprint()
            if kind == "inputs":
                seq = perturb_sequence(seq, axis, level, cfg.seed)
        except Exception as exc:  # noqa: BLE001 - recorded for the level
            for m in methods:
                failures[m].append({"sequence": seq_dir.name, "error": f"{type(exc).__name__}: {exc}"})
            bar.update(len(methods))
            continue
        for method in methods:
            try:
                result = fit_sequence(seq, method, cfg)
                write_results(root / method, dataclasses.replace(result, data_fingerprint=fingerprint), overwrite=True)
            except Exception as exc:  # noqa: BLE001 - recorded for the level
                failures[method].append({"sequence": seq.name, "error": f"{type(exc).__name__}: {exc}",
                                         "traceback": traceback.format_exc(limit=6)})
            bar.update(1)
    bar.close()
    return failures


def _achieved_occlusion(sequences: list[Path]) -> float | None:
    vals = []
    for d in sequences:
        gt = load_sequence(d).gt
        if gt is not None and gt.occlusion_fraction is not None:
            vals.append(np.asarray(gt.occlusion_fraction, np.float64))
    return float(np.mean(np.concatenate(vals))) if vals else None


def check_targets(results: dict[str, list[dict]], levels: list[float], axis: str) -> list[dict]:
    """Issue 8's targets per level where both methods have a PJE: {target, level, holds}."""
    out = []
    for name, method, ref, max_level in TARGETS:
        if method not in results or ref not in results or (max_level is not None and axis != "occlusion"):
            continue
        for i, level in enumerate(levels):
            if max_level is not None and level > max_level:
                continue
            a, b = results[method][i]["pje_mm"], results[ref][i]["pje_mm"]
            out.append({"target": name, "level": level, "holds": None if a is None or b is None else bool(a <= b)})
    return out


def run_stress(axis: str, levels, out: str | Path, methods: list[str] | None = None, preset: str = "quick",
               data: str | Path | None = None, config: str | Path | None = None, seed: int | None = None,
               progress: bool = True, sequences: int | None = None) -> StressReport:
    """Run every method at every level of ``axis`` (module docstring); write the JSON and the plot.

    data: an existing dataset (not for ``occlusion`` or ``stiffness``, which regenerate the data per level).
    config: a bench config file ({generator, fit}). seed: the generator's and the methods' seed,
    which also seeds the perturbations. sequences: only the first this many sequences of the data
    (generated or given), e.g. 4 of ``standard``, so that curves are not judged on a dozen frames.
    """
    levels = check_levels(axis, levels)
    if sequences is not None and not (isinstance(sequences, int) and sequences >= 1):
        raise ValueError(f"sequences: expected a positive number of sequences, got {sequences!r}")
    method_list = resolve_methods(methods)
    bench_cfg = load_bench_config(config, seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    kind = AXES[axis].kind
    if kind == "data" and data is not None:
        raise ValueError(f"axis {axis} regenerates the data at every level: give --preset, not --data")
    level_cfgs = [level_fit_config(bench_cfg.fit, axis, lv) for lv in levels]  # fail early on a bad axis/config
    base_data = None
    if kind != "data":
        base_data = Path(data) if data is not None else \
            generate_data(preset, bench_cfg.generator, out / "data", bench_cfg.seed, progress, sequences)[0]
    results: dict[str, list[dict]] = {m: [] for m in method_list}
    level_info = []
    for i, (level, cfg) in enumerate(zip(levels, level_cfgs)):
        log(f"level {i + 1}/{len(levels)}: {axis} = {level:g}")
        info: dict = {"level": level}
        if kind == "data":
            overrides = data_overrides(axis, bench_cfg.generator, level)
            data_dir = generate_data(preset, overrides, out / "data" / f"{axis}_{level:g}", bench_cfg.seed, progress,
                                     sequences)[0]
        else:
            data_dir = base_data
        seq_dirs = iter_sequence_dirs(data_dir)[:sequences]
        if axis == "occlusion":
            info["achieved_occlusion"] = _achieved_occlusion(seq_dirs)
        root = out / "results" / axis / f"level{i}_{level:g}"
        failures = _fit_level(seq_dirs, axis, level, method_list, cfg, root, progress)
        for m in method_list:
            row, fails = None, list(failures[m])
            try:
                if (root / m).is_dir():  # one method at a time: a bad result spoils only its own row
                    row = evaluate(data_dir, [root / m], allow_partial=True)["methods"].get(m)
            except Exception as exc:  # noqa: BLE001 - recorded for the level
                fails.append({"sequence": None, "error": f"evaluate: {type(exc).__name__}: {exc}"})
            metrics, bad = _finite_metrics(row)
            if bad:
                fails.append({"sequence": None, "error": f"non-finite metrics: {bad}"})
            if row is None and not fails:
                fails.append({"sequence": None, "error": "no result was scored"})
            results[m].append({"level": level, **metrics, "per_frame_pje_mm": (row or {}).get("per_frame_pje_mm", {}),
                               "failures": fails})
        level_info.append(info)
    n_fail = sum(len(r["failures"]) for rows in results.values() for r in rows)
    content = {"axis": axis, "unit": AXES[axis].unit, "levels": levels, "methods": method_list,
               "preset": preset if data is None else None, "data": None if data is None else str(data),
               "sequences": sequences,
               "seed": bench_cfg.fit.seed, "generator_overrides": bench_cfg.generator,
               "fit_config": config_to_dict(bench_cfg.fit), "package_versions": package_versions(),
               "level_info": level_info, "results": results, "targets": check_targets(results, levels, axis),
               "failures": n_fail}
    json_path = write_json(out / f"stress_{axis}.json", content)
    png_path = plot_stress(content, out / f"stress_{axis}.png")
    return StressReport(content=content, json_path=json_path, png_path=png_path)


def plot_stress(content: dict, path: str | Path) -> Path:
    """PJE and non-collision against the level, one line per method; red rings mark levels with failures."""
    fig = Figure(figsize=(10.0, 4.0))
    FigureCanvasAgg(fig)
    levels = content["levels"]
    for j, (key, label) in enumerate(PLOT_METRICS):
        ax = fig.add_subplot(1, 2, j + 1)
        for m in ordered_methods(content["results"]):
            rows = content["results"][m]
            y = np.array([np.nan if r[key] is None else r[key] for r in rows], np.float64)
            ax.plot(levels, y, marker="o", color=method_color(m), label=display_name(m))
            failed = [i for i, r in enumerate(rows) if r["failures"]]
            if failed:
                yf = np.where(np.isfinite(y[failed]), y[failed], np.nanmin(y) if np.isfinite(y).any() else 0.0)
                ax.scatter(np.asarray(levels)[failed], yf, s=120, facecolors="none", edgecolors="red", zorder=5)
        ax.set_xlabel(f"{content['axis']} ({content['unit']})")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if j == 0:
            ax.legend(fontsize=8)
    fig.suptitle(f"stress: {content['axis']}" + (f" ({content['failures']} failure(s), red rings)"
                                                 if content["failures"] else ""), fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return atomic_write_bytes(Path(path), buf.getvalue())
