"""Synthetic benchmark datasets with exact ground truth (the library of ``mcd generate``).

For each sequence: build a scene (``synth.scenes``), make a motion on its support surface
(``synth.motion``), settle it with the physics (``synth.physics``), render every frame
(``synth.render``), synthesise detections (``synth.detectors``), optionally place an
occluder (``synth.occlusion``), and write the sequence in dataset format v1
(``mcd.io.dataset.write_sequence``). ``<out>/dataset.json`` records the resolved config,
the seed and the package versions.

Determinism: sequence ``i`` draws everything from ``SeedSequence([seed, i, attempt])`` (one
child stream per stage), so its files depend on the master seed, its index and the config
only, not on the number of workers or on which sequences were already on disk. An attempt
the physics refuses or cannot certify, or that no camera can film, is redrawn (attempt + 1,
at most ``max_attempts``); the reasons are kept in the sequence metadata.

Resume: a sequence whose folder is complete (``sequence_complete``) is skipped; folders
are written atomically, so an interrupted run leaves finished sequences and nothing else.
Re-running into a folder made with another config or seed is an error.

Importing this module is cheap (the CLI, ``validation.cli.generate``, imports it for every
command); the heavy packages load when a dataset is generated.
"""
from __future__ import annotations

import dataclasses
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from mcd.config import ConfigError, config_to_dict
from synth.config import GeneratorConfig, preset

__all__ = ["GenerationReport", "SequencePlan", "SequenceRejected", "generate", "generate_sequence", "plan_sequences",
           "write_preview"]

#: Support surface each motion is anchored to (see ``synth.motion``).
MOTION_SUPPORT = {"sit_down": "seat", "seated_shift": "seat", "get_up": "seat", "lie_down": "lying"}
#: Support surfaces each furniture type offers (``synth.scenes.build_scene``).
FURNITURE_SUPPORTS = {"sofa": ("seat", "backrest"), "bed": ("lying",), "stool": ("seat",),
                      "beanbag": ("seat", "lying")}
#: Furniture material fields and their ``MATERIAL_RANGES`` entries.
_MATERIAL_FIELDS = {"sofa": {"seat_material": "seat_foam", "back_material": "back_foam"},
                    "bed": {"material": "mattress"}, "stool": {"material": "stool_foam"},
                    "beanbag": {"material": "beanbag"}}
PREVIEW_DIR = "previews"
# New streams go last: SeedSequence children are fixed by index, so the others do not change.
_STREAMS = ("scene", "body", "motion", "physics", "camera", "appearance", "occlusion", "detector", "oks")


@dataclass(frozen=True)
class SequencePlan:
    """What sequence ``index`` will contain: its name, furniture, motion and seed entropy."""

    index: int
    name: str
    furniture: str
    motion: str


