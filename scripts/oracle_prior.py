"""How far could a perfect prior carry the BPL filter? An analysis, not a test.

For every step t >= 1 of each stream the filter's belief is reset to the truth of frame t-1
(uniform over the map vertices of its true node), one update with frame t follows, and the MAP
estimate is classified: the true node, a GT neighbour of it (one hop off), or farther. This is the
best the prediction step can do for the likelihood of that frame under the method's transition,
fusion and likelihood; where it is well below 1, no better belief tracking helps, only a better
likelihood (descriptor) does. Queries come from the replay's cache (or are encoded, slowly).

    .venv/bin/python scripts/oracle_prior.py RUN [RUN ...] --streams 'path*' \
        --conditions clean,rot+crop --method bpl [--set query_pyramid=2]

RUN is a map run whose dataset holds the streams (``pipeline localize`` finds it the same way);
prints one Markdown row per condition: steps, oracle accuracy, one hop off, farther.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

import numpy as np

from pipeline import localize as loc
from pipeline.artifacts import RunLayout
from pipeline.config import LocalizeConfig, from_dict
from pipeline.perturb import CONDITIONS
from pipeline.replay import metrics
from pipeline.replay.baselines import make_localizer


def oracle_steps(run: RunLayout, stream_dir: Path, condition: str, method: str, cfg: LocalizeConfig) -> list[int]:
    """Per step t >= 1: 0 = correct, 1 = one GT hop off, 2 = farther (steps without truth left out)."""
    inp = loc.replay_inputs(cfg, run, stream_dir, condition, method)
    md, queries = inp.map, inp.queries
    flt = make_localizer(method, inp.cfg, md)
    truth = metrics.truth_sets(inp.true_node, inp.valid)
    out = []
    for t in range(1, len(queries)):
        prev, now = inp.true_node[t - 1], truth[t]
        if prev is None or not now:
            continue
        belief = (md.vertex_node == int(prev)).astype(np.float64)
        if belief.sum() == 0:
            continue
        flt.reset(belief / belief.sum())
        est = int(md.vertex_node[flt.update(queries[t]).estimate])
        if est in now:
            out.append(0)
        elif any(est in md.gt_adjacency.get(v, set()) for v in now):
            out.append(1)
        else:
            out.append(2)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN")
    p.add_argument("--streams", default="path*", help="glob of stream folders in each run's dataset")
    p.add_argument("--conditions", default=",".join(CONDITIONS))
    p.add_argument("--method", default="bpl", help="a BPL method name (bpl, bpl-k1, bpl-pyr2, ...)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="LocalizeConfig override")
    args = p.parse_args(argv)
    logging.disable(logging.WARNING)
    if not args.method.startswith("bpl"):
        p.error("the oracle prior needs a filter: --method bpl...")
    defaults, values = LocalizeConfig(), {}
    for item in args.set:
        key, _, val = item.partition("=")
        if key not in {f.name for f in dataclasses.fields(LocalizeConfig)}:
            p.error(f"unknown LocalizeConfig field '{key}'")
        values[key] = type(getattr(defaults, key))(val)
    cfg = from_dict(LocalizeConfig, values, "localize")
    print(f"method {args.method}, overrides {values or 'none'}; belief reset to the true node of frame t-1\n")
    print("| condition | steps | oracle accuracy | one GT hop off | farther |")
    print("|---|---|---|---|---|")
    for cond in args.conditions.split(","):
        steps: list[int] = []
        for run_dir in args.runs:
            run = RunLayout(run_dir)
            ds = loc._dataset_for(run, None)
            if ds is None:
                print(f"error: {run_dir}: no dataset with streams found for this run", file=sys.stderr)
                return 2
            for sd in sorted(ds.root.glob(f"streams/{args.streams}")):
                steps += oracle_steps(run, sd, cond, args.method, cfg)
        a = np.bincount(np.asarray(steps, dtype=int), minlength=3) / max(len(steps), 1)
        print(f"| {cond} | {len(steps)} | {a[0]:.3f} | {a[1]:.3f} | {a[2]:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
