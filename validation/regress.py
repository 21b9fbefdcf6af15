"""``mcd regress``: accuracy regression against committed thresholds (validation/baselines/quick.json).

::

    mcd regress                 # generate quick (cached), fit the methods, evaluate, compare; exit 1 if worse
    mcd regress --update        # rewrite the baseline file from this run (commit it on purpose)
    mcd regress --method my_pkg.module:fit --baseline my_baseline.json   # a plug-in (docs/ci.md)

The baseline file holds, per method and metric, the value of the run it was made from, a tolerance
and a direction::

    {"kind": "mcd-regress-baseline", "format_version": 1, "preset": "quick", "seed": 0,
     "generator_config": {...}, "fit_config": {...}, "package_versions": {...},
     "methods": {"smplifyx": {"pje_mm": {"value": 448.7, "tolerance": 22.4, "direction": "lower"}, ...}}}

A metric fails when it is worse than ``value + tolerance`` (direction "lower"), ``value - tolerance``
("higher") or differs from ``value`` ("equal": frame counts). Tolerances are
``max(REGRESS_REL_TOL x value, floor)`` for every metric, the non-collision score included (relative to
the score itself, not to the collision percentage, whose tiny values would turn float noise across CPUs
into failures), so with the 5 % default a 10 % worsening of any headline metric (PJE, PA-PJE, V2V,
non-collision, region deformation error) fails wherever the value is above the floor.
A method in the baseline that the run lacks fails; a method the baseline lacks is reported as new.
Timings are printed, not checked (shared CI machines vary too much).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from mcd.config import config_from_dict, config_to_dict, load_config_file
from mcd.io import package_versions
from mcd.io._files import read_json, write_json
from mcd.pipeline import FitConfig, resolve_methods
from mcd.tolerances import REGRESS_ABS_TOL_MM, REGRESS_ABS_TOL_PCT, REGRESS_ABS_TOL_RATE, REGRESS_REL_TOL
from validation.evaluate import evaluate

DEFAULT_BASELINE = Path(__file__).resolve().parent / "baselines" / "quick.json"
BASELINE_KIND = "mcd-regress-baseline"
BASELINE_VERSION = 1
DIRECTIONS = ("lower", "higher", "equal")
#: The metrics that a 10 % worsening must fail (issue 8 section 3).
HEADLINE_METRICS = ("pje_mm", "pa_pje_mm", "v2v_mm", "non_collision_pct", "deform_err_region_mm")
#: metric -> (direction, absolute floor of the tolerance); relative part: REGRESS_REL_TOL.
METRIC_RULES: dict[str, tuple[str, float]] = {
    "pje_mm": ("lower", REGRESS_ABS_TOL_MM),
    "v2v_mm": ("lower", REGRESS_ABS_TOL_MM),
    "pa_pje_mm": ("lower", REGRESS_ABS_TOL_MM),
    "pa_v2v_mm": ("lower", REGRESS_ABS_TOL_MM),
    "non_collision_pct": ("higher", REGRESS_ABS_TOL_PCT),
    "deform_err_mm": ("lower", 0.1 * REGRESS_ABS_TOL_MM),
    "deform_err_region_mm": ("lower", REGRESS_ABS_TOL_MM),
    "contact_precision": ("higher", REGRESS_ABS_TOL_RATE),
    "contact_recall": ("higher", REGRESS_ABS_TOL_RATE),
    "contact_precision_supported": ("higher", REGRESS_ABS_TOL_RATE),
    "contact_recall_supported": ("higher", REGRESS_ABS_TOL_RATE),
    "hit_err_mm": ("lower", REGRESS_ABS_TOL_MM),
    "support_height_err_mm": ("lower", REGRESS_ABS_TOL_MM),
    "failed_frames": ("lower", 0.0),
    "frames": ("equal", 0.0),
}
_EXACT = ("failed_frames", "frames")  # counts: no relative part


@dataclass
class Check:
    """One metric of one method. status: "ok", "worse" (beyond the tolerance), "better" (beyond it the
    other way: consider --update), "missing" (the baseline has a value, the run none), "new" (the run has
    a value, the baseline none). expected / allowed are None for a method or metric new to the baseline."""

    method: str
    metric: str
    expected: float | None
    got: float | None
    allowed: float | None
    direction: str
    status: str


@dataclass
class Comparison:
    """All checks of a run against a baseline; ``passed`` when none is "worse" or "missing"."""

    checks: list[Check]

    @property
    def failures(self) -> list[Check]:
        return [c for c in self.checks if c.status in ("worse", "missing")]

    @property
    def passed(self) -> bool:
        return not self.failures


@dataclass
class RegressOutcome:
    """What :func:`run_regress` did: the evaluate report, the comparison (None with --update), the
    baseline path, the per-sequence fit failures and the exit status (0 pass, 1 regression)."""

    report: dict
    comparison: Comparison | None
    baseline_path: Path
    failures: list[dict]
    status: int


# ----------------------------------------------------------------------------- thresholds
def tolerance_for(metric: str, value: float, rel_tol: float = REGRESS_REL_TOL) -> float:
    """The allowed worsening of ``metric`` at ``value`` (see the module docstring)."""
    if metric not in METRIC_RULES:
        raise ValueError(f"metric: expected one of {sorted(METRIC_RULES)}, got {metric!r}")
    if not rel_tol >= 0:
        raise ValueError(f"rel_tol: expected >= 0, got {rel_tol}")
    direction, floor = METRIC_RULES[metric]
    if metric in _EXACT:
        return 0.0
    return max(rel_tol * abs(value), floor)


def _finite(value) -> float | None:
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def baseline_from_report(report: dict, rel_tol: float = REGRESS_REL_TOL, meta: dict | None = None) -> dict:
    """A baseline file's content from an evaluate report (every METRIC_RULES metric with a value)."""
    if not isinstance(report, dict) or not isinstance(report.get("methods"), dict):
        raise ValueError("report: expected the evaluate report {'methods': {NAME: {...}}}")
    methods = {}
    for name, row in sorted(report["methods"].items()):
        entries = {}
        for metric, (direction, _) in METRIC_RULES.items():
            value = _finite(row.get(metric))
            entries[metric] = None if value is None else {
                "value": value, "tolerance": tolerance_for(metric, value, rel_tol), "direction": direction}
        methods[name] = entries
    return {"kind": BASELINE_KIND, "format_version": BASELINE_VERSION, "rel_tol": rel_tol, **(meta or {}),
            "methods": methods}


