"""How far could a perfect prior carry the BPL filter? An analysis, not a test.

For every step t >= 1 of each stream the filter's belief is reset to the truth of frame t-1
(uniform over the map vertices of its true node), one update with frame t follows, and the MAP
estimate is classified: the true node, a GT neighbour of it (one hop off), or farther. This is the
best the prediction step can do for the likelihood of that frame under the method's transition,
fusion and likelihood; where it is well below 1, no better belief tracking helps, only a better
likelihood (descriptor) does. The last column scores the same likelihood on its own (single-frame
VPR with the same descriptor distance and, for a ``-verify`` method, the same verified bonus): where
the oracle is not above it, no belief of this filter can put it above single-frame retrieval. Queries come from the replay's cache (or are encoded, slowly).

    .venv/bin/python scripts/oracle_prior.py RUN [RUN ...] --streams 'path*' \
        --conditions clean,rot+crop --method bpl [--set query_pyramid=2]

RUN is a map run whose dataset holds the streams (``pipeline localize`` finds it the same way);
prints the command, commit and machine, then one Markdown row per condition: steps, the filter's
accuracy with its own belief and with the perfect prior (one hop off, farther), and the same
likelihood on its own, all on the same steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from pipeline.artifacts import RunLayout, git_commit
from pipeline.config import LocalizeConfig, from_dict
from pipeline.replay import driver, mapdata, metrics
from pipeline.replay.baselines import VPRLocalizer, make_localizer
from pipeline.replay.bpl import Bonus
from pipeline.replay.verified import nearest_candidates, verified_bonus
from pipeline.report import machine_info
from pipeline.sim.perturb import CONDITIONS


def _bonuses(inp: driver.ReplayInputs, stream_dir: Path, condition: str) -> list[Bonus | None]:
    """Per frame, the verified likelihood's bonus of a ``-verify`` method (None for the others);
    the counts come from the run's cache when a replay has computed them."""
    cfg, md = inp.cfg, inp.map
    if cfg.verify_top <= 0:
        return [None] * len(inp.queries)
    cand = nearest_candidates(inp.queries, md, cfg.verify_top, cfg.distance)
    gain, _ = verified_bonus(md, stream_dir, inp.stream["file"], condition, cfg, cand)
    return [(cand[t], gain[t]) for t in range(len(cand))]


def _grade(est: int, now: set[int], md: mapdata.MapData) -> int:
    if est in now:
        return 0
    return 1 if any(est in md.gt_adjacency.get(v, set()) for v in now) else 2


def oracle_steps(
    run: RunLayout, stream_dir: Path, condition: str, method: str, cfg: LocalizeConfig
) -> list[tuple[int, int, int]]:
    """Per step t >= 1, (the filter with its own belief, the filter with the perfect prior, the
    same likelihood on its own), each 0 = correct, 1 = one GT hop off, 2 = farther (steps
    without truth left out)."""
    inp = driver.replay_inputs(cfg, run, stream_dir, condition, method)
    md, queries = inp.map, inp.queries
    flt = make_localizer(method, inp.cfg, md)
    single = VPRLocalizer(md.descriptors, inp.cfg)
    bonuses = _bonuses(inp, stream_dir, condition)
    truth = metrics.truth_sets(inp.true_node, inp.valid)
    flt.reset()
    own = [int(md.vertex_node[flt.update(q, b).estimate]) for q, b in zip(queries, bonuses, strict=True)]
    out = []
    for t in range(1, len(queries)):
        prev, now = inp.true_node[t - 1], truth[t]
        if prev is None or not now:
            continue
        belief = (md.vertex_node == int(prev)).astype(np.float64)
        if belief.sum() == 0:
            continue
        flt.reset(belief / belief.sum())
        est = int(md.vertex_node[flt.update(queries[t], bonuses[t]).estimate])
        alone = int(md.vertex_node[single.update(queries[t], bonuses[t]).estimate])
        out.append((_grade(own[t], now, md), _grade(est, now, md), _grade(alone, now, md)))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN")
    p.add_argument("--streams", default="path*", help="glob of stream folders in each run's dataset")
    p.add_argument("--conditions", default=",".join(CONDITIONS))
    p.add_argument("--method", default="bpl", help="a BPL method name (bpl, bpl-k1, bpl-pyr2, bpl-verify, ...)")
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
    start = time.perf_counter()
    m = machine_info()
    print(f"- command: `python scripts/oracle_prior.py {shlex.join(argv if argv is not None else sys.argv[1:])}`")
    print(f"- git commit: `{git_commit()}`")
    print(f"- machine: {m['nproc']} cores ({m['cpu'] or m['platform']}), {m['ram_gib']} GiB RAM")
    print(f"- method {args.method}, overrides {values or 'none'}; the perfect prior: the belief reset to the")
    print("  true node of frame t-1 before the update with frame t\n")
    print(
        "| condition | steps | BPL, own belief | BPL, perfect prior at t-1 | one GT hop off | farther "
        "| the same likelihood alone (single frame) |"
    )
    print("|---|---|---|---|---|---|---|")
    for cond in args.conditions.split(","):
        steps: list[tuple[int, int, int]] = []
        for run_dir in args.runs:
            run = RunLayout(run_dir)
            ds = mapdata.dataset_for(run, None)
            if ds is None:
                print(f"error: {run_dir}: no dataset with streams found for this run", file=sys.stderr)
                return 2
            for sd in sorted(ds.root.glob(f"streams/{args.streams}")):
                steps += oracle_steps(run, sd, cond, args.method, cfg)
        grades = np.asarray(steps, dtype=int).reshape(-1, 3)
        own, alone = (float(np.mean(grades[:, k] == 0)) if len(grades) else 0.0 for k in (0, 2))
        a = np.bincount(grades[:, 1], minlength=3) / max(len(grades), 1)
        print(f"| {cond} | {len(grades)} | {own:.3f} | {a[0]:.3f} | {a[1]:.3f} | {a[2]:.3f} | {alone:.3f} |")
    print(f"\nwall time {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
