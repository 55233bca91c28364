"""Mapping benchmark (issue 4): RAVEL against an hloc-style baseline on the same features.

    .venv/bin/python -m benchmarks.bench_mapping [--world-scene home-0 --scale 0.5 --width 320 --height 240]
        [--preset fast] [--sacre-coeur PATH | --sacre-coeur none] [--out reports/bench] [--work data/bench/mapping]

For every dataset (a simulated benchmark world, and the real ``sacre_coeur`` photos when present) the
benchmark builds two maps in fresh run directories that share ONE feature cache:

* ``ravel``: the given preset (calibrated radius retrieval, verification, MSF + strong loops);
* ``baseline``: ``<preset>+hloc`` (top-20 retrieval, every candidate pair verified with the same
  matcher and RANSAC, no spanning forest; like every preset it keeps the calibration stage, whose tau
  thresholds its edges).

The local features are extracted once, by a separate ``build --until features`` into the cache, before
either method runs; both then find them in the cache. The extraction is reported on its own and counted
ONCE IN EACH total (as if each method had extracted them itself), so the totals compare what a user
running either method alone would wait, while neither method's memory includes the extractor.

Each build runs in a child process (``python -m pipeline build``) so its peak memory can be measured:
the peak of the summed RSS of the process tree (psutil, sampled every 0.2 s) and the largest single
process RSS (``os.wait4`` rusage, which covers the reaped Dask workers too). Per-stage wall times come
from ``RUN/run.json``; pair counts from ``candidates.parquet``, ``calibration_samples.parquet`` and
``verified.parquet`` (its metadata says how many pairs were matched and how many came from the
calibration's cache); edge counts from ``edges.parquet``. On the simulated world, image- and
node-level precision / recall / F1 come from :func:`pipeline.evaluate.main` when it is importable.

Writes ``OUT/mapping.json`` (every number) and ``OUT/mapping.md`` (tables, the command, git commit,
machine, load average, wall time, and one sentence per target). The targets of the issue are judged
on ratios against the baseline of the same invocation, never on absolute times:

* at most 8 verified pairs per image (rows of verified.parquet / images with status ok);
* RAVEL total build time at most 1/3 of the baseline's ...
* ... at equal or better image-level edge F1.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import os
import platform
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

__all__ = [
    "DEFAULT_SACRE_COEUR",
    "STAGE_ORDER",
    "TARGET_PAIRS_PER_IMAGE",
    "TARGET_TIME_RATIO",
    "build_measured",
    "collect_run",
    "compare",
    "machine_info",
    "main",
    "render_markdown",
]

log = logging.getLogger(__name__)

DEFAULT_SACRE_COEUR = ROOT.parent / "shared" / "data" / "sacre_coeur"
STAGE_ORDER = ["ingest", "features", "describe", "calibrate", "retrieve", "verify", "prune", "export"]
CORE_STAGES = ["calibrate", "retrieve", "verify"]  # the stages where the two methods differ in work
TARGET_PAIRS_PER_IMAGE = 8.0
TARGET_TIME_RATIO = 1.0 / 3.0
SAMPLE_INTERVAL_S = 0.2


# ----------------------------------------------------------------------------------------- machine


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=20, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def machine_info() -> dict[str, Any]:
    """The report's machine facts (nproc, RAM, CPU model, platform) plus Python, threads and affinity."""
    from pipeline.report import machine_info as base_info

    base = base_info()
    info: dict[str, Any] = {
        "nproc": base["nproc"],
        "platform": base["platform"],
        "ram_gib": base["ram_gib"],
        "cpu_model": base["cpu"],
        "python": platform.python_version(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS", ""),
    }
    try:
        info["cpus_usable"] = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        info["cpus_usable"] = None
    return info


# --------------------------------------------------------------------------------- measured builds


def _tree_rss(proc: Any) -> int:
    """Summed RSS (bytes) of ``proc`` and all its descendants; 0 once it is gone."""
    import psutil

    total = 0
    try:
        members = [proc, *proc.children(recursive=True)]
    except psutil.Error:
        return 0
    for p in members:
        try:
            total += p.memory_info().rss
        except psutil.Error:
            continue
    return total


def build_measured(
    source: Path,
    run_dir: Path,
    preset: str,
    feature_cache: Path,
    log_path: Path,
    sets: list[str] | None = None,
    until: str | None = None,
) -> dict[str, Any]:
    """Run ``python -m pipeline build`` (up to stage ``until``) in a child process; time, exit code, peak memory.

    Returns ``{"returncode", "process_wall_s", "peak_tree_rss_mib", "max_process_rss_mib", "log"}``.
    ``peak_tree_rss_mib``: peak over time of the summed RSS of the build and its Dask workers (sampled);
    ``max_process_rss_mib``: the largest RSS any single process of the tree reached (kernel rusage).
    """
    import psutil

    cmd = [sys.executable, "-m", "pipeline", "build", str(source)]
    cmd += ["--out", str(run_dir), "--preset", preset, "--feature-cache", str(feature_cache)]
    if until:
        cmd += ["--until", until]
    for s in sets or []:
        cmd += ["--set", s]
    env = dict(os.environ, PIPELINE_NO_PROGRESS="1")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    peak = 0
    load_before = [round(x, 2) for x in os.getloadavg()]
    with open(log_path, "w") as out:
        t0 = time.perf_counter()
        child = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, env=env)
        stop = threading.Event()

        def sample() -> None:
            nonlocal peak
            try:
                proc = psutil.Process(child.pid)
            except psutil.Error:
                return
            while not stop.is_set():
                peak = max(peak, _tree_rss(proc))
                stop.wait(SAMPLE_INTERVAL_S)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        _, status, usage = os.wait4(child.pid, 0)
        wall = time.perf_counter() - t0
        stop.set()
        sampler.join()
        child.returncode = os.waitstatus_to_exitcode(status)
    return {
        "command": " ".join(_rel(c) for c in cmd[1:]),
        "returncode": child.returncode,
        "load_average_before": load_before,
        "process_wall_s": round(wall, 3),
        "peak_tree_rss_mib": round(peak / 2**20, 1),
        "max_process_rss_mib": round(usage.ru_maxrss / 1024, 1),  # ru_maxrss is in KiB on Linux
        "log": _rel(log_path),
    }