def check_baseline(baseline: dict, source: str = "baseline") -> dict:
    """Validate a baseline's layout; raise ValueError naming the bad entry."""
    if not isinstance(baseline, dict) or baseline.get("kind") != BASELINE_KIND:
        raise ValueError(f"{source}: expected a dict with kind {BASELINE_KIND!r}, got "
                         f"{baseline.get('kind') if isinstance(baseline, dict) else type(baseline).__name__!r}")
    if baseline.get("format_version") != BASELINE_VERSION:
        raise ValueError(f"{source}: expected format_version {BASELINE_VERSION}, "
                         f"got {baseline.get('format_version')!r}")
    methods = baseline.get("methods")
    if not isinstance(methods, dict):
        raise ValueError(f"{source}: 'methods': expected a mapping of method -> metrics")
    for m, entries in methods.items():
        if not isinstance(entries, dict):
            raise ValueError(f"{source}: methods.{m}: expected a mapping of metric -> entry")
        for metric, e in entries.items():
            if e is None:
                continue
            where = f"{source}: methods.{m}.{metric}"
            if not isinstance(e, dict) or set(e) != {"value", "tolerance", "direction"}:
                raise ValueError(f"{where}: expected {{value, tolerance, direction}} or null, got {e!r}")
            if e["direction"] not in DIRECTIONS:
                raise ValueError(f"{where}.direction: expected one of {DIRECTIONS}, got {e['direction']!r}")
            if _finite(e["value"]) is None or _finite(e["tolerance"]) is None or e["tolerance"] < 0:
                raise ValueError(f"{where}: expected a finite value and a tolerance >= 0, got {e!r}")
    return baseline


def _allowed(entry: dict) -> float:
    v, tol = entry["value"], entry["tolerance"]
    return v + tol if entry["direction"] == "lower" else v - tol if entry["direction"] == "higher" else v


def compare(report: dict, baseline: dict) -> Comparison:
    """Check every baseline entry against the report (methods and metrics in the baseline's order, then
    methods new to it)."""
    check_baseline(baseline)
    got_methods = report.get("methods", {})
    checks = []
    for method, entries in baseline["methods"].items():
        row = got_methods.get(method)
        for metric, entry in entries.items():
            got = None if row is None else _finite(row.get(metric))
            if entry is None:
                if got is not None:
                    direction = METRIC_RULES.get(metric, ("lower",))[0]
                    checks.append(Check(method, metric, None, got, None, direction, "new"))
                continue
            d, v, tol = entry["direction"], entry["value"], entry["tolerance"]
            allowed = _allowed(entry)
            if got is None:
                status = "missing"
            elif d == "equal":
                status = "ok" if abs(got - v) <= tol else "worse"
            else:
                delta = got - v if d == "lower" else v - got  # > 0: worse
                status = "worse" if delta > tol else "better" if delta < -tol else "ok"
            checks.append(Check(method, metric, v, got, allowed, d, status))
    for method in got_methods:
        if method not in baseline["methods"]:
            checks.append(Check(method, "(all)", None, None, None, "-", "new"))
    return Comparison(checks)


