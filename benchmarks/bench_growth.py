"""Growth curve of a fresh `fast` build (issue 31): time and peak memory per stage at 1,000 / 2,000 / 5,000 images.

    .venv/bin/python -m benchmarks.bench_growth --worlds data/growth_bench/worlds [--sizes 1000,2000,5000]
        [--preset fast] [--out reports/bench] [--work data/bench/growth]

The collection is the union of the mapping images of several simulated worlds (``pipeline simulate
--scene ... --out WORLDS/<name>``; the same pool as :mod:`benchmarks.bench_nightly`), shuffled with a
seed; size N takes the first N, so each size contains the smaller ones. For every size, in one
invocation, a plain folder of those N images gets a **fresh** ``pipeline build FOLDER --out RUN
--preset PRESET`` in a child process (empty RUN, no feature cache: every image is extracted, every
pair matched).

Measured per size: the process's wall time (imports and model loading included); per stage its wall
time (``RUN/run.json``) and the peak RSS of the build's process tree while the stage ran (psutil,
sampled every 0.2 s; a sample belongs to the stage whose ``[finished_at - wall_time_s,
finished_at]`` window holds it: ``finished_at`` has one-second resolution, so a stage shorter than a
second may show the neighbouring stage's memory); pairs verified; the map's edges and components.
Writes ``OUT/growth.json`` (every number) and ``OUT/growth.md``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import random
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

from benchmarks.bench_mapping import SAMPLE_INTERVAL_S, STAGE_ORDER, _tree_rss, machine_info  # noqa: E402
from benchmarks.bench_nightly import _collect  # noqa: E402


def build_with_timeline(photos: Path, run: Path, preset: str, log: Path) -> dict[str, Any]:
    """A fresh build in a child process: wall time, peak tree RSS, and (unix time, RSS bytes) samples."""
    import psutil

    cmd = [sys.executable, "-m", "pipeline", "build", str(photos), "-q", "--log-file", str(log)]
    cmd += ["--out", str(run), "--preset", preset]
    env = dict(os.environ, PIPELINE_NO_PROGRESS="1", PYTHONPATH=str(ROOT))
    samples: list[tuple[float, int]] = []
    t0 = time.perf_counter()
    child = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()

    def sample() -> None:
        try:
            proc = psutil.Process(child.pid)
        except psutil.Error:
            return
        while not stop.is_set():
            samples.append((time.time(), _tree_rss(proc)))
            stop.wait(SAMPLE_INTERVAL_S)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    _, err = child.communicate()
    wall = time.perf_counter() - t0
    stop.set()
    sampler.join()
    if child.returncode != 0:
        raise SystemExit(f"build of {photos} failed ({child.returncode}): {err[-2000:]}")
    return {"process_wall_s": round(wall, 2), "samples": samples}


def stage_peaks(run_json: dict[str, Any], samples: list[tuple[float, int]]) -> dict[str, dict[str, float]]:
    """Per stage: wall s (run.json) and the peak tree RSS (MiB) of the samples inside its window."""
    out: dict[str, dict[str, float]] = {}
    for name in STAGE_ORDER:
        st = run_json.get("stages", {}).get(name)
        if not st or "finished_at" not in st:
            continue
        end = _dt.datetime.strptime(st["finished_at"], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=_dt.UTC).timestamp()
        begin = end - float(st["wall_time_s"])
        inside = [rss for t, rss in samples if begin - 1.0 <= t <= end + 1.0]  # finished_at is whole seconds
        out[name] = {
            "seconds": round(float(st["wall_time_s"]), 2),
            "peak_rss_mib": round(max(inside) / 2**20, 1) if inside else float("nan"),
        }
    return out


def measure(n: int, items: list[tuple[str, Path]], work: Path, preset: str) -> dict[str, Any]:
    """Copy ``items`` into a fresh folder, build it, and return the size's row."""
    from pipeline.artifacts import RunLayout, read_json, read_table

    photos, run = work / f"photos-{n}", work / f"run-{n}"
    for p in (photos, run):
        if p.exists():
            shutil.rmtree(p)
    for name, src in items:
        dst = photos / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
    res = build_with_timeline(photos, run, preset, work / f"build-{n}.log")
    lay = RunLayout(run)
    info = read_json(lay.run_json)
    stats = read_json(lay.graph_stats)
    images = read_table(lay.images, "images").to_pandas()
    verified = read_table(lay.verified, "verified").num_rows
    stages = stage_peaks(info, res["samples"])
    peak = max((rss for _, rss in res["samples"]), default=0)
    row = {
        "images": n,
        "images_ok": int((images["status"] == "ok").sum()),
        "process_wall_s": res["process_wall_s"],
        "peak_tree_rss_mib": round(peak / 2**20, 1),
        "stages": stages,
        "verified_pairs": int(verified),
        "edges": int(stats["edges"]),
        "components": int(stats["components"]),
        "largest_component": int(stats["largest_component"]),
    }
    shutil.rmtree(photos)  # the copies; the RUN stays for inspection until --work is removed
    return row


