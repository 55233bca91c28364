"""Probe: recall and cost of FAISS IVF settings on the planted descriptors of bench_scale (issue 31; not a test).

    python benchmarks/ann_probe.py --n 1000000 --spec IVF4000,Flat --train-per-list 32 --nprobe 4,8,16,32
    python benchmarks/ann_probe.py --n 1000000 --spec IVF1000,SQ8

Builds the index over ``n`` planted 256-D descriptors (:func:`benchmarks.bench_scale.planted_descriptors`,
the same data and seed as the scale benchmark), searches ``--queries`` seeded rows for the 17
neighbours retrieval asks for (cap 8 + the query + the superset margin 8) and reports, per nprobe,
the search time per query (and what all N queries would cost at that rate) and the recall of each
query's 9 exact nearest rows (itself and its 8 nearest, from a flat search) among the 17 hits.
Prints one line per setting; the numbers in reports/bench/scale.md name the command.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.bench_scale import planted_descriptors


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--spec", default="IVF4000,Flat", help="faiss index_factory string (an IVF index)")
    ap.add_argument("--train-per-list", type=int, default=64, help="training rows per inverted list")
    ap.add_argument("--nprobe", default="8,16,32")
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import faiss

    faiss.omp_set_num_threads(args.threads)
    x = planted_descriptors(args.n, 256, 1000, 0.9, 0.5, 0)
    rng = np.random.default_rng(0)
    q = np.sort(rng.choice(args.n, args.queries, replace=False))
    flat = faiss.IndexFlatL2(256)
    flat.add(x)
    _, exact = flat.search(x[q], 9)
    del flat
    t = time.perf_counter()
    index = faiss.index_factory(256, args.spec)
    ivf = faiss.extract_index_ivf(index)
    train = np.sort(rng.choice(args.n, min(args.n, args.train_per_list * ivf.nlist), replace=False))
    index.train(x[train])
    index.add(x)
    print(f"{args.spec} over {args.n:,}: built in {time.perf_counter() - t:.1f} s", flush=True)
    for nprobe in (int(v) for v in args.nprobe.split(",")):
        ivf.nprobe = nprobe
        t = time.perf_counter()
        _, hits = index.search(x[q], 17)
        per = (time.perf_counter() - t) / len(q)
        recall = float(np.mean([len(set(exact[k]) & set(hits[k])) / 9 for k in range(len(q))]))
        print(
            f"  nprobe {nprobe}: {per * 1e3:.3f} ms / query ({per * args.n:.0f} s for all {args.n:,}); recall {recall:.4f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
