"""Nightly archive builds (issue 30): what a grown or shrunk folder costs against a full build.

    .venv/bin/python -m benchmarks.bench_nightly --worlds data/nightly_bench/worlds [--base 2000]
        [--add 0.05] [--remove 0.02] [--preset fast] [--out reports/bench] [--work data/bench/nightly]

The photo archive is the union of the mapping images of several simulated worlds (``simulate ...
--out WORLDS/<name>``), copied into one plain folder ``WORK/photos/<world>/<file>``. A seeded
shuffle picks ``--base`` images for the first night; then, in the same invocation:

1. night 1, **full build**: ``pipeline build WORK/photos --out WORK/run --preset PRESET`` on a fresh RUN;
2. night 2, **+add**: ``round(add * base)`` new images are copied in, and the same command runs again;
3. night 3, **-remove**: ``round(remove * images)`` images are deleted, the same command again;
4. ``pipeline gc WORK/run``: the bytes the removed images held.

Each build is a child process (the way cron runs it); its wall time is measured around the process
(imports and model loading included) and the per-stage times come from ``RUN/history.parquet``.
The targets are ratios within this one invocation: night 2 costs at most 15 % of night 1's wall
time, night 3 at most 5 %. Writes ``OUT/nightly.json`` (every number) and ``OUT/nightly.md``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

STAGES = ["ingest", "features", "describe", "calibrate", "retrieve", "verify", "prune", "export"]
TARGET_ADD = 0.15  # night +add costs at most this share of the full build's wall time
TARGET_REMOVE = 0.05  # night -remove costs at most this share


def _cpu_model() -> str:
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _collect(worlds: Path) -> list[tuple[str, Path]]:
    """(relative name, source file) of every mapping image of every world under ``worlds``."""
    out = []
    for world in sorted(p for p in worlds.iterdir() if (p / "images").is_dir()):
        for f in sorted((world / "images").rglob("*.jpg")):
            out.append((f"{world.name}/{f.relative_to(world / 'images').as_posix()}", f))
    return out


def _build(photos: Path, run: Path, preset: str, log: Path) -> float:
    cmd = [sys.executable, "-m", "pipeline", "build", str(photos), "-q", "--log-file", str(log)]
    cmd += ["--out", str(run), "--preset", preset]
    env = dict(os.environ, PIPELINE_NO_PROGRESS="1", PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"build failed ({res.returncode}): {res.stderr[-2000:]}")
    return wall


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--worlds", type=Path, default=ROOT / "data" / "nightly_bench" / "worlds")
    ap.add_argument("--base", type=int, default=2000, help="images of the first night")
    ap.add_argument("--add", type=float, default=0.05, help="share of base added on night 2")
    ap.add_argument("--remove", type=float, default=0.02, help="share of images removed on night 3")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench")
    ap.add_argument("--work", type=Path, default=ROOT / "data" / "bench" / "nightly")
    ap.add_argument("--commit", help="commit to record (default: git rev-parse of this checkout)")
    args = ap.parse_args(argv)

    from pipeline.artifacts import RunLayout, git_commit
    from pipeline.mapping import history

    started = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    t_all = time.perf_counter()
    pool = _collect(args.worlds)
    random.Random(args.seed).shuffle(pool)
    n_add = round(args.add * args.base)
    if len(pool) < args.base + n_add:
        raise SystemExit(f"{args.worlds} holds {len(pool)} images; need {args.base + n_add}")
    base, extra = pool[: args.base], pool[args.base : args.base + n_add]
    if args.work.exists():
        shutil.rmtree(args.work)
    photos, run_dir = args.work / "photos", args.work / "run"

    def put(items: list[tuple[str, Path]]) -> None:
        for name, src in items:
            dst = photos / name
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)

    nights: list[dict[str, Any]] = []

    def night(label: str) -> None:
        wall = _build(photos, run_dir, args.preset, args.work / f"{label}.log")
        row = history.read(RunLayout(run_dir))[-1]
        nights.append({"night": label, "process_wall_s": round(wall, 2), **row})
        print(f"{label}: {wall:.1f} s, {row['images']} images, stages {row['stage_seconds']}", flush=True)

    put(base)
    night("full")
    put(extra)
    night(f"+{n_add}")
    current = base + extra
    n_remove = round(args.remove * len(current))
    for name, _ in random.Random(args.seed + 1).sample(current, n_remove):
        (photos / name).unlink()
    night(f"-{n_remove}")
    env = dict(os.environ, PIPELINE_NO_PROGRESS="1", PYTHONPATH=str(ROOT))
    gc_out = subprocess.run(
        [sys.executable, "-m", "pipeline", "gc", str(run_dir), "-q"], env=env, capture_output=True, text=True
    ).stdout.strip()

    full = nights[0]["process_wall_s"]
    ratios = {n["night"]: round(n["process_wall_s"] / full, 4) for n in nights[1:]}
    targets = {nights[1]["night"]: TARGET_ADD, nights[2]["night"]: TARGET_REMOVE}
    out = {
        "command": "python -m benchmarks.bench_nightly " + " ".join(argv if argv is not None else sys.argv[1:]),
        "git_commit": args.commit or git_commit(),
        "machine": {"cpu": _cpu_model(), "cpus": os.cpu_count(), "load_avg_at_end": os.getloadavg()},
        "started": started,
        "bench_wall_s": round(time.perf_counter() - t_all, 1),
        "preset": args.preset,
        "base_images": args.base,
        "added": n_add,
        "removed": n_remove,
        "nights": nights,
        "ratios_to_full": ratios,
        "targets": targets,
        "gc": gc_out,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "nightly.json").write_text(json.dumps(out, indent=2, default=str) + "\n")
    (args.out / "nightly.md").write_text(_markdown(out))
    print((args.out / "nightly.md").read_text())
    return 0


def _markdown(o: dict[str, Any]) -> str:
    lines = [
        "# Nightly archive builds (issue 30)",
        "",
        f"`{o['command']}` at commit `{o['git_commit']}`, {o['started']}; machine: {o['machine']['cpu']}, "
        f"{o['machine']['cpus']} cores, shared with other jobs (load average at the end "
        f"{', '.join(f'{v:.1f}' for v in o['machine']['load_avg_at_end'])}); whole benchmark {o['bench_wall_s']:.0f} s.",
        "",
        f"Preset `{o['preset']}`; a plain folder of {o['base_images']} simulated images (several worlds, 320 x 240), "
        f"then +{o['added']} new images, then -{o['removed']} removed, each night one `pipeline build` child process "
        "on the same RUN. Wall = the whole process (imports, model loading); stages from `RUN/history.parquet`.",
        "",
        "| night | images | added | removed | pairs matched | pairs reused | calibration | wall s | share of full | "
        + " | ".join(STAGES)
        + " |",
        "|---|---:|---:|---:|---:|---:|---|---:|---:|" + "---:|" * len(STAGES),
    ]
    full = o["nights"][0]["process_wall_s"]
    for n in o["nights"]:
        st = n["stage_seconds"]
        lines.append(
            f"| {n['night']} | {n['images']} | {n['added']} | {n['removed']} | {n['pairs_verified']} | "
            f"{n['pairs_reused']} | {n['calibration']} | {n['process_wall_s']:.1f} | {n['process_wall_s'] / full:.1%} | "
            + " | ".join(f"{st.get(s, 0):.1f}" for s in STAGES)
            + " |"
        )
    lines += ["", "Targets (ratios of this one run):", ""]
    for label, target in o["targets"].items():
        r = o["ratios_to_full"][label]
        verdict = "met" if r <= target else "NOT met"
        lines.append(f"- night {label}: {r:.1%} of the full build (target <= {target:.0%}): {verdict}")
    lines += ["", f"Disk reclaimed afterwards: `{o['gc']}`", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
