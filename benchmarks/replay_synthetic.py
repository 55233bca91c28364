"""Localization methods on synthetic graph worlds (no images): BPL variants vs baselines.

Each world is a loop or a grid with shortcuts, two map vertices per GT node, 30 % of the nodes
aliased to another node, and a noisy random walk (see ``pipeline.replay.sources.sim``). It is
written as a RUN + DATASET pair and replayed with the public ``pipeline.replay.localize.main`` (the
stream ships its query descriptors). Writes ``reports/localization/synthetic.{md,json}``.

    python benchmarks/replay_synthetic.py [--seeds 3] [--noise 2.2]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from pipeline.replay.baselines import DISTINCT_METHODS

ROOT = Path(__file__).resolve().parent.parent
METHODS = [m for m in DISTINCT_METHODS if not m.endswith("-verify")]  # differ from plain BPL; no photos to verify


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--noise", type=float, default=2.2, help="query noise (x unit-vector noise / sqrt(D))")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--kidnap", type=int, default=100, help="frame of a kidnap (-1: none)")
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "localization" / "synthetic")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import numpy as np
    import pandas as pd

    from pipeline.artifacts import git_commit, write_json
    from pipeline.config import LocalizeConfig
    from pipeline.replay.localize import main as localize
    from pipeline.replay.sources.sim import make_world, write_synthetic

    start = time.time()
    worlds = [("loop", 60, 0), ("grid", 8, 6)]
    per: dict[str, dict[str, list[float]]] = {m: {"acc": [], "hop": [], "prob": [], "rec": []} for m in METHODS}
    with tempfile.TemporaryDirectory() as tmp:
        for kind, size, shortcuts in worlds:
            for seed in range(args.seeds):
                w = make_world(
                    kind,
                    size=size,
                    steps=args.steps,
                    query_noise=args.noise,
                    seed=seed,
                    images_per_node=2,
                    shortcuts=shortcuts,
                    alias_share=0.3,
                    kidnap_at=args.kidnap,
                )
                run, ds = write_synthetic(w, Path(tmp) / f"{kind}-{seed}")
                if args.kidnap >= 0:
                    write_json(ds.stream("walk") / "kidnap.json", {"kidnap_frames": [args.kidnap]})
                for m in METHODS:
                    out = localize(LocalizeConfig(), run, ds.stream("walk"), method=m)
                    s = json.loads(out.with_suffix(".json").read_text())
                    per[m]["acc"].append(s["accuracy"])
                    per[m]["hop"].append(s["accuracy_within_1_hop"])
                    per[m]["prob"].append(float(pd.read_parquet(out, columns=["map_prob"]).map_prob.mean()))
                    rec = s["reconverge_frames"][0] if s["reconverge_frames"] else None
                    per[m]["rec"].append(np.nan if rec is None else rec)
    rows = [
        {
            "method": m,
            **{f"{k}_mean": float(np.nanmean(v)) for k, v in d.items()},
            "accuracy_std": float(np.std(d["acc"])),
        }
        for m, d in per.items()
    ]
    res = {
        "command": "python benchmarks/replay_synthetic.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "git_commit": git_commit(),
        "wall_s": time.time() - start,
        "worlds": [f"{k}-{s}" for k, s, _ in worlds],
        "seeds": args.seeds,
        "noise": args.noise,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    lines = [
        "# Localization on synthetic graph worlds",
        "",
        f"- command: `{res['command']}`",
        f"- git commit: `{res['git_commit']}`",
        f"- wall time: {res['wall_s']:.0f} s",
        f"- {2 * args.seeds} worlds (a 60-node loop and an 8 x 8 grid with 6 shortcuts, seeds 0..{args.seeds - 1}), 2 map"
        f" images per node, 30 % aliased nodes, {args.steps}-frame walks with query noise {args.noise}, a kidnap at"
        f" frame {args.kidnap}; accuracy at node level, mean over the worlds",
        "",
        "| method | accuracy | ± std | within 1 hop | mean MAP probability | frames to re-converge after the kidnap |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['acc_mean']:.3f} | {r['accuracy_std']:.3f} | {r['hop_mean']:.3f} | {r['prob_mean']:.3f} | "
            f"{r['rec_mean']:.1f} |"
        )
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