def _rel(p: str | Path) -> str:
    """``p`` relative to the repository root when it lies inside it (reports carry no machine paths)."""
    s = str(p)
    try:
        resolved = Path(s).resolve()
    except OSError:
        return s
    if resolved.is_relative_to(ROOT):
        return str(resolved.relative_to(ROOT))
    if resolved.is_relative_to(ROOT.parent):  # a sibling folder such as ../shared/data
        return os.path.relpath(resolved, ROOT)
    return s


# ------------------------------------------------------------------------------------ run contents


def collect_run(run_dir: Path) -> dict[str, Any]:
    """Stage times and pair / edge counts of one finished run directory."""
    import pyarrow.parquet as pq

    from pipeline.artifacts import RunLayout, read_json, read_meta, read_table

    run = RunLayout(run_dir)
    info = read_json(run.run_json)
    stages = {name: float(v["wall_time_s"]) for name, v in info.get("stages", {}).items()}
    images = read_table(run.images, "images", columns=["status"]).column("status").to_pylist()
    n_ok = sum(1 for s in images if s == "ok")
    out: dict[str, Any] = {
        "preset": info.get("preset"),
        "build_hash": info.get("build_hash"),
        "stages_s": {k: stages[k] for k in STAGE_ORDER if k in stages},
        "images_total": len(images),
        "images_ok": n_ok,
    }
    out["candidates"] = pq.read_metadata(run.candidates).num_rows if run.candidates.is_file() else None
    cal_pairs = pq.read_metadata(run.calibration_samples).num_rows if run.calibration_samples.is_file() else 0
    out["calibration_pairs"] = cal_pairs
    if run.calibration.is_file():
        cal = read_json(run.calibration)
        keys = ("tau", "d_vpr", "fallback_used", "fallback_reason", "cluster_sizes", "centroids", "anchors")
        out["calibration"] = {k: cal.get(k) for k in keys}
    if run.verified.is_file():
        meta = read_meta(run.verified)
        extra = meta.get("extra", {})
        verified = read_table(run.verified, "verified", columns=["inliers"]).column("inliers").to_numpy()
        out["verified_pairs"] = len(verified)
        out["verified_with_model"] = int((verified > 0).sum())
        out["verify_computed_pairs"] = extra.get("computed_pairs")
        out["verify_reused_pairs"] = extra.get("reused_pairs")
        out["verify_pairs_per_s"] = extra.get("pairs_per_s")
        matched = cal_pairs + int(extra.get("computed_pairs") or 0)
        out["matched_pairs_total"] = matched  # calibration anchor pairs + pairs verification had to match
        out["verified_pairs_per_image"] = round(len(verified) / n_ok, 3) if n_ok else None
        out["matched_pairs_per_image"] = round(matched / n_ok, 3) if n_ok else None
    if run.edges.is_file():
        kinds = read_table(run.edges, "edges", columns=["kind"]).column("kind").to_pylist()
        out["edges"] = len(kinds)
        out["edges_by_kind"] = {k: kinds.count(k) for k in sorted(set(kinds))}
    if run.graph_stats.is_file():
        gs = read_json(run.graph_stats)
        gs.pop("_meta", None)
        keys = ("components", "largest_component", "mean_degree", "avg_shortest_path", "diameter")
        out["graph"] = {k: gs.get(k) for k in keys if k in gs}
    return out