def format_diff(comparison: Comparison, only: tuple[str, ...] | None = None) -> str:
    """A readable table of the checks (``only``: the statuses to list; None = all)."""
    rows = [c for c in comparison.checks if only is None or c.status in only]

    def num(v):
        return "-" if v is None else f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"

    bound = {"equal": "== ", "lower": "<= ", "higher": ">= "}
    head = ("method", "metric", "expected", "got", "allowed", "status")
    table = [head] + [(c.method, c.metric, num(c.expected), num(c.got),
                       "-" if c.allowed is None else bound[c.direction] + num(c.allowed),
                       c.status.upper() if c.status in ("worse", "missing") else c.status) for c in rows]
    widths = [max(len(r[i]) for r in table) for i in range(len(head))]
    lines = ["  ".join(cell.ljust(w) if i < 2 else cell.rjust(w) for i, (cell, w) in enumerate(zip(r, widths)))
             for r in table]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


# ----------------------------------------------------------------------------- the run
def default_cache_dir() -> Path:
    """``$MCD_CACHE_DIR`` (``~`` expanded: CI systems pass it unexpanded) or ``~/.cache/mocapdeform``,
    plus ``regress``."""
    return Path(os.environ.get("MCD_CACHE_DIR", Path.home() / ".cache" / "mocapdeform")).expanduser() / "regress"


def cached_dataset(preset: str, seed: int, cache_dir: Path, progress: bool = True) -> tuple[Path, dict]:
    """Generate ``preset`` once into a cache folder named by its config's hash; return (folder, config)."""
    from synth.config import load_config
    from synth.generate import generate

    cfg = load_config(preset, seed=seed)
    cfg_dict = config_to_dict(cfg)
    digest = hashlib.sha1(json.dumps(cfg_dict, sort_keys=True).encode()).hexdigest()[:10]
    out = Path(cache_dir) / f"{preset}-{digest}"
    generate(cfg, out, progress=progress)
    return out, cfg_dict


def load_baseline(path: Path) -> dict:
    """Read and validate a baseline file."""
    return check_baseline(read_json(path), str(path))


def _fit_config(config: Path | None) -> FitConfig:
    return config_from_dict(FitConfig, load_config_file(config) if config else {})


def run_regress(baseline_path: str | Path = DEFAULT_BASELINE, update: bool = False, data: str | Path | None = None,
                methods: list[str] | None = None, config: str | Path | None = None,
                cache_dir: str | Path | None = None, out: str | Path | None = None,
                rel_tol: float = REGRESS_REL_TOL, progress: bool = True) -> RegressOutcome:
    """Fit, evaluate and compare with (or, ``update``, rewrite) the baseline file.

    data: a dataset folder instead of the cached ``quick`` preset (the preset's seed is the
    baseline's, 0 for a new file). methods: built-in or plug-in names (``mcd.pipeline.resolve_methods``),
    default every built-in method. config: FitConfig
    overrides file. out: keep the results there (default: a temporary folder, removed after).
    """
    from validation.fit import fit_dataset

    baseline_path = Path(baseline_path)
    baseline = None if update else load_baseline(baseline_path)
    seed = int(baseline.get("seed") or 0) if baseline else 0
    cfg = _fit_config(config)
    method_list = resolve_methods(methods)
    cache = Path(cache_dir) if cache_dir else default_cache_dir()
    generator_cfg = None
    if data is None:
        data_dir, generator_cfg = cached_dataset("quick", seed, cache, progress)
    else:
        data_dir = Path(data)
    if baseline is not None:
        for name, now, ref in (("FitConfig", None if config else config_to_dict(cfg), baseline.get("fit_config")),
                               ("generator config", generator_cfg, baseline.get("generator_config"))):
            if now is not None and ref is not None and now != ref:
                print(f"[mcd regress] note: the {name} differs from the one the baseline was made with",
                      file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="mcd-regress-") as tmp:
        root = Path(out) if out else Path(tmp)
        if out and any(root.glob("*/*/result.json")):
            raise ValueError(f"{root}: holds results already; give an empty or new --out")
        failures, roots = [], []
        for method in method_list:
            print(f"[mcd regress] fitting {method}", file=sys.stderr, flush=True)
            failed = fit_dataset(data_dir, method, root / method, cfg, progress=progress)
            failures += [{"method": method, **f} for f in failed]
            roots.append(root / method)
        report = evaluate(data_dir, roots, allow_partial=True)  # a failed fit fails the frames check
    for f in failures:
        print(f"[mcd regress] {f['method']} failed on {f['sequence']}: {f['error']}", file=sys.stderr)
    if update:
        meta = {"preset": "quick" if data is None else None, "data": None if data is None else str(data),
                "seed": seed, "generator_config": generator_cfg, "fit_config": config_to_dict(cfg),
                "package_versions": package_versions()}
        baseline_path.parent.mkdir(parents=True, exist_ok=True)
        write_json(baseline_path, baseline_from_report(report, rel_tol, meta))
        return RegressOutcome(report, None, baseline_path, failures, 1 if failures else 0)
    comparison = compare(report, baseline)
    return RegressOutcome(report, comparison, baseline_path, failures, 0 if comparison.passed else 1)