def render(o: dict[str, Any]) -> str:
    m = o["machine"]
    lines = [
        "# Growth curve of a fresh build (issue 31)",
        "",
        f"`{o['command']}` at commit `{o['git_commit']}`, {o['started']}; machine: {m['cpu_model']}, {m['nproc']} "
        f"cores, {m['ram_gib']} GiB RAM (load average at the start {o['load_start']}, at the end {o['load_end']}); "
        f"whole benchmark {o['bench_wall_s']:.0f} s.",
        "",
        f"Preset `{o['preset']}`; each size a fresh RUN over the first N of a seeded shuffle of "
        f"{o['pool_images']:,} simulated images (320 x 240, worlds: {', '.join(o['worlds'])}), no feature "
        "cache. Wall = the build process (imports, model loading); stage times from `RUN/run.json`; peak = "
        "the process tree's RSS sampled every 0.2 s (whole build, and inside each stage's window).",
        "",
        "| images | wall s | s / image | peak RSS MiB | verified pairs | edges | components | largest |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in o["sizes"]:
        lines.append(
            f"| {r['images']:,} | {r['process_wall_s']:.0f} | {r['process_wall_s'] / r['images']:.3f} | "
            f"{r['peak_tree_rss_mib']:.0f} | {r['verified_pairs']:,} | {r['edges']:,} | {r['components']} | "
            f"{r['largest_component']:,} |"
        )
    lines += ["", "Per stage, wall s / peak RSS MiB:", ""]
    lines += ["| stage | " + " | ".join(f"{r['images']:,}" for r in o["sizes"]) + " |"]
    lines += ["|---|" + "---:|" * len(o["sizes"])]
    for name in STAGE_ORDER:
        cells = []
        for r in o["sizes"]:
            s = r["stages"].get(name)
            cells.append(f"{s['seconds']:.1f} / {s['peak_rss_mib']:.0f}" if s else "—")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    first = o["sizes"][0]
    lines += ["", "Growth against the smallest size (x images -> x wall):", ""]
    for r in o["sizes"][1:]:
        lines.append(
            f"- {r['images']:,} images: x{r['images'] / first['images']:.1f} images -> "
            f"x{r['process_wall_s'] / first['process_wall_s']:.2f} wall, "
            f"x{r['peak_tree_rss_mib'] / max(first['peak_tree_rss_mib'], 1e-9):.2f} peak memory"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worlds", type=Path, default=ROOT / "data" / "growth_bench" / "worlds")
    ap.add_argument("--sizes", default="1000,2000,5000", help="comma-separated collection sizes")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench")
    ap.add_argument("--work", type=Path, default=ROOT / "data" / "bench" / "growth")
    ap.add_argument("--commit", help="commit to record (default: git rev-parse of this checkout)")
    args = ap.parse_args(argv)
    from pipeline.artifacts import git_commit

    sizes = sorted(int(s) for s in args.sizes.split(",") if s)
    pool = _collect(args.worlds)
    if len(pool) < sizes[-1]:
        raise SystemExit(f"{args.worlds} holds {len(pool)} images; the largest size needs {sizes[-1]}")
    random.Random(args.seed).shuffle(pool)
    args.work.mkdir(parents=True, exist_ok=True)
    o: dict[str, Any] = {
        "command": "python -m benchmarks.bench_growth " + " ".join(argv if argv is not None else sys.argv[1:]),
        "git_commit": args.commit or git_commit(),
        "machine": machine_info(),
        "started": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "load_start": " ".join(f"{v:.2f}" for v in os.getloadavg()),
        "preset": args.preset,
        "pool_images": len(pool),
        "worlds": sorted({name.split("/", 1)[0] for name, _ in pool}),
        "sizes": [],
    }
    t_all = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    for n in sizes:
        row = measure(n, pool[:n], args.work, args.preset)
        o["sizes"].append(row)
        print(json.dumps(row), flush=True)
        o["bench_wall_s"] = round(time.perf_counter() - t_all, 1)
        o["load_end"] = " ".join(f"{v:.2f}" for v in os.getloadavg())
        (args.out / "growth.json").write_text(json.dumps(o, indent=2) + "\n")  # saved after every size
        (args.out / "growth.md").write_text(render(o))
    print((args.out / "growth.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