def _evaluate(run_dir: Path, dataset: Path) -> dict[str, Any] | None:
    """Image- and node-level metrics from pipeline.evaluate (None when it is not importable)."""
    try:
        from pipeline import evaluate
    except ImportError as exc:  # the evaluation stage is optional for this benchmark
        log.warning("pipeline.evaluate is not importable (%s); edge F1 is not reported", exc)
        return None
    from pipeline.artifacts import DatasetLayout, RunLayout, read_json
    from pipeline.config import EvaluateConfig

    cfg = EvaluateConfig()
    path = evaluate.main(cfg, RunLayout(run_dir), DatasetLayout(dataset))
    data = read_json(path)
    keys = ("tp", "fp", "fn", "precision", "recall", "f1", "accuracy")
    return {
        "true_edge_rule": cfg.true_edge,
        **{level: {k: data[level].get(k) for k in keys} for level in ("image", "node")},
    }


# ----------------------------------------------------------------------------------- comparison


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return round(a / b, 4)


def _totals(run: dict[str, Any], feature_s: float) -> dict[str, float]:
    st = run["stages_s"]
    core = sum(st.get(k, 0.0) for k in CORE_STAGES)
    excl = sum(v for k, v in st.items() if k != "features")
    return {
        "core_s": round(core, 3),
        "total_excl_features_s": round(excl, 3),
        "total_s": round(excl + feature_s, 3),
    }


def compare(ravel: dict[str, Any], base: dict[str, Any], feature_s: float) -> dict[str, Any]:
    """Ratios RAVEL / baseline and the verdict on each target of the issue.

    ``ravel`` / ``base``: :func:`collect_run` dicts augmented with ``process`` (from
    :func:`build_measured`) and optionally ``evaluation``. ``feature_s``: the one shared feature
    extraction (s), added to both totals.
    """
    feature_s = float(feature_s)
    tr, tb = _totals(ravel, feature_s), _totals(base, feature_s)
    # The hloc preset keeps the calibration stage (its tau thresholds the edges); an hloc pipeline with
    # a fixed inlier threshold would skip it, so the ratio against that cheaper baseline is reported too.
    tb["total_without_calibration_s"] = round(tb["total_s"] - base["stages_s"].get("calibrate", 0.0), 3)
    ravel["totals"], base["totals"] = tr, tb
    ratios = {
        "core_time": _ratio(tr["core_s"], tb["core_s"]),
        "total_time_excl_features": _ratio(tr["total_excl_features_s"], tb["total_excl_features_s"]),
        "total_time": _ratio(tr["total_s"], tb["total_s"]),
        "verify_time": _ratio(ravel["stages_s"].get("verify"), base["stages_s"].get("verify")),
        "total_time_vs_uncalibrated_baseline": _ratio(tr["total_s"], tb["total_without_calibration_s"]),
        "process_wall": _ratio(ravel["process"]["process_wall_s"], base["process"]["process_wall_s"]),
        "verified_pairs_per_image": _ratio(ravel.get("verified_pairs_per_image"), base.get("verified_pairs_per_image")),
        "matched_pairs_per_image": _ratio(ravel.get("matched_pairs_per_image"), base.get("matched_pairs_per_image")),
        "edges": _ratio(ravel.get("edges"), base.get("edges")),
        "peak_tree_rss": _ratio(ravel["process"]["peak_tree_rss_mib"], base["process"]["peak_tree_rss_mib"]),
        "max_process_rss": _ratio(ravel["process"]["max_process_rss_mib"], base["process"]["max_process_rss_mib"]),
    }
    er, eb = ravel.get("evaluation"), base.get("evaluation")
    f1: dict[str, Any] = {}
    if er and eb:
        for level in ("image", "node"):
            f1[level] = {
                "ravel": er[level]["f1"],
                "baseline": eb[level]["f1"],
                "delta": er[level]["f1"] - eb[level]["f1"],
            }
    ppi = ravel.get("verified_pairs_per_image")
    pairs_met = ppi is not None and ppi <= TARGET_PAIRS_PER_IMAGE
    time_met = ratios["total_time"] is not None and ratios["total_time"] <= TARGET_TIME_RATIO
    f1_met = bool(f1) and f1["image"]["ravel"] >= f1["image"]["baseline"]
    targets = {
        "pairs_per_image": {
            "target": f"<= {TARGET_PAIRS_PER_IMAGE:g} verified pairs per image",
            "value": ppi,
            "met": pairs_met,
        },
        "time": {
            "target": "RAVEL total build time <= 1/3 of the baseline's (shared feature extraction counted in both)",
            "value": ratios["total_time"],
            "met": time_met,
        },
        "f1": {
            "target": "image-level edge F1 >= the baseline's",
            "value": f1.get("image"),
            "met": f1_met if f1 else None,  # None: no ground truth / no evaluation
        },
    }
    targets["time_at_equal_f1"] = {
        "target": "time and F1 targets together",
        "met": (time_met and f1_met) if f1 else None,
    }
    return {"shared_feature_time_s": round(feature_s, 3), "ratios": ratios, "f1": f1, "targets": targets}


