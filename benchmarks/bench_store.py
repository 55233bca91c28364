"""Benchmark: the local-feature store's size and speed, packed Arrow shards against one .npz per image.

N synthetic images of M keypoints with D-dimensional unit descriptors (default 1,000 x 1,024 x
128, ALIKED's shape at the default settings) are written into

- ``npz``: the layout before features version 2, one ``np.savez`` (float32) per image in
  ``<sha[:2]>/<sha>.npz`` (reproduced here as the baseline: the code no longer writes it);
- ``packed``: :class:`pipeline.mapping.features.store.FeatureStore` inside ``batch()``, Arrow IPC
  shards of 256 images with float16 descriptors;

then every image is read once in a random order (one image at a time, as verification and export
read them). Reported per layout: bytes per image, files per 1,000 images, write and read time per
image, and the packed/npz ratios. Size is exact for any content of that shape; the times depend
on the disk and the machine's load, so compare the two layouts of one run, not runs.

    python benchmarks/bench_store.py                    # writes reports/bench/store.{md,json}
    python benchmarks/bench_store.py --images 200 --out /tmp/bench
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.bench_localize import _machine  # noqa: E402
from pipeline.artifacts import git_commit  # noqa: E402
from pipeline.mapping.features.store import SHARD_IMAGES, FeatureStore, LocalFeatures  # noqa: E402


def _features(rng: np.random.Generator, m: int, dim: int) -> LocalFeatures:
    d = rng.normal(size=(m, dim)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    kp = rng.uniform(0, 1024, size=(m, 2)).astype(np.float32)
    return LocalFeatures(kp, rng.uniform(size=m).astype(np.float32), d, (1024, 768), (640, 480), "aliked")


def _npz_write(root: Path, sha: str, f: LocalFeatures) -> None:
    path = root / sha[:2] / f"{sha}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        keypoints=f.keypoints,
        scores=f.scores,
        descriptors=f.descriptors,
        image_size=np.asarray(f.image_size, np.int32),
        feature_size=np.asarray(f.feature_size, np.int32),
        extractor=np.asarray(f.extractor),
    )


def _npz_read(root: Path, sha: str) -> np.ndarray:
    with np.load(root / sha[:2] / f"{sha}.npz", allow_pickle=False) as z:
        return z["descriptors"]


def _tree(root: Path) -> tuple[int, int]:
    files = [p for p in root.rglob("*") if p.is_file()]
    return len(files), sum(p.stat().st_size for p in files)


def run(images: int, keypoints: int, dim: int, seed: int, work: Path) -> dict:
    rng = np.random.default_rng(seed)
    shas = [f"{k:064x}" for k in rng.permutation(10 * images)[:images]]
    feats = [_features(rng, keypoints, dim) for _ in range(min(images, 64))]  # content reused: size is shape-bound
    out: dict = {}
    warm = work / "warm-up"  # first use imports pyarrow's and numpy's writers: keep that out of the times
    FeatureStore(warm, "cfg").write("0" * 64, feats[0])
    _npz_write(warm, "0" * 64, feats[0])
    shutil.rmtree(warm)
    for layout in ("npz", "packed"):
        root = work / layout
        store = FeatureStore(root, "cfg")
        t0 = time.perf_counter()
        if layout == "npz":
            for k, sha in enumerate(shas):
                _npz_write(root, sha, feats[k % len(feats)])
        else:
            with store.batch():
                for k, sha in enumerate(shas):
                    store.write(sha, feats[k % len(feats)])
        write_s = time.perf_counter() - t0
        os.sync()
        files, size = _tree(root)
        order = rng.permutation(images)
        reader = FeatureStore(root, "cfg")
        t0 = time.perf_counter()
        for k in order:
            d = _npz_read(root, shas[k]) if layout == "npz" else reader.read(shas[k]).descriptors
            assert d.shape == (keypoints, dim)
        read_s = time.perf_counter() - t0
        out[layout] = {
            "bytes_per_image": size / images,
            "files_per_1000_images": files * 1000 / images,
            "write_ms_per_image": 1e3 * write_s / images,
            "read_ms_per_image": 1e3 * read_s / images,
        }
        shutil.rmtree(root)
    out["ratio"] = {k: out["packed"][k] / out["npz"][k] for k in out["npz"]}
    return out


def write_report(res: dict, out: Path) -> None:
    a, b, r = res["npz"], res["packed"], res["ratio"]
    rows = [
        ("bytes per image", f"{a['bytes_per_image'] / 1024:.1f} KiB", f"{b['bytes_per_image'] / 1024:.1f} KiB"),
        ("files per 1,000 images", f"{a['files_per_1000_images']:.0f}", f"{b['files_per_1000_images']:.1f}"),
        ("write, per image", f"{a['write_ms_per_image']:.2f} ms", f"{b['write_ms_per_image']:.2f} ms"),
        ("read one image, per image", f"{a['read_ms_per_image']:.2f} ms", f"{b['read_ms_per_image']:.2f} ms"),
    ]
    keys = ["bytes_per_image", "files_per_1000_images", "write_ms_per_image", "read_ms_per_image"]
    lines = [
        "# Local-feature store: packed Arrow shards vs one .npz per image",
        "",
        f"{res['images']} synthetic images x {res['keypoints']} keypoints x {res['dim']}-D descriptors "
        f"(ALIKED's shape at the default 1,024 keypoints), written then read back one image at a time in "
        f"a random order. `npz` is the layout before features version 2 (float32, one file per image); "
        f"`packed` is today's store (Arrow IPC shards of {SHARD_IMAGES} images, float16 descriptors; "
        "pipeline/mapping/features/store.py). Sizes are exact for this shape; times are of this run "
        "(compare the two columns, not runs).",
        "",
        "| | npz (before) | packed (now) | packed / npz |",
        "|---|---|---|---|",
        *[f"| {n} | {x} | {y} | {r[k]:.2f} |" for (n, x, y), k in zip(rows, keys)],
        "",
        f"Targets (issue #31): <= 300 KB per image at 1,024 keypoints: "
        f"{'met' if b['bytes_per_image'] <= 300_000 else 'NOT met'} ({b['bytes_per_image'] / 1000:.0f} kB); "
        f"<= 10 files per 1,000 images: {'met' if b['files_per_1000_images'] <= 10 else 'NOT met'} "
        f"({b['files_per_1000_images']:.1f}).",
        "",
        f"- command: `{res['command']}`",
        f"- git commit: `{res['git_commit']}`",
        f"- machine: {res['machine']['cpu']}, {res['machine']['cores']} cores, {res['machine']['platform']}",
        f"- wall time: {res['wall_s']:.1f} s",
        "",
    ]
    out.mkdir(parents=True, exist_ok=True)
    (out / "store.md").write_text("\n".join(lines))
    (out / "store.json").write_text(json.dumps(res, indent=2) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=1000)
    ap.add_argument("--keypoints", type=int, default=1024)
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench")
    args = ap.parse_args(argv)
    start = time.time()
    with tempfile.TemporaryDirectory(prefix="bench-store-") as tmp:
        res = run(args.images, args.keypoints, args.dim, args.seed, Path(tmp))
    res.update(
        images=args.images,
        keypoints=args.keypoints,
        dim=args.dim,
        command="python benchmarks/bench_store.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        git_commit=git_commit(),
        machine=_machine(),
        wall_s=time.time() - start,
    )
    write_report(res, args.out)
    print((args.out / "store.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
