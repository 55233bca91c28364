"""``make demo``: the main job end to end on a small generated world.

simulate (small home world) -> build (all RAVEL stages) -> evaluate against the world's ground
truth -> localize one recorded stream with BPL -> print where everything is. Re-running reuses
what is already there (every stage is resumable).
"""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

from pipeline.artifacts import DatasetLayout, RunLayout, read_json
from pipeline.config import EvaluateConfig, LocalizeConfig, SimConfig, build_config

__all__ = ["DEMO_SIM", "main"]

log = logging.getLogger(__name__)

# Small enough for < 10 minutes on 2 cores, large enough to have rooms, doors and a loop.
DEMO_SIM = SimConfig(width=320, height=240, scale=0.5, streams=1, stream_frames=100)


def main(out: Path, scene: str = "home-0", preset: str = "fast", fresh: bool = False) -> int:
    from pipeline.mapping import build

    t0 = time.perf_counter()
    out = Path(out)
    if fresh and out.exists():
        shutil.rmtree(out)
    world = DatasetLayout(out / "world")
    run = RunLayout(out / "run")

    print(f"[1/4] simulate {scene} -> {world.root}")
    if not world.images.is_file():
        from pipeline.sim.dataset import main as simulate

        simulate(DEMO_SIM, scene, world.root)
    else:
        print("      (world already generated)")

    print(f"[2/4] build the map (preset {preset}) -> {run.root}")
    cfg = build_config(preset, {"verify": {"workers": 2}})
    build.main(cfg, world.root, run.root)
    build.print_summary(run)

    print(f"[3/4] evaluate against the world's ground truth -> {run.evaluation}")
    from pipeline.evaluate import main as evaluate

    evaluate(EvaluateConfig(), run, world)
    ev = read_json(run.evaluation)
    for level in ("image", "node"):
        m = ev.get(level, {})
        if m:
            print(
                f"      {level:5s} level: P={m['precision']:.3f} R={m['recall']:.3f} "
                f"F1={m['f1']:.3f} Acc={m['accuracy']:.4f}"
            )

    streams = world.stream_names()
    if streams:
        print(f"[4/4] localize stream '{streams[0]}' with BPL -> {run.localization_dir}")
        from pipeline.replay.localize import main as localize

        loc_out = localize(LocalizeConfig(), run, world.stream(streams[0]))
        summary_path = Path(loc_out).with_suffix(".json")
        if summary_path.is_file():
            s = read_json(summary_path)
            print(
                f"      accuracy={s.get('accuracy'):.3f} within 1 hop={s.get('accuracy_within_1_hop'):.3f} "
                f"on difficult frames={s.get('accuracy_difficult'):.3f} ({s.get('frames')} frames)"
            )
    else:
        print("[4/4] the world has no recorded streams; localization skipped")

    print(f"demo finished in {time.perf_counter() - t0:.0f} s; inspect the map with:")
    print(f"  .venv/bin/python -m pipeline inspect {run.root}")
    return 0