# -------------------------------------------------------------------------------------- datasets


def _prepare_world(scene: str, scale: float, width: int, height: int, work: Path) -> tuple[Path, float | None]:
    """Simulated world without streams or figures (kept between invocations); (path, seconds or None)."""
    from pipeline.config import SimConfig
    from pipeline.sim import dataset as sim_dataset

    out = work / f"world-{scene}-s{scale:g}-{width}x{height}"
    existed = (out / "images.parquet").is_file()
    t0 = time.perf_counter()
    cfg = SimConfig(scale=scale, width=width, height=height, streams=0, figures=False)
    sim_dataset.main(cfg, scene, out)
    dt = time.perf_counter() - t0
    return out, (None if existed else round(dt, 2))


def _check(name: str, what: str, proc: dict[str, Any]) -> None:
    if proc["returncode"] != 0:
        tail = Path(ROOT / proc["log"]).read_text().splitlines()[-20:]
        raise RuntimeError(f"{name}/{what}: build failed (exit {proc['returncode']}):\n" + "\n".join(tail))


def bench_dataset(
    name: str, source: Path, work: Path, preset: str, gt: Path | None, sets: list[str], reuse: bool
) -> dict[str, Any]:
    """Extract features once, build RAVEL then the baseline on the warm cache, collect, compare.

    The extraction runs as its own ``build --until features`` (run directory ``features-run``) so
    that neither method's time or memory includes it; its time is then added to both totals.
    """
    base_dir = work / name
    cache, feat_dir = base_dir / "features", base_dir / "features-run"
    ravel_dir, hloc_dir = base_dir / "ravel", base_dir / "baseline"
    if not reuse:
        for d in (cache, feat_dir, ravel_dir, hloc_dir):
            if d.exists():
                shutil.rmtree(d)
    log.info("%s: extracting local features once (shared cache %s) ...", name, _rel(cache))
    fproc = build_measured(source, feat_dir, preset, cache, base_dir / "features.log", sets, until="features")
    _check(name, "features", fproc)
    finfo = json.loads((feat_dir / "run.json").read_text())
    features = {
        "stages_s": {k: float(v["wall_time_s"]) for k, v in finfo.get("stages", {}).items()},
        "process": fproc,
        "run_dir": _rel(feat_dir),
    }
    log.info("%s: features done in %.1f s", name, features["stages_s"].get("features", float("nan")))
    results: dict[str, Any] = {}
    for method, run_dir, p in (("ravel", ravel_dir, preset), ("baseline", hloc_dir, f"{preset}+hloc")):
        log.info("%s: building %s (preset %s) ...", name, method, p)
        proc = build_measured(source, run_dir, p, cache, base_dir / f"{method}.log", sets)
        _check(name, method, proc)
        res = collect_run(run_dir)
        res["process"] = proc
        res["run_dir"] = _rel(run_dir)
        log.info(
            "%s: %s done in %.1f s (%s verified pairs, %s edges)",
            name,
            method,
            proc["process_wall_s"],
            res.get("verified_pairs"),
            res.get("edges"),
        )
        results[method] = res
    if gt is not None:
        for method, run_dir in (("ravel", ravel_dir), ("baseline", hloc_dir)):
            t0 = time.perf_counter()
            ev = _evaluate(run_dir, gt)
            if ev is not None:
                ev["seconds"] = round(time.perf_counter() - t0, 3)
                results[method]["evaluation"] = ev
    cmp_ = compare(results["ravel"], results["baseline"], features["stages_s"].get("features", 0.0))
    return {
        "source": _rel(source),
        "ground_truth": _rel(gt) if gt else None,
        "feature_extraction": features,
        "runs": results,
        **cmp_,
    }


# -------------------------------------------------------------------------------------- markdown


