"""``mcd fit``: run a method on a dataset, a sequence folder or a PROX-style recording."""
from __future__ import annotations

import sys
import traceback
from collections import Counter
from pathlib import Path

from tqdm import tqdm

from mcd.config import config_to_dict
from mcd.io import Sequence, list_results, package_versions, results_complete, write_results
from mcd.io.results import degraded_reasons
from mcd.io._files import read_json, write_json
from mcd.io.prox import ProxRecordingConfig, is_prox_recording, read_prox_recording
from mcd.pipeline import FitConfig, fit_sequence, resolve_method


def iter_sequence_dirs(data: Path) -> list[Path]:
    """The sequence folders (or the one PROX recording) under ``data``."""
    from mcd.io import read_dataset

    if not data.exists():
        raise ValueError(f"{data}: no such file or directory (expected a dataset folder, a sequence folder "
                         "or a PROX-style recording)")
    if is_prox_recording(data) or (data / "sequence.json").is_file():
        return [data]
    return read_dataset(data)


def load_sequence(path: Path, prox: ProxRecordingConfig | None = None) -> Sequence:
    """A sequence folder, or a PROX-style recording read as ``prox`` says (default: PROX's conventions)."""
    from mcd.io import read_sequence

    if is_prox_recording(path):
        return read_prox_recording(path, prox)
    return read_sequence(path, load_frames="lazy")


def reader_config_of(results_roots: list[Path]) -> ProxRecordingConfig | None:
    """How the fits in ``results_roots`` read their PROX recording (their run.json's ``prox_reader``),
    so that scoring or viewing them reads the same inputs; None when none was a PROX fit. Results
    folders that read it differently are a ValueError."""
    from mcd.config import config_from_dict

    found = {}
    for root in results_roots:
        run = Path(root) / "run.json"
        if run.is_file() and "prox_reader" in (data := read_json(run)):
            found[str(root)] = data["prox_reader"]
    if len({repr(v) for v in found.values()}) > 1:
        raise ValueError(f"results folders read the PROX recording differently ({', '.join(found)}): score them "
                         "separately")
    return config_from_dict(ProxRecordingConfig, next(iter(found.values()))) if found else None


class StrictRefusal(RuntimeError):
    """``--strict``: the run finished, but most of its frames failed or fell back (exit code 3)."""


#: A run whose share of degraded frames exceeds this gets a warning (an error with ``strict``).
DEGRADED_SHARE_WARN = 0.5


def _degraded_summary(counts: Counter, degraded: int, frames: int, method: str) -> str:
    reasons = ", ".join(f"{reason} {n}" for reason, n in counts.most_common())
    return (f"{method}: {degraded} of {frames} frames failed or fell back ({reasons}); see diagnostics.json "
            "of each sequence")


def _check_resumable(out: Path, run: dict) -> None:
    """Raise ValueError unless ``out`` is new, or was written by the same run (its run.json)."""
    previous = out / "run.json"
    if previous.is_file():
        old = read_json(previous)
        changed = [k for k in run if old.get(k) != run[k]]
        if changed:
            raise ValueError(f"{out}: holds results of another run ({', '.join(changed)} differ: "
                             f"method {old.get('method')!r} there, {run['method']!r} now); use another --out "
                             "or remove the folder")
    elif out.is_dir() and list_results(out):
        found = list_results(out)
        methods = sorted({read_json(d / "result.json").get("method") for d in found}, key=str)
        raise ValueError(f"{out}: holds results of {len(found)} sequence(s) (method {', '.join(map(str, methods))}) "
                         "but no run.json, so the run that wrote them is unknown; use another --out or remove them")


def fit_dataset(data: Path, method: str, out: Path, cfg: FitConfig, progress: bool = True,
                strict: bool = False, prox: ProxRecordingConfig | None = None) -> list[dict]:
    """Fit every sequence not already done; a failing sequence is recorded and skipped.

    Resuming needs the same method, config and seed as the run that wrote ``out`` (its run.json),
    and results fitted on the same data (their data fingerprint); anything else raises ValueError
    instead of mixing results of two runs in one folder. Nothing is written before the data is found.
    When more than DEGRADED_SHARE_WARN of the frames fitted now failed or fell back (flags of
    ``mcd.io.results.DEGRADED_FLAGS``) a warning with the counts per reason goes to stderr; with
    ``strict`` that is a StrictRefusal (the results are written all the same). prox: how a PROX-style
    recording is read (recorded in run.json; a resume must read it alike). method: a built-in method or a
    plug-in (``mcd.pipeline.resolve_method``), loaded before anything is written.
    """
    resolve_method(method)
    run = {"method": method, "config": config_to_dict(cfg), "seed": cfg.seed}
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: --out is a file; expected a results folder (new, or written by mcd fit)")
    dirs = iter_sequence_dirs(data)
    if any(is_prox_recording(d) for d in dirs):
        run["prox_reader"] = config_to_dict(prox if prox is not None else ProxRecordingConfig())
    elif prox is not None and prox != ProxRecordingConfig():
        raise ValueError(f"{data}: PROX reader options were given, but this is not a PROX-style recording")
    _check_resumable(out, run)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "run.json", {**run, "package_versions": package_versions(), "data": str(data)})
    failures = []
    reasons: Counter = Counter()
    frames = degraded = 0
    for seq_dir in tqdm(dirs, desc=f"mcd fit {method}", disable=not progress, file=sys.stderr):
        try:
            seq = load_sequence(seq_dir, prox)
            # Under the sequence's own name, which is where its results are written.
            done = out / seq.name
            if results_complete(done):
                fingerprint = read_json(done / "result.json").get("data_fingerprint")
                if fingerprint not in (None, seq.fingerprint()):
                    raise ValueError(f"{done}: fitted on other data than {seq_dir} (data fingerprint differs); "
                                     "use another --out or remove it")
                continue
            result = fit_sequence(seq, method, cfg)
            write_results(out, result, overwrite=True)
            for d in result.diagnostics:
                bad = degraded_reasons(d["flags"])
                frames, degraded = frames + 1, degraded + bool(bad)
                reasons.update(f.split(":")[0] for f in bad)
        except Exception as exc:  # noqa: BLE001 - one bad sequence must not stop the run
            failures.append({"sequence": seq_dir.name, "error": f"{type(exc).__name__}: {exc}",
                             "traceback": traceback.format_exc(limit=8)})
            print(f"[mcd fit] {seq_dir.name}: FAILED ({type(exc).__name__}: {exc})", file=sys.stderr)
    write_json(out / "failures.json", failures)
    if frames and degraded > DEGRADED_SHARE_WARN * frames:
        message = _degraded_summary(reasons, degraded, frames, method)
        if strict:
            raise StrictRefusal(message)
        print(f"[mcd fit] warning: {message}", file=sys.stderr)
    return failures
