"""Benchmark: BPL per-update latency and memory on synthetic sparse graphs (not a test).

For each map size N (default 1k, 10k, 100k vertices) a grid with N/100 random shortcuts (mean
degree ~4) gets 512-D unit descriptors with low intrinsic dimension (a random 64-D latent
mapped linearly to 512-D, as real VPR descriptors are far from isotropic noise), and a random
walk gets noisy query descriptors. Three filter modes run on the same queries, each timed
per update (``time.perf_counter`` around ``BPLFilter.update``):

- ``exact``: dense belief, likelihood over every vertex (the reference, the baseline of the ratios);
- ``shortlist``: dense belief, likelihood on a FAISS top-M shortlist (IVF on PCA-64 from 5k vertices);
- ``sparse``: shortlist likelihood plus the sparse belief (S explicit entries + uniform rest).

Each size runs in its own subprocess so its peak RSS (``ru_maxrss``) is its own. BLAS/OpenMP
threads are pinned (``--threads``, default 1): single-thread is the fastest setting for one
matrix-vector product per update on a shared 2-core machine.

    python benchmarks/bench_localize.py                       # writes reports/bench/localize.{md,json}
    python benchmarks/bench_localize.py --sizes 1000 --frames 50 --out /tmp/bench
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _machine() -> dict:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": model or platform.processor(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def run_one(
    n_target: int, frames: int, dim: int, shortlist: int, support: int, exact_frames: int, seed: int, noise: float
) -> dict:
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from pipeline.config import LocalizeConfig
    from pipeline.replay.bpl import BPLFilter
    from pipeline.replay.sources.sim import synthetic_graph, synthetic_walk
    from pipeline.replay.transition import TransitionModel

    rss_base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # after the imports
    rng = np.random.default_rng(seed)
    side = round(n_target**0.5)
    t0 = time.perf_counter()
    edges, _ = synthetic_graph("grid", side, rng, shortcuts=max(n_target // 100, 1))
    n = side * side
    latent = rng.standard_normal((n, 64), dtype=np.float32)
    mix = rng.standard_normal((64, dim), dtype=np.float32)
    z = latent @ mix
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    walk = synthetic_walk(edges, n, frames, rng)
    q = z[walk] + noise * rng.standard_normal((frames, dim), dtype=np.float32) / np.sqrt(dim)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    t_data = time.perf_counter() - t0
    t0 = time.perf_counter()
    tm = TransitionModel.from_edges(n, edges[:, 0], edges[:, 1], hops=3)
    t_transition = time.perf_counter() - t0
    out: dict = {
        "vertices": n,
        "edges": int(edges.shape[0]),
        "mean_degree": 2.0 * edges.shape[0] / n,
        "dim": dim,
        "adjacency_nnz": int(tm.adjacency.nnz),
        "transition_nnz": int(tm.matrix.nnz),
        "transition_mb": (tm.matrix.data.nbytes + tm.matrix.indices.nbytes + tm.matrix.indptr.nbytes) / 2**20,
        "descriptors_mb": z.nbytes / 2**20,
        "data_s": t_data,
        "transition_build_s": t_transition,
        "modes": {},
    }
    modes = {
        "exact": (LocalizeConfig(), min(exact_frames, frames)),
        "shortlist": (LocalizeConfig(shortlist=shortlist), frames),
        "sparse": (LocalizeConfig(shortlist=shortlist, belief_support=support), frames),
    }
    estimates = {}
    for name, (cfg, nf) in modes.items():
        t0 = time.perf_counter()
        f = BPLFilter(tm, z, cfg)
        t_init = time.perf_counter() - t0
        lat = np.empty(nf)
        est = np.empty(nf, np.int64)
        for t in range(nf):
            t1 = time.perf_counter()
            r = f.update(q[t])
            lat[t] = (time.perf_counter() - t1) * 1e3
            est[t] = r.estimate
        estimates[name] = est
        warm = lat[5:] if nf > 10 else lat
        out["modes"][name] = {
            "frames": nf,
            "init_s": t_init,
            "mean_ms": float(warm.mean()),
            "median_ms": float(np.median(warm)),
            "p95_ms": float(np.percentile(warm, 95)),
            "accuracy": float((est == walk[:nf]).mean()),
        }
    ex = estimates["exact"]
    for name in ("shortlist", "sparse"):
        m = out["modes"][name]
        m["agreement_with_exact"] = float((estimates[name][: ex.size] == ex).mean())
        m["speedup_vs_exact"] = out["modes"]["exact"]["mean_ms"] / m["mean_ms"]
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["rss_after_imports_mb"] = rss_base
    grown = out["peak_rss_mb"] - rss_base - out["descriptors_mb"]
    out["rss_growth_minus_descriptors_kb_per_edge"] = grown * 1024 / out["edges"]
    return out


def _markdown(res: dict) -> str:
    lines = [
        "# BPL localization latency benchmark",
        "",
        f"- command: `{res['command']}`",
        f"- git commit: `{res['git_commit']}`",
        f"- machine: {res['machine']['cpu']}, {res['machine']['cores']} cores, {res['machine']['platform']}",
        f"- threads: BLAS/OpenMP pinned to {res['threads']}; load average at start {res['load_start']}, end {res['load_end']}"
        " (the machine is shared: other jobs inflate the numbers)",
        f"- wall time: {res['wall_s']:.1f} s",
        f"- settings: {res['dim']}-D descriptors, query noise {res['noise']}, K = 3, shortlist M = {res['shortlist']},"
        f" sparse belief S = {res['support']}, otherwise the `LocalizeConfig` defaults ({res['localize_defaults']['lambda_mode']}"
        f" lambda, {res['localize_defaults']['fusion']} fusion)",
        "",
        "Per-update latency (mean over frames after 5 warm-up frames; median and p95 in the JSON), accuracy = MAP vertex"
        " equals the walk's vertex, agreement = same MAP as the exact filter, speed-up = exact mean / mode mean.",
        "",
        "| vertices | edges | T nnz | mode | frames | mean ms | p95 ms | speed-up | accuracy | agreement | init s |",
        "|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["sizes"]:
        for name, m in r["modes"].items():
            lines.append(
                f"| {r['vertices']:,} | {r['edges']:,} | {r['transition_nnz']:,} | {name} | {m['frames']} | {m['mean_ms']:.3f} | "
                f"{m['p95_ms']:.3f} | {m.get('speedup_vs_exact', 1.0):.1f}x | {m['accuracy']:.3f} | "
                f"{m.get('agreement_with_exact', 1.0):.3f} | {m['init_s']:.2f} |"
            )
    lines += [
        "",
        "Memory (peak RSS of the size's own process, and its growth after the imports minus the N x D float32"
        " descriptors, per edge: flat across sizes = linear in edges):",
        "",
        "| vertices | edges | descriptors MB | T MB | RSS after imports MB | peak RSS MB | growth - descriptors, KB/edge | T build s |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["sizes"]:
        lines.append(
            f"| {r['vertices']:,} | {r['edges']:,} | {r['descriptors_mb']:.1f} | {r['transition_mb']:.1f} | "
            f"{r['rss_after_imports_mb']:.0f} | {r['peak_rss_mb']:.0f} | "
            f"{r['rss_growth_minus_descriptors_kb_per_edge']:.2f} | {r['transition_build_s']:.2f} |"
        )
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--exact-frames", type=int, default=200, help="frames for the (slow) exact mode")
    p.add_argument("--dim", type=int, default=512)
    p.add_argument("--shortlist", type=int, default=64)
    p.add_argument("--support", type=int, default=256)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=3.0, help="query noise (x unit-vector noise / sqrt(D))")
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "bench" / "localize")
    p.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        res = run_one(
            args.one, args.frames, args.dim, args.shortlist, args.support, args.exact_frames, args.seed, args.noise
        )
        print(json.dumps(res))
        return 0
    start = time.time()
    load_start = [round(x, 2) for x in os.getloadavg()]
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(args.threads)
    sizes = []
    for n in args.sizes:
        cmd = [
            sys.executable,
            __file__,
            "--one",
            str(n),
            "--frames",
            str(args.frames),
            "--exact-frames",
            str(args.exact_frames),
        ]
        cmd += [
            "--dim",
            str(args.dim),
            "--shortlist",
            str(args.shortlist),
            "--support",
            str(args.support),
            "--seed",
            str(args.seed),
        ]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        sizes.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(f"{n}: " + ", ".join(f"{k} {m['mean_ms']:.3f} ms" for k, m in sizes[-1]["modes"].items()), flush=True)
    sys.path.insert(0, str(ROOT))
    from pipeline.artifacts import git_commit
    from pipeline.config import LocalizeConfig, to_dict

    res = {
        "command": "python benchmarks/bench_localize.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "git_commit": git_commit(),
        "machine": _machine(),
        "threads": args.threads,
        "load_start": load_start,
        "load_end": [round(x, 2) for x in os.getloadavg()],
        "wall_s": time.time() - start,
        "dim": args.dim,
        "shortlist": args.shortlist,
        "support": args.support,
        "noise": args.noise,
        "localize_defaults": to_dict(LocalizeConfig()),
        "sizes": sizes,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(_markdown(res))
    print(f"wrote {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
