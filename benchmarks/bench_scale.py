"""Benchmark: retrieval + calibration + pruning at 10k / 100k / 1M images, no images (issue 31; not a test).

Every size runs in its own subprocess (its peak RSS, ``ru_maxrss``, is its own) on synthetic data:

* **descriptors with planted neighbourhoods**: the collection is a set of routes of ``--route``
  images; along a route the place signal is an AR(1) process (``p_t = rho p_{t-1} + sqrt(1 - rho^2)
  g_t``, so the correlation of two places is ``rho^|t-s|``) and every image adds its own noise, then
  the row is L2-normalised: a continuum of distances, like photos taken along corridors;
* **synthetic inlier counts**: two images of one route ``|t - s| <= overlap`` apart "overlap" and get
  ``round(peak * exp(-|t - s| / 2))`` inliers times a hashed jitter in [0.7, 1.3); every other pair gets 0
  (what the verifier records below ``min_matches`` tentative matches; a synthetic 1..6 tail made the
  log-space 2-means split 0 from >= 1, a property of the data, not of the sampling). The oracle stands in for feature matching + RANSAC (verify_pairs); its cost is not in
  the wall times, so each stage also reports how many pairs it would have matched.

Stages, each timed (``time.perf_counter``) with the process's peak RSS after it:

1. **retrieval**: :func:`pipeline.mapping.retrieve._retrieve` with the default ``RetrievalConfig``
   (index chosen by N; the approximate index's recall against exact search is measured on its sample),
   at the radius the calibration found;
2. **calibration**: :func:`pipeline.mapping.calibrate.choose_anchors` + :func:`anchor_pool` (sampled
   above ``calibration.sample_above``) + :func:`derive_thresholds` with the default config; the full
   calibration (each anchor against all N) runs beside it for the tau / d_VPR comparison;
3. **pruning**: the oracle's inlier counts on the candidates, then :func:`pipeline.mapping.prune.prune`
   (threshold, MSF, k-means loops) and :func:`graph_stats`.

    python benchmarks/bench_scale.py                               # 10k, 100k, 1M -> reports/bench/scale-bench.{md,json}
    python benchmarks/bench_scale.py --sizes 10000 --out /tmp/b    # one small size
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.bench_localize import _machine

ROOT = Path(__file__).resolve().parent.parent


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _git(*args: str) -> str | None:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def planted_descriptors(n: int, dim: int, route: int, rho: float, noise: float, seed: int):
    """[n x dim] float32 unit rows on routes of ``route`` images (AR(1) place signal + image noise)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    x = np.empty((n, dim), np.float32)
    routes = -(-n // route)
    chunk = max(1, 4_000_000 // (route * dim))  # routes generated at once (bounded temporary memory)
    scale = np.float32(1 / np.sqrt(dim))
    for r0 in range(0, routes, chunk):
        r1 = min(routes, r0 + chunk)
        p = rng.standard_normal((r1 - r0, dim), dtype=np.float32) * scale
        for t in range(route):
            if t:
                p = np.float32(rho) * p + np.float32(np.sqrt(1 - rho * rho)) * scale * rng.standard_normal(
                    p.shape, dtype=np.float32
                )
            rows = np.arange(r0, r1) * route + t
            ok = rows < n
            v = p[ok] + np.float32(noise) * scale * rng.standard_normal((int(ok.sum()), dim), dtype=np.float32)
            x[rows[ok]] = v / np.linalg.norm(v, axis=1, keepdims=True)
    return x


def _hash01(i, j, salt: int):
    """Deterministic uniform [0, 1) per pair (splitmix64 of the unordered pair)."""
    import numpy as np

    a = np.minimum(i, j).astype(np.uint64)
    b = np.maximum(i, j).astype(np.uint64)
    with np.errstate(over="ignore"):
        z = a * np.uint64(0x9E3779B97F4A7C15) + b * np.uint64(0xBF58476D1CE4E5B9) + np.uint64(salt)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def synthetic_inliers(i, j, route: int, overlap: int, peak: float):
    """Inlier counts [P] of image pairs (row indices): overlapping pairs of one route score high."""
    import numpy as np

    i = np.asarray(i, np.int64)
    j = np.asarray(j, np.int64)
    gap = np.abs(i - j)
    same = (i // route == j // route) & (gap <= overlap)
    u = _hash01(i, j, 1)
    high = np.round(peak * np.exp(-gap / 2.0) * (0.7 + 0.6 * u))
    return np.where(same, high, 0).astype(np.int64)  # 0: fewer than min_matches tentative matches


# ---------------------------------------------------------------------------------------- one size
def run_one(n: int, dim: int, args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np
    import pandas as pd

    sys.path.insert(0, str(ROOT))
    from pipeline.config import CalibrationConfig, GraphConfig, RetrievalConfig
    from pipeline.mapping import calibrate
    from pipeline.mapping.prune import graph_stats, prune
    from pipeline.mapping.retrieve import _retrieve, degree_stats

    out: dict[str, Any] = {"images": n, "dim": dim, "rss_after_imports_mib": round(_rss_mib(), 1)}

    def done(stage: str, t_wall: float, c_cpu: float) -> None:
        """Stage finished: its wall and CPU seconds (all threads), saved at once (a stopped run keeps them)."""
        out[stage]["seconds"] = round(time.perf_counter() - t_wall, 2)
        out[stage]["cpu_s"] = round(time.process_time() - c_cpu, 2)
        if args.partial:
            Path(args.partial).write_text(json.dumps(out))

    t0 = time.perf_counter()
    x = planted_descriptors(n, dim, args.route, args.rho, args.noise, args.seed)
    ids = np.arange(n, dtype=np.int64)
    out["generate_s"] = round(time.perf_counter() - t0, 2)
    out["descriptor_bytes_per_image"] = int(x.itemsize * dim)
    out["rss_after_generate_mib"] = round(_rss_mib(), 1)

    def match(pairs: pd.DataFrame) -> pd.DataFrame:
        inl = synthetic_inliers(pairs["i"].to_numpy(), pairs["j"].to_numpy(), args.route, args.overlap, args.peak)
        return pd.DataFrame({"num_matches": inl * 2, "inliers": inl})

    # -- calibration: sampled (the default config) and, beside it, each anchor against all N
    cc = CalibrationConfig()
    t0, c0 = time.perf_counter(), time.process_time()
    q0, qf = calibrate.choose_anchors(ids, x, cc)
    pool = calibrate.anchor_pool(ids, x, [q0, qf], cc, match)
    th = calibrate.derive_thresholds(pool["inliers"].to_numpy(), pool["distance"].to_numpy(), cc)
    out["calibration"] = {
        "pairs_matched": len(pool),
        "sampled": calibrate.sampling_record(cc, n, pool)["sampled"],
        "tau": th["tau"],
        "d_vpr": th["d_vpr"],
        "fallback_used": th["fallback_used"],
        "peak_rss_mib": round(_rss_mib(), 1),
    }
    done("calibration", t0, c0)
    full_cc = CalibrationConfig(sample_above=n)
    t0, c0 = time.perf_counter(), time.process_time()
    full = calibrate.anchor_pool(ids, x, [q0, qf], full_cc, match)
    fth = calibrate.derive_thresholds(full["inliers"].to_numpy(), full["distance"].to_numpy(), full_cc)
    out["calibration_full"] = {
        "pairs_matched": len(full),
        "tau": fth["tau"],
        "d_vpr": fth["d_vpr"],
        "fallback_used": fth["fallback_used"],
    }
    done("calibration_full", t0, c0)
    del full

    # -- retrieval at the sampled calibration's radius, index by N (the default RetrievalConfig)
    rc = RetrievalConfig() if not args.approximate else RetrievalConfig(approximate=args.approximate)
    t0, c0 = time.perf_counter(), time.process_time()
    a, b, _, what, _, search = _retrieve(x, rc, float(th["d_vpr"]))
    out["retrieval"] = {
        "what": what,
        "search": search,
        "pairs": len(a),
        "per_image": degree_stats(n, a, b),
        "peak_rss_mib": round(_rss_mib(), 1),
    }
    done("retrieval", t0, c0)
    if n <= args.exact_compare_max and search["index"] != "flat":
        from dataclasses import replace

        t0 = time.perf_counter()
        ea, eb, _, _, _, _ = _retrieve(x, replace(rc, index="flat"), float(th["d_vpr"]))
        exact = set(zip(ea.tolist(), eb.tolist()))
        got = set(zip(a.tolist(), b.tolist()))
        out["retrieval_exact"] = {
            "seconds": round(time.perf_counter() - t0, 2),
            "pairs": len(ea),
            "pair_recall": round(len(exact & got) / max(1, len(exact)), 4),
        }

    # -- pruning on the oracle's inlier counts
    t0, c0 = time.perf_counter(), time.process_time()
    inl = synthetic_inliers(a, b, args.route, args.overlap, args.peak)
    edges, tau_add = prune(a, b, inl, float(th["tau"]), GraphConfig(loop_rule="kmeans"))
    t_prune = time.perf_counter() - t0
    stats = graph_stats(ids, edges)
    out["pruning"] = {
        "prune_s": round(t_prune, 2),
        "graph_stats_s": round(time.perf_counter() - t0 - t_prune, 2),
        "edges": len(edges),
        "tau_add": tau_add,
        "components": stats["components"],
        "largest_component_share": round(stats["largest_component_share"], 4),
        "peak_rss_mib": round(_rss_mib(), 1),
    }
    done("pruning", t0, c0)
    out["total_s"] = round(out["calibration"]["seconds"] + out["retrieval"]["seconds"] + out["pruning"]["seconds"], 2)
    out["total_cpu_s"] = round(sum(out[k]["cpu_s"] for k in ("calibration", "retrieval", "pruning")), 2)
    out["peak_rss_mib"] = round(_rss_mib(), 1)
    return out


# ------------------------------------------------------------------------------------------ report
def _markdown(res: dict[str, Any]) -> str:
    lines = [
        "# Scale benchmark: retrieval + calibration + pruning on synthetic collections",
        "",
        f"Command: `{res['command']}`  ",
        f"Commit: `{res['commit']}`; machine: {res['machine']['cpu']}, {res['machine']['cores']} cores "
        f"(shared with other sessions' jobs while it ran: load average at start {res['load_start']}, "
        f"at end {res['load_end']}); wall time of the whole run {res['wall_s']:.0f} s.",
        "",
        f"Synthetic data (benchmarks/bench_scale.py): {res['params']['dim']}-D float32 descriptors "
        f"({4 * res['params']['dim']} B per image) on routes of {res['params']['route']} images "
        f"(AR(1) rho {res['params']['rho']}, image noise {res['params']['noise']}); pairs up to "
        f"{res['params']['overlap']} apart on a route overlap (oracle inliers, peak {res['params']['peak']}). "
        "Matching cost is not timed (the oracle replaces feature matching); *pairs* says what a build "
        "would verify. Peak RSS is the process's high-water mark after the stage (`ru_maxrss`), so it "
        "includes the descriptors (generated first).",
        "",
        "Wall s is under the shared load; CPU s (user + system of all the process's threads) does not "
        "grow with other jobs and bounds an idle run's wall time from above (the stages use at most 2 "
        "threads, so idle wall lies between CPU s / 2 and CPU s).",
        "",
        "| images | calibration wall / CPU s | cal. pairs | retrieval wall / CPU s | index | recall (sample) "
        "| pruning wall / CPU s (prune + stats wall) | total wall / CPU s | peak RSS MiB |",
        "|---:|---:|---:|---:|---|---:|---:|---:|---:|",
    ]

    def ws(stage: dict[str, Any] | None) -> str:
        if not stage or "seconds" not in stage:
            return "not reached"
        return f"{stage['seconds']:.1f} / {stage['cpu_s']:.1f}" if "cpu_s" in stage else f"{stage['seconds']:.1f} / -"

    for r in res["sizes"]:
        c, rt, p = r.get("calibration"), r.get("retrieval"), r.get("pruning")
        s = (rt or {}).get("search", {})
        rec = f"{s['recall']:.4f} ({s['sample']})" if "recall" in s else ("exact" if s else "")
        pr = f"{ws(p)} ({p['prune_s']:.1f} + {p['graph_stats_s']:.1f})" if p and "seconds" in p else ws(p)
        tot = f"{r['total_s']:.1f} / {r.get('total_cpu_s', float('nan')):.1f}" if "total_s" in r else r.get("error", "")
        lines.append(
            f"| {r['images']:,} | {ws(c)} | {c['pairs_matched'] if c else ''} | {ws(rt)} | {s.get('index', '')} | "
            f"{rec} | {pr} | {tot} | {r.get('peak_rss_mib', '')} |"
        )
    lines += [
        "",
        "Calibration, sampled (default config) vs full (each anchor against all N), same anchors:",
        "",
        "| images | sampled | tau | d_VPR | pairs | full tau | full d_VPR | full pairs |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["sizes"]:
        if "calibration_full" not in r:
            continue
        c, f = r["calibration"], r["calibration_full"]
        lines.append(
            f"| {r['images']:,} | {c['sampled']} | {c['tau']:g} | {c['d_vpr']:.4f} | {c['pairs_matched']:,} | "
            f"{f['tau']:g} | {f['d_vpr']:.4f} | {f['pairs_matched']:,} |"
        )
    ex = [r for r in res["sizes"] if "retrieval_exact" in r]
    if ex:
        lines += ["", "Approximate vs exact retrieval in the same process:", ""]
        for r in ex:
            e = r["retrieval_exact"]
            lines.append(
                f"- {r['images']:,} images: {r['retrieval']['search']['index']} {r['retrieval']['seconds']:.1f} s, "
                f"exact flat {e['seconds']:.1f} s (x{e['seconds'] / max(r['retrieval']['seconds'], 1e-9):.1f}); "
                f"candidate pairs found by both / exact: {e['pair_recall']:.4f}."
            )
    lines += ["", "Raw numbers: `scale-bench.json` beside this file."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="10000,100000,1000000", help="comma-separated collection sizes")
    ap.add_argument("--dim", type=int, default=256, help="descriptor dimension (the compact default)")
    ap.add_argument("--route", type=int, default=1000, help="images per route")
    ap.add_argument("--rho", type=float, default=0.9, help="AR(1) correlation of consecutive places")
    ap.add_argument("--noise", type=float, default=0.5, help="per-image noise relative to the place signal")
    ap.add_argument("--overlap", type=int, default=4, help="route positions apart that still overlap")
    ap.add_argument("--peak", type=float, default=120.0, help="oracle inliers of a pair at distance 0")
    ap.add_argument("--exact-compare-max", type=int, default=100_000, help="also run exact retrieval up to this N")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--approximate", default="", choices=["", "ivf", "hnsw"], help="retrieval.approximate (default: the config's)"
    )
    ap.add_argument("--threads", type=int, default=2, help="OpenMP/BLAS threads in each size's process")
    ap.add_argument("--timeout", type=float, default=3600, help="seconds from the start before a size is stopped")
    ap.add_argument("--parallel", action="store_true", help="run the sizes at the same time (each its own process)")
    ap.add_argument("--partial", default="", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench"))
    ap.add_argument("--one", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(args.one, args.dim, args)))
        return 0
    t_start = time.perf_counter()
    res: dict[str, Any] = {
        "command": "python benchmarks/bench_scale.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "commit": _git("rev-parse", "--short", "HEAD"),
        "dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "machine": _machine(),
        "load_start": " ".join(f"{v:.2f}" for v in os.getloadavg()),
        "params": {
            k: getattr(args, k)
            for k in ("dim", "route", "rho", "noise", "overlap", "peak", "seed", "threads", "parallel", "approximate")
        },
        "sizes": [],
    }
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "OPENBLAS_NUM_THREADS": str(args.threads)}
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PIPELINE_NO_PROGRESS"] = "1"
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    sizes = [int(v) for v in args.sizes.split(",") if v]
    procs = {}
    for n in sizes:
        partial = out_dir / f".scale-bench-{n}.partial.json"
        partial.unlink(missing_ok=True)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--one", str(n), "--partial", str(partial), *_pass(args)]
        procs[n] = (subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True), partial)
        if not args.parallel:
            _collect(res, n, *procs[n], args.timeout, t_start, out_dir)
    if args.parallel:
        for n in sizes:
            _collect(res, n, *procs[n], args.timeout, t_start, out_dir)
    return 0


def _collect(
    res: dict[str, Any], n: int, proc: Any, partial: Path, timeout: float, t_start: float, out_dir: Path
) -> None:
    """Wait for one size's process (stopped after ``timeout`` s from the start); its row, or what it finished."""
    try:
        stdout, stderr = proc.communicate(timeout=max(1.0, timeout - (time.perf_counter() - t_start)))
        if proc.returncode != 0:
            row = {"images": n, "error": f"exit {proc.returncode}: {stderr.strip().splitlines()[-1:]}"}
        else:
            row = json.loads(stdout.strip().splitlines()[-1])
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        row = {"images": n, "error": f"stopped after {timeout:.0f} s"}
    if "error" in row and partial.is_file():
        row = {**json.loads(partial.read_text()), "error": row["error"]}  # the stages it finished
    partial.unlink(missing_ok=True)
    row["process_wall_s"] = round(time.perf_counter() - t_start, 1)
    res["sizes"].append(row)
    print(json.dumps(row), flush=True)
    res["wall_s"] = time.perf_counter() - t_start
    res["load_end"] = " ".join(f"{v:.2f}" for v in os.getloadavg())
    (out_dir / "scale-bench.json").write_text(json.dumps(res, indent=2) + "\n")
    (out_dir / "scale-bench.md").write_text(_markdown(res))


def _pass(args: argparse.Namespace) -> list[str]:
    keys = ("dim", "route", "rho", "noise", "overlap", "peak", "exact_compare_max", "seed")
    extra = ["--approximate", args.approximate] if args.approximate else []
    return [a for k in keys for a in (f"--{k.replace('_', '-')}", str(getattr(args, k)))] + extra


if __name__ == "__main__":
    raise SystemExit(main())