def plan_sequences(cfg: GeneratorConfig) -> list[SequencePlan]:
    """The sequences of a config (furniture cycled, motions cycled per furniture).

    Raises ConfigError ('motion.kinds') when a furniture type supports none of the motions.
    """
    plans = []
    for i in range(cfg.sequences):
        furniture = cfg.scene.furniture[i % len(cfg.scene.furniture)]
        kinds = [k for k in cfg.motion.kinds if MOTION_SUPPORT[k] in FURNITURE_SUPPORTS[furniture]]
        if not kinds:
            raise ConfigError("motion.kinds", f"none of {list(cfg.motion.kinds)} fits furniture {furniture!r} "
                              f"(it offers {list(FURNITURE_SUPPORTS[furniture])}; sitting needs 'seat', "
                              "lying needs 'lying')")
        kind = kinds[(i // len(cfg.scene.furniture)) % len(kinds)]
        plans.append(SequencePlan(i, f"seq{i:04d}_{furniture}_{kind}", furniture, kind))
    return plans


def _streams(seed: int, index: int, attempt: int):
    import numpy as np

    children = np.random.SeedSequence([seed, index, attempt]).spawn(len(_STREAMS))
    return {name: np.random.default_rng(c) for name, c in zip(_STREAMS, children)}


class SequenceRejected(RuntimeError):
    """One attempt at a sequence drew something that does not work out (the physics refused
    or could not certify the motion, or no camera sees the body); the next attempt redraws."""


# ----------------------------------------------------------------------------- one sequence
def _build_scene(cfg: GeneratorConfig, plan: SequencePlan, rng):
    from synth.scenes import MATERIAL_RANGES, build_scene, default_recipe

    recipe = default_recipe(plan.furniture, occluders=cfg.scene.scene_occluders)
    fields = _MATERIAL_FIELDS[plan.furniture]
    if cfg.scene.random_materials:
        materials = {f: MATERIAL_RANGES[r].sample(rng) for f, r in fields.items()}
    else:
        materials = {f: getattr(recipe.furniture, f) for f in fields}
    if cfg.scene.young_scale != 1.0:
        materials = {f: dataclasses.replace(m, young=m.young * cfg.scene.young_scale) for f, m in materials.items()}
    recipe = dataclasses.replace(recipe, furniture=dataclasses.replace(recipe.furniture, **materials))
    return build_scene(recipe, edge_length=cfg.scene.edge_length)


def _sample_shape(cfg: GeneratorConfig, model, rng):
    """(S,) the person's shape: Anny phenotypes from their ranges, or SMPL-X betas from ``body.betas``."""
    import numpy as np

    if cfg.body.model == "smplx":
        return rng.uniform(*cfg.body.betas, size=model.shape_dim)
    ranges = {n: getattr(cfg.body, n) for n in ("gender", "age", "muscle", "weight", "height", "proportions")}
    names = list(model.shape_names)
    if set(names) != set(ranges):
        raise ValueError(f"body model shape names {names} do not match the config's phenotypes {sorted(ranges)}")
    return np.array([rng.uniform(*ranges[n]) for n in names])


#: sim_meta entries that measure time: they differ run to run, so they stay out of the files.
_TIMING_KEYS = ("wall_time", "sim_time", "frames_per_second", "steps_per_second")


def _simulate(build, model, motion, physics, rng):
    """The physics step: settle the motion on the scene with the settings ``physics`` (a SimConfig).

    Returns the GroundTruth (world frame) with the timings removed from sim_meta.
    """
    from synth.physics.certificate import SimulationError
    from synth.physics.simulate import simulate_sequence

    try:
        gt = simulate_sequence(build, model, motion, physics, seed=int(rng.integers(2**31 - 1)))
    except (SimulationError, ValueError) as exc:  # ValueError: the motion does not fit the scene
        raise SequenceRejected(f"physics: {exc}") from exc
    return dataclasses.replace(gt, sim_meta={k: v for k, v in gt.sim_meta.items() if k not in _TIMING_KEYS})


def _body_keypoints(model, gt):
    """(T, 25, 3) BODY_25 keypoints of the ground-truth bodies; checks them against gt.vertices."""
    import numpy as np
    import torch

    from mcd.body import BodyParams

    p = gt.body
    dt = model.dtype
    params = BodyParams(*(torch.as_tensor(np.asarray(a), dtype=dt)
                          for a in (p.shape, p.pose, p.global_orient, p.transl)))
    with torch.no_grad():
        out = model(params)
    vertices = out.vertices.double().numpy()
    gap = float(np.abs(vertices - np.asarray(gt.vertices, np.float64)).max())
    if gap > 1e-3:
        raise ValueError(f"ground truth: the body model does not reproduce gt.vertices from gt.body "
                         f"(max difference {gap * 1000:.2f} mm)")
    return out.keypoints.double().numpy()


def _room_bounds(room, margin: float = 0.3):
    """(lo (2,), hi (2,)) xy region a camera may stand in: the floor inside the walls, less a margin.

    room: ``synth.scenes.Room`` (floor centred on the origin, walls on its edges).
    """
    import numpy as np

    half = 0.5 * np.asarray(room.size, np.float64)
    lo, hi = -half + margin, half - margin
    inset = {"left": (lo, 0, 1), "right": (hi, 0, -1), "back": (lo, 1, 1), "front": (hi, 1, -1)}
    for wall in room.walls:
        arr, axis, sign = inset[wall]
        arr[axis] += sign * room.thickness
    return lo, hi


def _choose_camera(cfg, gt, facing, renderer_for, rng):
    """Camera draws until the body is in view, the camera inside the room and the body not
    hidden by the scene (middle frame rendered).

    renderer_for: camera -> a Renderer of this sequence showing that camera (one renderer
    is made once and moved). Returns (camera, visible fraction).
    """
    import numpy as np

    from synth.cameras import sample_camera

    lo, hi = _room_bounds(renderer_for.build.recipe.room)
    mid = gt.vertices.shape[0] // 2
    best = 0.0
    for _ in range(cfg.camera.max_tries):
        cam = sample_camera(rng, gt.vertices, cfg.camera, cfg.render.width, cfg.render.height, facing=facing)
        eye = -cam.world_to_camera[:3, :3].T @ cam.world_to_camera[:3, 3]
        if np.any(eye[:2] < lo) or np.any(eye[:2] > hi):
            continue
        r = renderer_for(cam)
        whole = r.person_mask(gt.vertices[mid], gt.scene_vertices[mid], with_scene=False).sum()
        seen = r.person_mask(gt.vertices[mid], gt.scene_vertices[mid]).sum()
        visible = float(seen / max(whole, 1))
        best = max(best, visible)
        if visible >= cfg.camera.min_visible:
            return cam, visible
    raise SequenceRejected(
        f"camera: none of {cfg.camera.max_tries} draws stands inside the room with at least "
        f"{cfg.camera.min_visible:.0%} of the body visible (best {best:.0%}); "
        "widen camera.distance / camera.azimuth_deg or lower camera.min_visible"
    )


class _SequenceRenderer:
    """The one Renderer of a sequence (scene, body, appearance fixed), made on first use
    and moved to each requested camera; ``close`` releases it."""

    def __init__(self, cfg, build, model, appearance):
        self.cfg, self.build = cfg, build
        self.faces = model.faces.cpu().numpy()
        self.labels = model.part_labels.cpu().numpy()
        self.appearance = appearance
        self.renderer = None

    def __call__(self, camera):
        from mcd.body import PART_NAMES
        from synth.render import Renderer

        if self.renderer is None:
            r = self.cfg.render
            self.renderer = Renderer(camera, self.build.mesh, self.faces, self.labels, PART_NAMES, self.appearance,
                                     backend=r.backend, znear=r.znear, zfar=r.zfar)
        else:
            self.renderer.set_camera(camera)
        return self.renderer

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


@dataclass
class _Occluder:
    """The placed occluder of a sequence. meta: its plan (None: no occluder); target: "body"
    or "contact"; clear_masks: (T) person masks without it (body target)."""

    meta: dict | None
    target: str
    clear_masks: list | None

    def achieved(self, t: int, rf, gt, camera) -> float:
        """Measured fraction of frame t's target hidden by the occluder (0 without one)."""
        from mcd.camera import project_points, world_to_camera_points
        from synth.occlusion import body_occlusion_fraction, points_occlusion_fraction
        from synth.render import LABEL_PLACED_OCCLUDER

        if self.meta is None:
            return 0.0
        if self.target == "body":
            return body_occlusion_fraction(self.clear_masks[t], rf.person_mask)
        pts = world_to_camera_points(gt.vertices[t][gt.body_contact[t]], camera.world_to_camera)
        return points_occlusion_fraction(project_points(pts, camera.K), pts[:, 2], rf.depth_nonperson,
                                         rf.nonperson_labels == LABEL_PLACED_OCCLUDER)


def _place_occluder(cfg: GeneratorConfig, renderer, camera, gt, rng) -> _Occluder:
    """Draw whether this sequence is occluded, the requested fraction, side and colour, and
    place the box on the renderer (``synth.occlusion.plan_occluder``)."""
    import numpy as np

    from mcd.camera import project_points, world_to_camera_points
    from synth.occlusion import plan_occluder

    occ = cfg.occlusion
    occlude = bool(rng.random() < occ.probability)
    requested = float(rng.uniform(*occ.fraction))
    side = occ.sides[int(rng.integers(len(occ.sides)))]
    T = gt.vertices.shape[0]
    if not occlude:
        return _Occluder(None, occ.target, None)
    clear_masks = None
    if occ.target == "body":
        clear_masks = [renderer.person_mask(gt.vertices[t], gt.scene_vertices[t]) for t in range(T)]
        targets = [np.argwhere(m)[:, ::-1].astype(np.float64) for m in clear_masks]
    else:
        targets = [project_points(world_to_camera_points(gt.vertices[t][gt.body_contact[t]], camera.world_to_camera),
                                  camera.K) for t in range(T)]
    if not any(len(x) for x in targets):
        return _Occluder(None, occ.target, None)
    colour = rng.uniform(0.25, 0.75, size=3)
    plan = plan_occluder(camera, targets, gt.vertices, requested, side, rng, colour)
    renderer.set_occluders([plan.box])
    return _Occluder({**plan.to_dict(), "target": occ.target}, occ.target, clear_masks)


def generate_sequence(cfg: GeneratorConfig, plan: SequencePlan, model):
    """Everything of one sequence, in memory (a ``mcd.io.structures.Sequence``).

    Attempt k draws from ``SeedSequence([seed, index, k])``; a rejected attempt
    (:class:`SequenceRejected`) is retried up to ``cfg.max_attempts`` times, and the reasons
    are kept in ``meta["generator"]["rejected"]``. Raises RuntimeError when all fail.
    """
    rejected = []
    for attempt in range(cfg.max_attempts):
        try:
            seq = _attempt_sequence(cfg, plan, model, attempt)
        except SequenceRejected as exc:
            rejected.append(f"attempt {attempt}: {exc}")
            continue
        seq.meta["generator"].update(attempt=attempt, rejected=rejected)
        return seq
    reasons = "\n  ".join(rejected)
    raise RuntimeError(f"sequence {plan.name}: all {cfg.max_attempts} attempts rejected:\n  {reasons}")


def _attempt_sequence(cfg: GeneratorConfig, plan: SequencePlan, model, attempt: int):
    import numpy as np

    from mcd.io.structures import FrameInputs, Sequence
    from synth.detectors import degrade_mask, detect_keypoints, oks_noise_process, person_scale
    from synth.motion import MotionAnchor, make_motion
    from synth.appearance import sample_appearance

    rng = _streams(cfg.seed, plan.index, attempt)
    build = _build_scene(cfg, plan, rng["scene"])
    support = MOTION_SUPPORT[plan.motion]
    shape = _sample_shape(cfg, model, rng["body"])
    anchor = MotionAnchor.from_scene(build, support)
    motion = make_motion(plan.motion, model, anchor, num_frames=cfg.motion.frames, fps=cfg.motion.fps,
                         seed=int(rng["motion"].integers(2**31 - 1)), shape=shape)
    gt = _simulate(build, model, motion, cfg.physics, rng["physics"])
    T = gt.vertices.shape[0]
    if T != cfg.motion.frames:
        raise ValueError(f"simulation returned {T} frames, expected motion.frames = {cfg.motion.frames}")
    for name in ("vertices", "scene_vertices"):
        if not np.isfinite(getattr(gt, name)).all():
            raise ValueError(f"simulation returned non-finite gt.{name} for {plan.name}")
    kp3d = _body_keypoints(model, gt)

    appearance = sample_appearance(rng["appearance"], build.mesh.label_names, cfg.render)
    seq_renderer = _SequenceRenderer(cfg, build, model, appearance)
    try:
        # Seated people are filmed from the front half; a lying person from anywhere.
        facing = None if support == "lying" else build.supports[support].facing
        camera, visible = _choose_camera(cfg, gt, facing, seq_renderer, rng["camera"])

        renderer = seq_renderer(camera)
        occluder = _place_occluder(cfg, renderer, camera, gt, rng["occlusion"])
        frames, fractions, det_meta = [], [], {"swapped": [], "occluded": [], "dropped": []}
        kc = cfg.keypoints
        oks = (oks_noise_process(T, cfg.motion.fps, kc.oks_outliers, kc.oks_correlation_s, rng["oks"])
               if kc.noise_model == "oks" else None)
        if oks is not None:
            det_meta["outliers"] = []
        for t in range(T):
            rf = renderer.render(gt.vertices[t], gt.scene_vertices[t])
            fractions.append(occluder.achieved(t, rf, gt, camera))
            frame_oks = None if oks is None else (oks.unit[t], oks.source[t], person_scale(rf.person_mask))
            det = detect_keypoints(kp3d[t], camera, rf.depth_nonperson, kc, rng["detector"], frame_oks)
            if oks is not None:
                det_meta["outliers"].append(np.flatnonzero(oks.outlier[t]).tolist())
            mask = degrade_mask(rf.person_mask, cfg.mask, rng["detector"])
            frames.append(FrameInputs(rgb=rf.rgb, depth=rf.depth, person_mask=mask,
                                      occluder_mask=rf.occluder_mask, keypoints=det.keypoints))
            det_meta["swapped"].append(det.swapped)
            det_meta["occluded"].append(np.flatnonzero(det.occluded).tolist())
            det_meta["dropped"].append(np.flatnonzero(det.dropped).tolist())
    finally:
        seq_renderer.close()

    gt = dataclasses.replace(gt, occlusion_fraction=np.asarray(fractions, np.float64))
    T_wc = camera.world_to_camera
    eye = -T_wc[:3, :3].T @ T_wc[:3, 3]
    fov = math.degrees(2 * math.atan(0.5 * camera.height / camera.K[1, 1]))
    meta = {
        "generator": {
            "index": plan.index, "furniture": plan.furniture, "motion": plan.motion, "support": support,
            "shape": [float(x) for x in shape], "shape_names": list(model.shape_names),
            "body_model": {"name": model.name, "version": model.version},
            "camera": {"eye": eye.tolist(), "fov_deg": fov, "visible_fraction_mid_frame": visible},
            "appearance": appearance.to_dict(),
            "occlusion": occluder.meta,
            "detector": det_meta,
        }
    }
    return Sequence(name=plan.name, scene=build.mesh, camera=camera, frames=frames, fps=float(cfg.motion.fps),
                    gt=gt, meta=meta)


# ----------------------------------------------------------------------------- preview
def write_preview(seq, path: str | os.PathLike, max_frames: int = 8, columns: int = 4) -> Path:
    """Contact sheet PNG: up to ``max_frames`` evenly spaced frames, each the RGB with the
    person-mask outline (green), occluder outline (blue) and BODY_25 keypoints (red to
    yellow by confidence; missing ones not drawn). Written atomically."""
    import cv2
    import numpy as np

    frames = list(seq.frames)
    if not frames:
        raise ValueError(f"sequence {seq.name!r} has no frames to preview")
    idx = np.unique(np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int))
    tiles = []
    for t in idx:
        f = frames[int(t)]
        img = np.ascontiguousarray(f.rgb[..., ::-1])
        for mask, colour in ((f.person_mask, (0, 255, 0)), (f.occluder_mask, (255, 0, 0))):
            contours, _ = cv2.findContours(np.asarray(mask, np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(img, contours, -1, colour, 1)
        r = max(2, img.shape[0] // 160)
        for x, y, c in np.asarray(f.keypoints):
            if c > 0:
                cv2.circle(img, (int(round(x)), int(round(y))), r, (0, int(255 * c), 255), -1)
        cv2.putText(img, f"{seq.name} t={int(t)}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        tiles.append(img)
    cols = min(columns, len(tiles))
    rows = math.ceil(len(tiles) / cols)
    h, w = tiles[0].shape[:2]
    sheet = np.zeros((rows * h, cols * w, 3), np.uint8)
    for k, tile in enumerate(tiles):
        sheet[(k // cols) * h:(k // cols + 1) * h, (k % cols) * w:(k % cols + 1) * w] = tile
    ok, data = cv2.imencode(".png", sheet)
    if not ok:
        raise RuntimeError(f"PNG encoding of the preview of {seq.name!r} failed")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data.tobytes())
    os.replace(tmp, path)
    return path


# ----------------------------------------------------------------------------- the run
@dataclass
class GenerationReport:
    """Outcome of :func:`generate`. written / skipped: sequence names; frames: frames written;
    seconds: wall time; out_dir: the dataset root; failed: sequence name -> why every attempt
    was rejected (also in ``<out>/failures.json``)."""

    out_dir: Path
    written: list[str]
    skipped: list[str]
    frames: int
    seconds: float
    failed: dict[str, str] = dataclasses.field(default_factory=dict)

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


_MODEL_CACHE: dict = {}


def _model(cfg: GeneratorConfig):
    """The body model of ``cfg.body`` (one per process and setting)."""
    from mcd.body import load_body_model

    b = cfg.body
    if b.model == "smplx":
        kwargs = dict(model_path=b.model_path, gender=b.smplx_gender, num_betas=b.num_betas)
    else:
        kwargs = dict(resolution=b.resolution)
    key = (b.model, *kwargs.values())
    if key not in _MODEL_CACHE:
        _MODEL_CACHE[key] = load_body_model(b.model, **kwargs)
    return _MODEL_CACHE[key]


def _work(args: tuple[GeneratorConfig, SequencePlan, str, bool]) -> tuple[str, int, str | None]:
    """Generate and write one sequence (also the worker entry point).

    Returns (name, frames, None), or (name, 0, reason) when every attempt was rejected: one
    impossible sequence must not stop a long run.
    """
    from mcd.io.dataset import write_sequence

    cfg, plan, out_dir, preview = args
    try:
        seq = generate_sequence(cfg, plan, _model(cfg))
    except RuntimeError as exc:
        return plan.name, 0, str(exc)
    write_sequence(out_dir, seq, overwrite=True)
    if preview:
        write_preview(seq, Path(out_dir) / PREVIEW_DIR / f"{plan.name}.png")
    return plan.name, len(seq.frames), None


def _check_manifest(out_dir: Path, cfg_dict: dict, seed: int) -> None:
    from mcd.io.dataset import DATASET_JSON, read_dataset_manifest

    if not (out_dir / DATASET_JSON).is_file():
        return
    manifest = read_dataset_manifest(out_dir)
    if manifest.generator_config != cfg_dict or manifest.seed != seed:
        raise ValueError(f"{out_dir} holds a dataset generated with another config or seed; "
                         "use a new --out folder (or delete it) instead of resuming")


def generate(
    config: str | GeneratorConfig,
    out_dir: str | os.PathLike,
    seed: int | None = None,
    workers: int = 1,
    preview: bool = False,
    progress: bool = True,
    limit: int | None = None,
) -> GenerationReport:
    """Generate (or resume) a dataset.

    config: a preset name or a GeneratorConfig; seed: overrides ``config.seed``.
    workers: processes generating sequences in parallel. preview: also write
    ``<out>/previews/<name>.png`` contact sheets. limit: generate at most this many of the
    missing sequences (then stop; a later call resumes).
    """
    import time

    from tqdm import tqdm

    from mcd.io.dataset import read_sequence, sequence_complete, write_dataset_manifest

    cfg = preset(config) if isinstance(config, str) else config
    if not isinstance(cfg, GeneratorConfig):
        raise TypeError(f"config: expected a preset name or a GeneratorConfig, got {type(config).__name__}")
    if seed is not None:
        cfg = dataclasses.replace(cfg, seed=seed)
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    plans = plan_sequences(cfg)
    out = Path(out_dir)
    cfg_dict = config_to_dict(cfg)
    _check_manifest(out, cfg_dict, cfg.seed)
    out.mkdir(parents=True, exist_ok=True)
    write_dataset_manifest(out, cfg_dict, cfg.seed)

    t0 = time.perf_counter()
    done = [p for p in plans if sequence_complete(out / p.name)]
    todo = [p for p in plans if p not in done]
    if limit is not None:
        todo = todo[:limit]
    if preview:
        for p in done:
            png = out / PREVIEW_DIR / f"{p.name}.png"
            if not png.is_file():
                write_preview(read_sequence(out / p.name, load_frames="lazy"), png)
    written, frames, failed = [], 0, {}

    def collect(name: str, n: int, reason: str | None) -> None:
        nonlocal frames
        if reason is None:
            written.append(name)
            frames += n
        else:
            failed[name] = reason
            tqdm.write(f"mcd generate: {name} FAILED: {reason}", file=sys.stderr)
        bar.update(1)

    bar = tqdm(total=len(plans), initial=len(done), unit="seq", desc=f"mcd generate {cfg.name}",
               disable=not progress, file=sys.stderr)
    jobs = [(cfg, p, str(out), preview) for p in todo]
    try:
        if workers == 1 or len(jobs) <= 1:
            for result in map(_work, jobs):
                collect(*result)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            # spawn: no GL context or OpenMP state is inherited from the parent; a worker
            # that dies raises BrokenProcessPool here instead of hanging the run.
            with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn")) as pool:
                futures = [pool.submit(_work, job) for job in jobs]
                try:
                    for fut in as_completed(futures):
                        collect(*fut.result())
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    finally:
        bar.close()
    from mcd.io._files import write_json

    write_json(out / "failures.json", dict(sorted(failed.items())))
    return GenerationReport(out, sorted(written), [p.name for p in done], frames, time.perf_counter() - t0,
                            failed=dict(sorted(failed.items())))