def _f(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _share(d: dict[str, Any]) -> float | None:
    total = d["runs"]["ravel"]["totals"]["total_s"]
    return 100.0 * d["shared_feature_time_s"] / total if total else None


def _target_sentences(name: str, d: dict[str, Any]) -> list[str]:
    t, r = d["targets"], d["runs"]
    ra, ba = r["ravel"], r["baseline"]
    out = []
    ppi = t["pairs_per_image"]["value"]
    out.append(
        f"- **Pairs per image ({name}): {'met' if t['pairs_per_image']['met'] else 'NOT met'}.** RAVEL verified "
        f"{_f(ppi)} pairs per image ({ra.get('verified_pairs')} pairs / {ra['images_ok']} images; target <= "
        f"{TARGET_PAIRS_PER_IMAGE:g}); the baseline verified {_f(ba.get('verified_pairs_per_image'))}. Counting the "
        f"calibration's anchor pairs, RAVEL matched {_f(ra.get('matched_pairs_per_image'))} pairs per image."
    )
    tot = t["time"]["value"]
    out.append(
        f"- **Time ({name}): {'met' if t['time']['met'] else 'NOT met'}.** RAVEL took "
        f"{_f(ra['totals']['total_s'], 1)} s against the baseline's {_f(ba['totals']['total_s'], 1)} s "
        f"(ratio {_f(tot, 3)}, target <= {TARGET_TIME_RATIO:.3f}); the shared feature extraction "
        f"({_f(d['shared_feature_time_s'], 1)} s) is {_f(_share(d), 0)} % of RAVEL's total. Without it the ratio is "
        f"{_f(d['ratios']['total_time_excl_features'], 3)}, and "
        f"calibration + retrieval + verification alone {_f(d['ratios']['core_time'], 3)}. Against a baseline "
        f"that skipped calibration (fixed tau) it would be {_f(d['ratios']['total_time_vs_uncalibrated_baseline'], 3)}."
    )
    f1 = d["f1"]
    if f1:
        im, nd = f1["image"], f1["node"]
        out.append(
            f"- **Edge F1 ({name}): {'met' if t['f1']['met'] else 'NOT met'}.** Image-level F1 "
            f"{im['ravel']:.4f} (RAVEL) vs {im['baseline']:.4f} (baseline), node-level {nd['ravel']:.4f} vs "
            f"{nd['baseline']:.4f}. Time target at equal or better F1: "
            f"{'met' if t['time_at_equal_f1']['met'] else 'NOT met'}."
        )
    else:
        out.append(f"- **Edge F1 ({name}): not assessed** (no ground-truth topology for this dataset).")
    return out


def _long_side_label(value: int) -> str:
    return {-1: "the rendered size", 0: "the preset's (never upsampled)"}.get(value, f"{value} px")


def render_markdown(report: dict[str, Any]) -> str:
    """The human-readable report (tables + target sentences) of a :func:`main` result."""
    m, s = report["machine"], report["settings"]
    lines = [
        "# Mapping benchmark: RAVEL vs an hloc-style baseline",
        "",
        "Generated by `benchmarks/bench_mapping.py` (issue 4). RAVEL = preset "
        f"`{s['preset']}`; baseline = `{s['preset']}+hloc` (top-{s['baseline_k']} retrieval, every candidate pair "
        "verified with the same matcher and RANSAC, no spanning forest). Both runs of a dataset share one "
        "feature cache, filled by one `build --until features` before either method runs; that extraction "
        "time is counted once in each method's total. Ratios are RAVEL / baseline from the same invocation.",
        "",
        f"- command: `{report['command']}`",
        f"- git commit: `{report['git_commit']}`"
        + (
            f" (uncommitted changes at start in: {', '.join(report.get('git_dirty_files', [])) or '?'})"
            if report["git_dirty"]
            else " (clean working tree at start)"
        ),
        f"- machine: {m.get('nproc')} CPUs ({m.get('cpu_model', '?')}), {m.get('ram_gib', '?')} GiB RAM, "
        f"{m.get('platform')}, Python {m.get('python')}, OMP_NUM_THREADS={m.get('omp_num_threads') or 'unset'}",
        f"- load average at start: {' / '.join(f'{x:.2f}' for x in report['load_average_start'])} (1/5/15 min); "
        f"at end: {' / '.join(f'{x:.2f}' for x in report['load_average_end'])}. The machine is shared with other "
        "engineers, so absolute times are noisy; both methods ran back to back under similar load.",
        f"- started {report['started_at']}, benchmark wall time {report['wall_time_s']:.0f} s",
        f"- settings: world `{s['world_scene']}` at scale {s['scale']:g}, {s['width']}x{s['height']} px, no streams; "
        f"feature long side on the world: {_long_side_label(s['world_long_side'])}; "
        f"{s['extractor']} {s['max_keypoints']} keypoints, matcher {s['matcher']}; verify workers {s['verify_workers']}",
        "",
        "## Targets",
        "",
    ]
    for name, d in report["datasets"].items():
        lines += _target_sentences(name, d)
    for name, d in report["datasets"].items():
        ra, ba = d["runs"]["ravel"], d["runs"]["baseline"]
        lines += ["", f"## {name}", "", f"Source `{d['source']}`"]
        if d.get("generation_time_s") is not None:
            lines[-1] += f" (generated in {d['generation_time_s']:.0f} s, not part of the mapping times)"
        if d.get("ground_truth"):
            lines[-1] += f"; ground truth `{d['ground_truth']}`"
        lines[-1] += f". {ra['images_ok']} images ok of {ra['images_total']}."
        lines[-1] += f" Overrides for both methods: {', '.join(f'`{x}`' for x in d.get('sets', [])) or 'none'}."
        fe = d["feature_extraction"]
        lf = fe["process"].get("load_average_before", [None])[0]
        lr = ra["process"].get("load_average_before", [None])[0]
        lb = ba["process"].get("load_average_before", [None])[0]
        lines += [
            "",
            f"Feature extraction, once, shared by both methods: {_f(d['shared_feature_time_s'], 1)} s "
            f"(`build --until features`, peak RSS {_f(fe['process']['peak_tree_rss_mib'], 0)} MiB). "
            f"1-min load average when each build started: features {_f(lf)}, RAVEL {_f(lr)}, baseline {_f(lb)}.",
        ]
        lines += ["", "Wall time per stage (s, from RUN/run.json):", ""]
        lines += ["| stage | RAVEL | baseline | ratio |", "|---|---:|---:|---:|"]
        for st in STAGE_ORDER:
            a, b = ra["stages_s"].get(st), ba["stages_s"].get(st)
            if a is None and b is None:
                continue
            note = " (cache look-up)" if st == "features" else ""
            lines.append(f"| {st}{note} | {_f(a)} | {_f(b)} | {_f(_ratio(a, b), 3)} |")
        tr, tb = ra["totals"], ba["totals"]
        lines += [
            f"| calibrate + retrieval + verify | {_f(tr['core_s'])} | {_f(tb['core_s'])} | "
            f"{_f(d['ratios']['core_time'], 3)} |",
            f"| total without features | {_f(tr['total_excl_features_s'])} | {_f(tb['total_excl_features_s'])} | "
            f"{_f(d['ratios']['total_time_excl_features'], 3)} |",
            f"| **total** (features {_f(d['shared_feature_time_s'])} s in both) | {_f(tr['total_s'])} | "
            f"{_f(tb['total_s'])} | **{_f(d['ratios']['total_time'], 3)}** |",
            f"| baseline total without its calibration stage | | {_f(tb['total_without_calibration_s'])} | "
            f"{_f(d['ratios']['total_time_vs_uncalibrated_baseline'], 3)} |",
            f"| build process wall (incl. start-up, features cached) | {_f(ra['process']['process_wall_s'])} | "
            f"{_f(ba['process']['process_wall_s'])} | {_f(d['ratios']['process_wall'], 3)} |",
            "",
            "Pairs, edges, memory:",
            "",
            "| quantity | RAVEL | baseline | ratio |",
            "|---|---:|---:|---:|",
        ]
        rows = [
            ("retrieval candidates", "candidates", None),
            ("calibration anchor pairs matched", "calibration_pairs", None),
            ("verified pairs (verified.parquet rows)", "verified_pairs", None),
            ("... of which with a two-view model", "verified_with_model", None),
            ("pairs matched by verify (rest from cache)", "verify_computed_pairs", None),
            ("**verified pairs per image**", "verified_pairs_per_image", "verified_pairs_per_image"),
            ("matched pairs per image (calibration + verify)", "matched_pairs_per_image", "matched_pairs_per_image"),
            ("edges", "edges", "edges"),
        ]
        for label, key, rk in rows:
            a, b = ra.get(key), ba.get(key)
            r = d["ratios"].get(rk) if rk else _ratio(a, b)
            lines.append(f"| {label} | {_f(a)} | {_f(b)} | {_f(r, 3)} |")
        ga, gb = ra.get("graph", {}), ba.get("graph", {})
        for k in ("components", "mean_degree", "diameter"):
            if k in ga or k in gb:
                lines.append(f"| graph {k} | {_f(ga.get(k))} | {_f(gb.get(k))} | |")
        pa_, pb = ra["process"], ba["process"]
        lines += [
            f"| peak RSS of the build process tree (MiB, sampled) | {_f(pa_['peak_tree_rss_mib'], 0)} | "
            f"{_f(pb['peak_tree_rss_mib'], 0)} | {_f(d['ratios']['peak_tree_rss'], 3)} |",
            f"| largest single-process RSS (MiB, rusage) | {_f(pa_['max_process_rss_mib'], 0)} | "
            f"{_f(pb['max_process_rss_mib'], 0)} | {_f(d['ratios']['max_process_rss'], 3)} |",
        ]
        cal = ra.get("calibration") or {}
        if cal:
            sizes = cal.get("cluster_sizes") or {}
            cents = cal.get("centroids") or {}
            lines += [
                "",
                "RAVEL calibration"
                + (
                    " (the baseline's is identical)"
                    if (ba.get("calibration") or {}).get("tau") == cal.get("tau")
                    and (ba.get("calibration") or {}).get("d_vpr") == cal.get("d_vpr")
                    else f" (the baseline's: tau = {_f((ba.get('calibration') or {}).get('tau'), 1)})"
                )
                + ": tau = "
                f"{_f(cal.get('tau'), 1)} inliers, d_VPR = {_f(cal.get('d_vpr'), 3)} (L2), anchors {cal.get('anchors')}, "
                f"high cluster {sizes.get('high')} samples (centroid {_f(cents.get('high'), 1)}), low cluster "
                f"{sizes.get('low')} (centroid {_f(cents.get('low'), 1)})"
                f"{' - FALLBACK: ' + str(cal.get('fallback_reason')) if cal.get('fallback_used') else ''}.",
            ]
            high = sizes.get("high")
            if isinstance(high, int) and high < 5:
                lines[-1] += (
                    f" **Note:** the high (overlapping) cluster holds only {high} anchor pairs, so d_VPR is the "
                    f"largest of {high} descriptor distances and tau the midpoint between two single samples; the "
                    "radius is then likely too tight (see the candidate counts above)."
                )
            if ba.get("verified_with_model") and ba.get("edges") is not None:
                lines[-1] += (
                    f" The baseline verified {ba['verified_with_model']} pairs with a two-view model, of which "
                    f"{ba['edges']} passed tau into its graph."
                )
        ea, eb = ra.get("evaluation"), ba.get("evaluation")
        if ea and eb:
            lines += [
                "",
                f"Edge quality against the ground truth (`pipeline.evaluate`, rule `{ea['true_edge_rule']}`):",
                "",
                "| level | method | tp | fp | fn | precision | recall | F1 |",
                "|---|---|---:|---:|---:|---:|---:|---:|",
            ]
            for level in ("image", "node"):
                for label, e in (("RAVEL", ea), ("baseline", eb)):
                    x = e[level]
                    lines.append(
                        f"| {level} | {label} | {x['tp']} | {x['fp']} | {x['fn']} | {_f(x['precision'], 4)} | "
                        f"{_f(x['recall'], 4)} | {_f(x['f1'], 4)} |"
                    )
    lines += [
        "",
        "## Definitions",
        "",
        "- *verified pairs per image*: rows of `verified.parquet` / images with status ok (the issue's measure).",
        "- *matched pairs per image*: the calibration's anchor-vs-all pairs plus the pairs the verify stage had to "
        "match itself (verification reuses the calibration's results through its content-keyed cache).",
        "- *total*: sum of the run.json stage times except `features` (a cache look-up in both), plus the one "
        "shared feature extraction; *calibrate + retrieval + verify*: the stages where the methods differ.",
        "- *peak RSS of the tree*: the build process and its Dask workers, RSS summed and sampled every "
        f"{SAMPLE_INTERVAL_S:g} s; *largest single-process RSS*: `ru_maxrss` from `os.wait4`.",
        "",
        "Raw numbers: `mapping.json` beside this file.",
        "",
    ]
    return "\n".join(lines)


# -------------------------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="benchmarks.bench_mapping", description=__doc__.split("\n\n")[0])
    p.add_argument("--world-scene", default="home-0", help="simulated benchmark world ('none' to skip)")
    p.add_argument("--scale", type=float, default=0.5, help="world size factor (home-0 at 0.5: 123 nodes, 246 images)")
    p.add_argument("--width", type=int, default=320, help="rendered image width, px")
    p.add_argument("--height", type=int, default=240, help="rendered image height, px")
    p.add_argument("--preset", default="fast", help="RAVEL preset; the baseline is '<preset>+hloc'")
    p.add_argument(
        "--sacre-coeur",
        default=str(DEFAULT_SACRE_COEUR) if DEFAULT_SACRE_COEUR.is_dir() else "none",
        help="folder of the sacre_coeur photos ('none' to skip; default ../shared/data/sacre_coeur if present)",
    )
    p.add_argument("--out", default="reports/bench", help="report folder (mapping.json, mapping.md)")
    p.add_argument("--work", default="data/bench/mapping", help="where worlds and run directories go")
    p.add_argument(
        "--world-long-side",
        type=int,
        default=0,
        help="feature resolution (long side, px) on the world; 0 = the preset's resize_long_side (the "
        "features stage never upsamples), -1 = the rendered size",
    )
    p.add_argument("--workers", type=int, default=None, help="override build.verify.workers for both methods")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="extra build override for both methods"
    )
    p.add_argument("--reuse", action="store_true", help="keep existing run directories (times then measure resumes)")
    return p


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; writes OUT/mapping.json and OUT/mapping.md and returns the report dict."""
    from pipeline.config import build_config
    from pipeline.errors import UserError

    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s")
    started = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    load_start = list(os.getloadavg())
    t_all = time.perf_counter()
    commit = _git("rev-parse", "HEAD")  # the code the benchmark starts with
    dirty = _git("status", "--porcelain", "--untracked-files=no")
    work = Path(args.work)
    if not work.is_absolute():
        work = ROOT / work
    out = Path(args.out)
    if not out.is_absolute():
        out = ROOT / out
    sets = [s if s.startswith("build.") else f"build.{s}" for s in args.set]
    if args.workers is not None:
        sets.append(f"build.verify.workers={args.workers}")
    base_cfg = build_config(f"{args.preset}+hloc")  # validates the preset name early
    ravel_cfg = build_config(args.preset)

    datasets: dict[str, dict[str, Any]] = {}
    if args.world_scene.lower() != "none":
        world, gen_s = _prepare_world(args.world_scene, args.scale, args.width, args.height, work)
        world_sets = list(sets)
        long_side = max(args.width, args.height) if args.world_long_side < 0 else args.world_long_side
        if long_side > 0:
            world_sets.append(f"build.features.resize_long_side={long_side}")
        d = bench_dataset(args.world_scene, world, work, args.preset, world, world_sets, args.reuse)
        d["sets"] = world_sets
        d["generation_time_s"] = gen_s
        datasets[args.world_scene] = d
    if args.sacre_coeur.lower() != "none":
        sc = Path(args.sacre_coeur)
        if not sc.is_dir():
            raise UserError(sc, "sacre_coeur folder not found (pass --sacre-coeur none to skip it)")
        datasets["sacre_coeur"] = bench_dataset("sacre_coeur", sc, work, args.preset, None, sets, args.reuse)
        datasets["sacre_coeur"]["sets"] = list(sets)

    workers = ravel_cfg.verify.workers
    for s in sets:
        if s.startswith("build.verify.workers="):
            workers = int(s.split("=", 1)[1])
    report: dict[str, Any] = {
        "benchmark": "mapping",
        "command": " ".join(["python -m benchmarks.bench_mapping", *(argv if argv is not None else sys.argv[1:])]),
        "git_commit": commit,
        "git_dirty": bool(dirty),
        "git_dirty_files": sorted(line.split(maxsplit=1)[-1] for line in (dirty or "").splitlines() if line.strip()),
        "machine": machine_info(),
        "started_at": started,
        "load_average_start": [round(x, 2) for x in load_start],
        "settings": {
            "world_scene": args.world_scene,
            "scale": args.scale,
            "width": args.width,
            "height": args.height,
            "preset": args.preset,
            "baseline_preset": f"{args.preset}+hloc",
            "baseline_k": base_cfg.retrieval.k,
            "verify_workers": workers,
            "matcher": ravel_cfg.verify.matcher.value,
            "extractor": ravel_cfg.features.extractor.value,
            "max_keypoints": ravel_cfg.features.max_keypoints,
            "world_long_side": args.world_long_side,
            "sets": sets,
        },
        "targets": {"pairs_per_image": TARGET_PAIRS_PER_IMAGE, "time_ratio": TARGET_TIME_RATIO},
        "datasets": datasets,
    }
    report["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    report["wall_time_s"] = round(time.perf_counter() - t_all, 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mapping.json").write_text(json.dumps(report, indent=2, sort_keys=False) + "\n")
    (out / "mapping.md").write_text(render_markdown(report))
    log.info("wrote %s and %s", out / "mapping.json", out / "mapping.md")
    return report


if __name__ == "__main__":
    from pipeline.errors import UserError

    try:
        main()
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
