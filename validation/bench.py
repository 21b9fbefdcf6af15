"""``mcd bench``: generate (or take) a dataset, run the methods, evaluate, write the report.

::

    mcd bench --preset quick --out out/bench                 # all registered methods
    mcd bench --data DIR --methods smplifyx mcd_full --out out/bench
    mcd bench --methods smplifyx my_pkg.module:fit --out out/bench   # a plug-in beside a built-in (docs/methods.md)
    mcd bench --preset standard --config bench.yaml --seed 3 --out out/std

``--config`` is a YAML/JSON file with up to two sections, each optional::

    generator: {sequences: 4, render: {width: 640}}      # overrides of the synth preset
    fit: {stage1: {rho_px: 80}}                          # overrides of mcd.pipeline.FitConfig

``--seed`` sets both the generator's and the methods' seed. The output folder holds::

    DIR/data/                  the generated dataset (absent with --data); resumed when rerun
    DIR/results/<method>/      mcd fit results per method
    DIR/metrics.json           the mcd evaluate report
    DIR/run.json               resolved generator and fit configs, seed, methods, package versions, failures
    DIR/report.md + *.png      the report (validation.report)
    DIR/view.rrd               Rerun recording of the figures' sequence (mcd view, docs/viewing.md)

A rerun in the same folder reuses complete results only when the method's fit config is the same.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

from mcd.config import DictConfig, config_from_dict, config_to_dict, load_config_file
from mcd.io import package_versions
from mcd.io._files import write_json
from mcd.pipeline import FitConfig, resolve_methods
from validation.evaluate import evaluate
from validation.fit import fit_dataset, iter_sequence_dirs, load_sequence
from validation.report import choose_frame, load_method_results, write_report

CONFIG_SECTIONS = ("generator", "fit")


@dataclass(frozen=True)
class BenchConfig(DictConfig):
    """A resolved benchmark: generator overrides (a dict for ``synth.config.load_config``), the
    methods' FitConfig and the seed override of both (None: each config's own)."""

    generator: dict
    fit: FitConfig
    seed: int | None = None


@dataclass
class BenchRun:
    """Outcome of :func:`run_bench`: the evaluate report, the written files and per-sequence failures
    [{method, sequence, error}]."""

    metrics: dict
    metrics_path: Path
    report_path: Path
    run_path: Path
    failures: list[dict]


def log(message: str) -> None:
    """Progress line on stderr (stdout stays for the tables)."""
    print(f"[mcd bench] {message}", file=sys.stderr, flush=True)


def load_bench_config(path: str | Path | None, seed: int | None = None) -> BenchConfig:
    """Read a bench config file ({generator: {...}, fit: {...}}); ``seed`` overrides both seeds."""
    data = load_config_file(path) if path is not None else {}
    unknown = sorted(set(data) - set(CONFIG_SECTIONS))
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {unknown}; expected any of {list(CONFIG_SECTIONS)} "
                         "(generator: synth preset overrides, fit: FitConfig overrides)")
    gen = dict(data.get("generator") or {})
    fit = dict(data.get("fit") or {})
    for name, section in (("generator", gen), ("fit", fit)):
        if not isinstance(section, dict):
            raise ValueError(f"{path}: section {name!r}: expected a mapping, got {type(section).__name__}")
    if seed is not None:
        fit["seed"] = seed
    return BenchConfig(generator=gen, fit=config_from_dict(FitConfig, fit), seed=seed)


def generate_data(preset: str, overrides: dict, out: Path, seed: int | None = None,
                  progress: bool = True, limit: int | None = None) -> tuple[Path, dict]:
    """Generate (or resume) ``preset`` with ``overrides`` (and ``seed``) into ``out``, its first ``limit``
    sequences only when given; return (out, resolved config dict)."""
    from synth.config import load_config
    from synth.generate import generate

    cfg = load_config(preset, overrides or None, seed=seed)
    report = generate(cfg, out, progress=progress, limit=limit)
    log(f"data: {len(report.written)} sequence(s) generated, {len(report.skipped)} reused in {out}")
    return out, config_to_dict(cfg)


def fit_methods(data: Path, methods: list[str], results_root: Path, cfg: FitConfig,
                progress: bool = True) -> tuple[dict[str, Path], list[dict]]:
    """Fit each method on the dataset; return ({method: results folder}, failures)."""
    roots, failures = {}, []
    for i, method in enumerate(methods, 1):
        out = results_root / method
        log(f"method {i}/{len(methods)}: {method}")
        tic = time.perf_counter()
        failed = fit_dataset(data, method, out, cfg, progress=progress)
        failures += [{"method": method, "sequence": f["sequence"], "error": f["error"]} for f in failed]
        note = f", {len(failed)} sequence(s) failed" if failed else ""
        log(f"  {method}: {time.perf_counter() - tic:.1f} s{note}")
        roots[method] = out
    return roots, failures


def run_bench(out: str | Path, preset: str | None = "quick", config: str | Path | None = None,
              seed: int | None = None, data: str | Path | None = None, methods: list[str] | None = None,
              progress: bool = True) -> BenchRun:
    """Run the benchmark (module docstring) and return what it wrote.

    preset: generator preset, used when ``data`` is None. config: bench config file. seed: both seeds.
    data: an existing dataset folder instead of generating one. methods: built-in or plug-in names
    (``mcd.pipeline.resolve_methods``), default every built-in method.
    """
    out = Path(out)
    bench_cfg = load_bench_config(config, seed)
    method_list = resolve_methods(methods)
    out.mkdir(parents=True, exist_ok=True)
    generator_cfg = None
    if data is None:
        if preset is None:
            raise ValueError("run_bench: expected a preset or a data folder, got neither")
        data_dir, generator_cfg = generate_data(preset, bench_cfg.generator, out / "data", bench_cfg.seed, progress)
    else:
        data_dir = Path(data)
        if bench_cfg.generator:
            raise ValueError("--data given: the config's 'generator' section would be ignored; drop one of them")
    run_info = {"preset": preset if data is None else None, "data": str(data_dir), "seed": bench_cfg.fit.seed,
                "methods": method_list, "generator_config": generator_cfg, "fit_config": config_to_dict(bench_cfg.fit),
                "package_versions": package_versions(), "command": sys.argv}
    run_path = write_json(out / "run.json", {**run_info, "status": "running"})
    roots, failures = fit_methods(data_dir, method_list, out / "results", bench_cfg.fit, progress)
    log("evaluating")
    metrics = evaluate(data_dir, list(roots.values()), allow_partial=True)  # failed fits are recorded above
    metrics_path = write_json(out / "metrics.json", metrics)
    write_json(run_path, {**run_info, "status": "done", "failures": failures})
    log("writing the report")
    sequences = [load_sequence(d) for d in iter_sequence_dirs(data_dir)]
    results = load_method_results(roots, sequences)
    with_gt = [s for s in sequences if s.gt is not None]
    view_path = None
    if with_gt:
        # Imported here: every mcd command imports this module, and the Rerun SDK takes about a second.
        from validation.view import write_recording

        seq = with_gt[choose_frame(with_gt).sequence]  # the sequence of the report's figures
        log(f"writing the 3D view of {seq.name}")
        view_path = write_recording([seq], {seq.name: {m: r[seq.name] for m, r in results.items() if seq.name in r}},
                                    out / "view.rrd").path
    files = write_report(out, metrics, sequences, results,
                         {"preset": run_info["preset"], "seed": run_info["seed"], "data": run_info["data"],
                          "run_file": run_path.name, "failures": failures,
                          "view_file": view_path.name if view_path else None})
    return BenchRun(metrics=metrics, metrics_path=metrics_path, report_path=files.markdown, run_path=run_path,
                    failures=failures)
