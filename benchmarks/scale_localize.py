"""Benchmark: BPL with the DEFAULT localize config on a 100k-vertex map, per descriptor dimension (issue 31 item 8).

The README's 100k-vertex latency (reports/bench/localize.md) used 512-D descriptors and a FAISS
shortlist; this measures what a user gets without tuning: ``LocalizeConfig()`` (exact likelihood
over every vertex, dense belief, 3-hop transition) on the 8192-D VLAD descriptors of the default
build and on the PCA-whitened compact ones (``descriptors.pca_dim``). Map and queries are synthetic
as in benchmarks/bench_localize.py: a grid graph with N/100 random shortcuts, unit descriptors of
low intrinsic dimension (a random 64-D latent mapped linearly to D), a random walk with noisy
queries. Each dimension runs in its own subprocess: its peak RSS (``ru_maxrss``) is its own.
Latency per update is ``time.perf_counter`` around ``BPLFilter.update`` (first 5 frames dropped).

    python benchmarks/scale_localize.py                     # 100k vertices, 8192-D and 256-D
    python benchmarks/scale_localize.py --vertices 10000 --dims 256 --out /tmp/b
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

ROOT = Path(__file__).resolve().parent.parent


def run_one(n_target: int, dim: int, frames: int, seed: int, noise: float) -> dict[str, Any]:
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from pipeline.config import LocalizeConfig
    from pipeline.replay.bpl import BPLFilter
    from pipeline.replay.sources.sim import synthetic_graph, synthetic_walk
    from pipeline.replay.transition import TransitionModel

    rss_base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rng = np.random.default_rng(seed)
    side = round(n_target**0.5)
    edges, _ = synthetic_graph("grid", side, rng, shortcuts=max(n_target // 100, 1))
    n = side * side
    latent = rng.standard_normal((n, 64), dtype=np.float32)
    mix = rng.standard_normal((64, dim), dtype=np.float32)
    z = np.empty((n, dim), np.float32)
    for s in range(0, n, 8192):  # in chunks: one N x D array in memory, as the map's descriptors
        v = latent[s : s + 8192] @ mix
        z[s : s + 8192] = v / np.linalg.norm(v, axis=1, keepdims=True)
    walk = synthetic_walk(edges, n, frames, rng)
    q = z[walk] + noise * rng.standard_normal((frames, dim), dtype=np.float32) / np.sqrt(dim)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rss_data = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    cfg = LocalizeConfig()
    t0 = time.perf_counter()
    tm = TransitionModel.from_edges(n, edges[:, 0], edges[:, 1], hops=cfg.hops)
    f = BPLFilter(tm, z, cfg)
    t_init = time.perf_counter() - t0
    lat = np.empty(frames)
    est = np.empty(frames, np.int64)
    for t in range(frames):
        t1 = time.perf_counter()
        r = f.update(q[t])
        lat[t] = (time.perf_counter() - t1) * 1e3
        est[t] = r.estimate
    warm = lat[5:] if frames > 10 else lat
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "vertices": n,
        "edges": int(edges.shape[0]),
        "dim": dim,
        "descriptor_bytes_per_vertex": 4 * dim,
        "descriptors_mib": round(z.nbytes / 2**20, 1),
        "frames": frames,
        "init_s": round(t_init, 2),
        "mean_ms": round(float(warm.mean()), 2),
        "median_ms": round(float(np.median(warm)), 2),
        "p95_ms": round(float(np.percentile(warm, 95)), 2),
        "accuracy": round(float((est == walk).mean()), 3),
        "rss_after_imports_mib": round(rss_base, 1),
        "rss_after_data_mib": round(rss_data, 1),
        "peak_rss_mib": round(peak, 1),
        "config": "LocalizeConfig() (defaults: shortlist 0 = exact likelihood, dense belief, hops 3)",
    }


def _markdown(res: dict[str, Any]) -> str:
    lines = [
        "# BPL at 100k vertices with the default localize config",
        "",
        f"Command: `{res['command']}`  ",
        f"Commit: `{res['commit']}`; machine: {res['cpu']}, {os.cpu_count()} cores, {res['threads']} BLAS "
        f"thread(s), shared with other sessions' jobs (load average at start {res['load_start']}, at end "
        f"{res['load_end']}: latencies are upper bounds for an idle machine); wall time {res['wall_s']:.0f} s.",
        "",
        "| vertices | descriptor | bytes/vertex | descriptors MiB | init s | mean ms/update | median | p95 "
        "| accuracy | peak RSS MiB |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["runs"]:
        if "error" in r:
            lines.append(f"| {r.get('vertices', '')} | {r['dim']}-D | failed: {r['error']} | | | | | | | |")
            continue
        lines.append(
            f"| {r['vertices']:,} | {r['dim']}-D | {r['descriptor_bytes_per_vertex']:,} | {r['descriptors_mib']:,} | "
            f"{r['init_s']} | **{r['mean_ms']}** | {r['median_ms']} | {r['p95_ms']} | {r['accuracy']} | "
            f"{r['peak_rss_mib']:,.0f} |"
        )
    lines += [
        "",
        "Synthetic map and queries (benchmarks/scale_localize.py); accuracy = estimate equals the true "
        "vertex (the synthetic queries are easy; it checks the filter ran, not VPR quality).",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vertices", type=int, default=100_000)
    ap.add_argument("--dims", default="8192,256")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--noise", type=float, default=3.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench"))
    ap.add_argument("--one", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(args.vertices, args.one, args.frames, args.seed, args.noise)))
        return 0
    t0 = time.perf_counter()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    lines = Path("/proc/cpuinfo").read_text().splitlines()
    res: dict[str, Any] = {
        "command": "python benchmarks/scale_localize.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "commit": commit.strip(),
        "cpu": next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), ""),
        "threads": args.threads,
        "load_start": " ".join(f"{v:.2f}" for v in os.getloadavg()),
        "runs": [],
    }
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for dim in [int(d) for d in args.dims.split(",")]:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--one", str(dim), "--vertices", str(args.vertices)]
        cmd += ["--frames", str(args.frames), "--noise", str(args.noise), "--seed", str(args.seed)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode:
            res["runs"].append({"dim": dim, "error": (proc.stderr.strip().splitlines() or ["?"])[-1]})
        else:
            res["runs"].append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(res["runs"][-1]), flush=True)
        res["wall_s"] = time.perf_counter() - t0
        res["load_end"] = " ".join(f"{v:.2f}" for v in os.getloadavg())
        (out / "scale-localize.json").write_text(json.dumps(res, indent=2) + "\n")
        (out / "scale-localize.md").write_text(_markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
