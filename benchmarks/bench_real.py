"""Real-photo benchmark (issue 33): this pipeline's ``build`` + ``reconstruct`` beside COLMAP exhaustive.

    .venv/bin/python -m benchmarks.bench_real [--data ../shared/data] [--sets sacre_coeur,kitti_seq1,corridor]
        [--preset fast] [--mapper-threads 1] [--out reports/bench] [--work data/bench/real]

For every real image set found under ``--data`` (``sacre_coeur``: 10 crowd photos; ``kitti_seq1``: 51
frames of a drive with ``poses.txt``; ``corridor``: the 111 reference frames of an indoor corridor),
in one invocation on one machine:

* **ours**: ``python -m pipeline build DIR --preset PRESET`` in a child process (stage wall times
  from ``run.json``), then the COLMAP export and ``reconstruct`` once per ``export.pairs`` mode
  (``edges``, ``above_tau``, ``verified``) on the same verified pairs; the last one is the default;
* **ours, other retrieval**: the same build with the other side of ``retrieval.exhaustive_below``
  (radius search on a set below the threshold, exhaustive verification on one above it), sharing the
  feature cache but not the verification cache, exported and reconstructed with the default mode;
  these runs are what the threshold is chosen from;
* **COLMAP exhaustive** via pycolmap: ``extract_features`` (SIFT, CPU, defaults), ``match_exhaustive``
  (every pair, with COLMAP's geometric verification) and ``incremental_mapping``.

Both mappers run with ``--mapper-threads`` (default 1: repeatable) and ``random_seed = 0``. For every
reconstruction: images registered (largest model and all models), 3D points, mean reprojection error,
and, where poses exist, the camera-centre error after a similarity (Umeyama) alignment of the
registered centres to the ground-truth centres, over the model's own registered images and over the
images both methods register. Pairs matched: ours = calibration anchor pairs + pairs verification had
to match; COLMAP = pairs ``match_exhaustive`` matched (N(N-1)/2).

Writes ``OUT/real.json`` (every number) and ``OUT/real.md`` (tables, the command, git commit, machine,
load, and one sentence per target judged on ratios within the run).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.bench_mapping import _git, _rel, collect_run, machine_info  # noqa: E402

__all__ = ["centre_errors", "colmap_exhaustive", "main", "model_stats", "umeyama"]

MODES = ("edges", "above_tau", "verified")  # the last is the default (ExportConfig.pairs)
SETS: dict[str, dict[str, str]] = {
    "sacre_coeur": {"dir": "sacre_coeur", "images": ".", "poses": "", "calib": ""},
    "kitti_seq1": {"dir": "kitti_seq1", "images": "image_l", "poses": "poses.txt", "calib": ""},
    "corridor": {"dir": "corridor", "images": "ref", "poses": "", "calib": ""},
    # the same KITTI frames with the intrinsics of calib.txt (P0) given to both methods
    "kitti_seq1_calib": {"dir": "kitti_seq1", "images": "image_l", "poses": "poses.txt", "calib": "calib.txt"},
}
TARGET_CENTRE_RATIO = 1.5
TARGET_PAIRS_RATIO = 1 / 3
TARGET_TIME_RATIO = 1 / 2
TARGET_MIN_IMAGES = 30


# --------------------------------------------------------------------------------------- geometry


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |s R src + t - dst|^2 over the rows [N x 3] (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    x, y = src - mu_s, dst - mu_d
    u, d, vt = np.linalg.svd(y.T @ x / len(src))
    e = np.eye(3)
    e[2, 2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    r = u @ e @ vt
    var = (x**2).sum() / len(src)
    s = float(np.trace(np.diag(d) @ e) / var) if var > 0 else 1.0
    return s, r, mu_d - s * r @ mu_s


def centre_errors(est: dict[str, np.ndarray], gt: dict[str, np.ndarray], names: list[str] | None = None) -> dict:
    """Centre errors (GT units) after aligning the estimated centres of ``names`` (default: all) to GT."""
    names = sorted(n for n in (names if names is not None else est) if n in est and n in gt)
    if len(names) < 3:
        return {"images": len(names), "mean": None, "median": None, "rmse": None}
    a = np.array([est[n] for n in names])
    b = np.array([gt[n] for n in names])
    s, r, t = umeyama(a, b)
    err = np.linalg.norm(a @ r.T * s + t - b, axis=1)
    return {
        "images": len(names),
        "mean": float(err.mean()),
        "median": float(np.median(err)),
        "rmse": float(np.sqrt((err**2).mean())),
    }


def kitti_centres(poses: Path, names: list[str]) -> dict[str, np.ndarray]:
    """Ground-truth camera centres by image name (frame index = file stem) from a KITTI poses.txt."""
    from pipeline.evaluate.posegt import read_kitti_poses

    t = read_kitti_poses(poses)
    return {n: t[int(Path(n).stem), :, 3] for n in names if Path(n).stem.isdigit() and int(Path(n).stem) < len(t)}


def model_stats(recs: dict[int, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Counts of the largest model (and of all models) and the centres of its registered images."""
    if not recs:
        return {"models": 0, "registered": 0, "registered_all_models": 0, "points": 0, "reproj_px": None}, {}
    best = max(recs.values(), key=lambda r: r.num_reg_images())
    centres = {im.name: np.asarray(im.projection_center()) for im in best.images.values() if im.has_pose}
    return {
        "models": len(recs),
        "registered": int(best.num_reg_images()),
        "registered_all_models": int(sum(r.num_reg_images() for r in recs.values())),
        "points": int(best.num_points3D()),
        "reproj_px": float(best.compute_mean_reprojection_error()) if best.num_points3D() else None,
    }, centres


def _load_models(sparse: Path) -> dict[int, Any]:
    import pycolmap

    return {int(p.name): pycolmap.Reconstruction(str(p)) for p in sorted(sparse.iterdir()) if p.name.isdigit()}


# ------------------------------------------------------------------------------------------ COLMAP


def kitti_intrinsics(calib: Path) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of the left grey camera: P0 of a KITTI calib.txt (the ``P0:`` line, or the first line
    of 12 numbers when the lines carry no names)."""
    for line in calib.read_text().splitlines():
        words = line.split()
        if words and words[0] == "P0:":
            words = words[1:]
        elif words and words[0].endswith(":"):
            continue
        if len(words) == 12:
            p = [float(v) for v in words]
            return p[0], p[5], p[2], p[6]
    raise SystemExit(f"error: {calib}: no P0 projection matrix")


def colmap_exhaustive(
    images: Path, work: Path, threads: int, intrinsics: tuple[float, float, float, float] | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """COLMAP's own pipeline on ``images``: SIFT extraction, exhaustive matching, incremental mapping.

    ``intrinsics`` (fx, fy, cx, cy): one shared PINHOLE camera with these parameters (a prior focal).
    """
    import pycolmap

    from pipeline.mapping import export

    if work.exists():
        shutil.rmtree(work)
    (work / "sparse").mkdir(parents=True)
    db_path = work / "database.db"
    t: dict[str, float] = {}
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    mode = pycolmap.CameraMode.AUTO
    if intrinsics is not None:
        reader.camera_model = "PINHOLE"
        reader.camera_params = ",".join(f"{v:.6f}" for v in intrinsics)
        mode = pycolmap.CameraMode.SINGLE
    pycolmap.extract_features(
        str(db_path), str(images), camera_mode=mode, reader_options=reader, device=pycolmap.Device.cpu
    )
    t["extract"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pycolmap.match_exhaustive(str(db_path), device=pycolmap.Device.cpu)
    t["match"] = time.perf_counter() - t0
    db = pycolmap.Database.open(str(db_path))
    try:
        counts = {
            "images": db.num_images(),
            "cameras": db.num_cameras(),
            "pairs_matched": db.num_matched_image_pairs(),
            "pairs_verified": db.num_verified_image_pairs(),
        }
    finally:
        db.close()
    # the same mapper policy as ours: pipeline.mapping.export.reconstruct's initial-pair fallback
    t0 = time.perf_counter()
    recs, init, _ = export.map_database(db_path, images, work / "sparse", counts["images"], threads)
    t["map"] = time.perf_counter() - t0
    stats, centres = model_stats(recs)
    return {**counts, **stats, "initialization": init, "stages_s": t, "total_s": sum(t.values())}, centres


# -------------------------------------------------------------------------------------------- ours


def _build(images: Path, run_dir: Path, preset: str, sets: list[str], cache: Path) -> float:
    if run_dir.exists():
        shutil.rmtree(run_dir)
    cmd = [sys.executable, "-m", "pipeline", "build", str(images), "--out", str(run_dir), "--preset", preset]
    cmd += ["--feature-cache", str(cache), "-q"]
    for s in sets:
        cmd += ["--set", s]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"build failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stderr[-3000:]}")
    return wall


def ours(
    images: Path, run_dir: Path, preset: str, sets: list[str], cache: Path, modes: tuple[str, ...], threads: int
) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]]:
    """Build, then export + reconstruct once per export mode; returns numbers and centres per mode."""
    from pipeline.artifacts import RunLayout, read_json, read_table
    from pipeline.config import BuildConfig, from_dict
    from pipeline.mapping import export

    wall = _build(images, run_dir, preset, sets, cache)
    out = collect_run(run_dir)
    out["build_wall_s"] = wall
    run = RunLayout(run_dir)
    if run.calibration_samples.is_file():  # an anchor pair of the two anchors is listed once per anchor
        cal = read_table(run.calibration_samples, "calibration_samples", columns=["anchor", "image_id"]).to_pandas()
        lo, hi = cal.min(axis=1), cal.max(axis=1)
        out["calibration_pairs"] = len(set(zip(lo, hi)))
        out["matched_pairs_total"] = out["calibration_pairs"] + int(out.get("verify_computed_pairs") or 0)
    info = read_json(run.run_json)
    cfg = from_dict(BuildConfig, info["config"])
    out["retrieval_mode"] = _candidates_mode(run)
    out["modes"] = {}
    centres: dict[str, dict[str, np.ndarray]] = {}
    for mode in modes:
        c = dataclasses.replace(cfg, export=dataclasses.replace(cfg.export, pairs=mode))
        t0 = time.perf_counter()
        export.main(c, run)
        t_export = time.perf_counter() - t0
        stamp = read_json(run.colmap_dir / "export.json")
        t0 = time.perf_counter()
        export.reconstruct(run, threads=threads)
        t_rec = time.perf_counter() - t0
        stats, cen = model_stats(_load_models(run.sparse_dir))
        out["modes"][mode] = {
            "initialization": read_json(run.sparse_dir / "summary.json").get("initialization"),
            "pairs_exported": stamp["pairs"],
            "export_s": t_export,
            "reconstruct_s": t_rec,
            **stats,
        }
        centres[mode] = cen
    return out, centres


def _candidates_mode(run: Any) -> str | None:
    from pipeline.artifacts import read_meta

    return read_meta(run.candidates).get("extra", {}).get("mode") if run.candidates.is_file() else None


# ------------------------------------------------------------------------------------------ driver


def _dataset_with_camera(src: Path, images: Path, work: Path, intrinsics: tuple[float, ...]) -> Path:
    """A dataset directory (``pipeline posegt kitti``) with a camera.json of the known intrinsics."""
    from PIL import Image

    ds = work / "dataset"
    if ds.exists():
        shutil.rmtree(ds)
    cmd = [sys.executable, "-m", "pipeline", "posegt", "kitti", str(src), "--out", str(ds), "-q"]
    subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, check=True, capture_output=True)
    first = sorted(p for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))[0]
    with Image.open(first) as im:
        w, h = im.size
    fx, fy, cx, cy = intrinsics
    cam = {"width": w, "height": h, "fx": fx, "fy": fy, "cx": cx, "cy": cy}
    (ds / "camera.json").write_text(json.dumps(cam) + "\n")
    return ds


def bench_set(name: str, data: Path, work: Path, preset: str, threads: int, alt: bool = True) -> dict[str, Any]:
    from pipeline.config import RetrievalConfig

    spec = SETS[name]
    root = data / spec["dir"]
    images = (root / spec["images"]).resolve()
    files = sorted(p.name for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    n = len(files)
    poses = root / spec["poses"] if spec["poses"] else None
    gt = kitti_centres(poses, files) if poses is not None and poses.is_file() else None
    intrinsics = kitti_intrinsics(root / spec["calib"]) if spec["calib"] else None
    threshold = RetrievalConfig().exhaustive_below
    wdir = work / name
    cache = wdir / "features"
    source = images if intrinsics is None else _dataset_with_camera(root, images, wdir, intrinsics)
    print(f"[{name}] {n} images; ours ({preset}) ...", flush=True)
    main_run, main_centres = ours(source, wdir / "ours", preset, [], cache, MODES, threads)
    res: dict[str, Any] = {"images": n, "poses": gt is not None, "intrinsics": intrinsics, "ours": main_run}
    runs = [(main_run, main_centres)]
    if alt:
        other_set = f"build.retrieval.exhaustive_below={0 if n < threshold else n + 1}"
        print(f"[{name}] ours with {other_set} ...", flush=True)
        alt_run, alt_centres = ours(source, wdir / "ours-alt", preset, [other_set], cache, (MODES[-1],), threads)
        alt_run["set"] = other_set
        res["ours_alt"] = alt_run
        runs.append((alt_run, alt_centres))
    print(f"[{name}] COLMAP exhaustive ...", flush=True)
    col, col_centres = colmap_exhaustive(images, wdir / "colmap", threads, intrinsics)
    res["colmap"] = col
    col_names = set(col_centres)
    for run, cen in runs:
        for mode, c in cen.items():
            m = run["modes"][mode]
            m["missing_colmap_registered"] = sorted(col_names - set(c))
            if gt is not None:
                m["centre_error"] = centre_errors(c, gt)
                m["centre_error_common"] = centre_errors(c, gt, sorted(col_names & set(c)))
                m["colmap_centre_error_common"] = centre_errors(col_centres, gt, sorted(col_names & set(c)))
    if gt is not None:
        col["centre_error"] = centre_errors(col_centres, gt)
    return res


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or not b else a / b


def _ours_total(run: dict[str, Any], mode: str) -> float:
    return float(sum(run["stages_s"].values()) + run["modes"][mode]["reconstruct_s"])


def targets(name: str, d: dict[str, Any]) -> list[str]:
    """One sentence per target, from ratios within this run."""
    mode = MODES[-1]
    m, col = d["ours"]["modes"][mode], d["colmap"]
    out = []
    missing = m["missing_colmap_registered"]
    out.append(
        f"{name}: COLMAP registers {col['registered']} of {d['images']}, we register {m['registered']}; "
        + (
            "every image COLMAP registers, we register (met)."
            if not missing
            else f"we miss {len(missing)} of COLMAP's ({', '.join(missing[:4])}{', ...' if len(missing) > 4 else ''}; not met)."
        )
    )
    if d["poses"] and m.get("centre_error_common", {}).get("mean") is None:
        out.append(
            f"{name}: centre error not comparable (fewer than 3 images registered by both: COLMAP "
            f"{col['registered']}, ours {m['registered']})."
        )
    elif d["poses"]:
        ours_e, col_e = m["centre_error_common"]["mean"], m["colmap_centre_error_common"]["mean"]
        r = _ratio(ours_e, col_e)
        out.append(
            f"{name}: mean centre error on the {m['centre_error_common']['images']} images both register "
            f"{ours_e:.3f} vs COLMAP {col_e:.3f} = {r:.2f}x (target <= {TARGET_CENTRE_RATIO}x: "
            f"{'met' if r is not None and r <= TARGET_CENTRE_RATIO else 'not met'})."
        )
    if d["images"] >= TARGET_MIN_IMAGES:
        pr = _ratio(d["ours"].get("matched_pairs_total"), col["pairs_matched"])
        tr = _ratio(_ours_total(d["ours"], mode), col["total_s"])
        out.append(
            f"{name}: pairs matched {d['ours'].get('matched_pairs_total')} vs {col['pairs_matched']} = {pr:.2f} "
            f"(target <= 0.33: {'met' if pr is not None and pr <= TARGET_PAIRS_RATIO else 'not met'}); wall time "
            f"{_ours_total(d['ours'], mode):.0f} s vs {col['total_s']:.0f} s = {tr:.2f} (target <= 0.5: "
            f"{'met' if tr is not None and tr <= TARGET_TIME_RATIO else 'not met'})."
        )
    return out


def _f(v: Any, nd: int = 2) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def render_markdown(report: dict[str, Any]) -> str:
    m = report["machine"]
    lines = [
        "# Real photos: this pipeline beside COLMAP exhaustive (issue 33)",
        "",
        "- commands: "
        + "; ".join(f"`{c}`" for c in report.get("invocations", [report["command"]]))
        + " (each set below names the invocation that measured it)",
        f"- git commit of the last invocation: `{report['git_commit']}`",
        f"- machine: {m.get('nproc')} CPUs ({m.get('cpu_model', '?')}), {m.get('ram_gib', '?')} GiB RAM; "
        f"load average at start {' / '.join(f'{x:.2f}' for x in report['load_average_start'])}, at end "
        f"{' / '.join(f'{x:.2f}' for x in report['load_average_end'])}. The machine was shared with other "
        "jobs, so wall times are noisy; compare them only within this run.",
        f"- wall time of the last invocation: {report['wall_s']:.0f} s; preset `{report['preset']}`, mapper "
        f"threads {report['mapper_threads']} (both), COLMAP SIFT on CPU with its defaults",
        "- mapper policy (both): COLMAP's incremental mapping with its defaults; when the largest model holds "
        "fewer than half of the images, once more with the relaxed initial pair of `reconstruct.*` "
        "(init_min_tri_angle 1 deg, init_max_forward_motion 1.0), keeping the try that registers more "
        "(column 'initial pair')",
        "",
        "## Targets",
        "",
    ]
    for name, d in report["sets"].items():
        lines += [f"- {s}" for s in targets(name, d)]
    for name, d in report["sets"].items():
        o, a, col = d["ours"], d.get("ours_alt"), d["colmap"]
        inv = d.get("invocation", {})
        other = (
            f" Other retrieval (`{a['set']}`): `{a['retrieval_mode']}`, pairs matched {a.get('matched_pairs_total')}."
            if a
            else ""
        )
        cam = "known intrinsics (calib.txt) for both" if d.get("intrinsics") else "focal from EXIF or guessed"
        lines += [
            "",
            f"## {name} ({d['images']} images{', poses' if d['poses'] else ''}; {cam})",
            "",
            f"Run by `{inv.get('command', '?')}` at commit `{inv.get('git_commit', '?')}`, {_f(inv.get('wall_s'), 0)} s, "
            f"load average {' / '.join(f'{x:.1f}' for x in inv.get('load_average_start', []))} at its start.",
            "",
            f"Ours: retrieval `{o['retrieval_mode']}`, τ = {_f((o.get('calibration') or {}).get('tau'), 1)}, "
            f"{o.get('candidates')} candidates, pairs matched {o.get('matched_pairs_total')} (calibration "
            f"{o.get('calibration_pairs')}), {o.get('edges')} map edges, "
            f"{(o.get('graph') or {}).get('components')} component(s).{other} COLMAP: "
            f"{col['pairs_matched']} pairs matched, {col['pairs_verified']} verified, {col['cameras']} camera(s).",
            "",
            "| method | pairs to SfM | registered (largest / all models) | points | reproj. px | centre err. mean / median"
            " (own images) | centre err. mean, images both register (ours / COLMAP) | initial pair |",
            "|---|---|---|---|---|---|---|---|",
        ]
        rows = [(f"ours, export.pairs = {k}", o, k) for k in MODES]
        rows += [(f"ours ({a['set']})", a, MODES[-1])] if a else []
        for label, run, mode in rows:
            mm = run["modes"][mode]
            ce, cc, kc = mm.get("centre_error") or {}, mm.get("centre_error_common") or {}, {}
            kc = mm.get("colmap_centre_error_common") or {}
            lines.append(
                f"| {label} | {mm['pairs_exported']} | {mm['registered']} / {mm['registered_all_models']} | "
                f"{mm['points']} | {_f(mm['reproj_px'])} | {_f(ce.get('mean'), 3)} / {_f(ce.get('median'), 3)} | "
                f"{_f(cc.get('mean'), 3)} / {_f(kc.get('mean'), 3)} ({cc.get('images', '—')} images) | "
                f"{mm.get('initialization') or '—'} |"
            )
        ce = col.get("centre_error") or {}
        lines.append(
            f"| COLMAP exhaustive | {col['pairs_verified']} | {col['registered']} / {col['registered_all_models']} | "
            f"{col['points']} | {_f(col['reproj_px'])} | {_f(ce.get('mean'), 3)} / {_f(ce.get('median'), 3)} | | "
            f"{col.get('initialization') or '—'} |"
        )
        lines += [
            "",
            "Wall time per stage (s):",
            "",
            "| method | stages | total |",
            "|---|---|---|",
        ]
        for label, run in [("ours", o)] + ([(f"ours ({a['set']})", a)] if a else []):
            st = ", ".join(f"{k} {v:.1f}" for k, v in run["stages_s"].items())
            rec = run["modes"][MODES[-1]]["reconstruct_s"]
            lines.append(f"| {label} | {st}, reconstruct {rec:.1f} | {_ours_total(run, MODES[-1]):.1f} |")
        st = ", ".join(f"{k} {v:.1f}" for k, v in col["stages_s"].items())
        lines.append(f"| COLMAP exhaustive | {st} | {col['total_s']:.1f} |")
        if a:
            lines += [
                "",
                "(The second run of ours reads the first one's features from the shared cache: its `features` "
                "time is a cache look-up, so its total is not a from-scratch time.)",
            ]
    lines += ["", report.get("note", ""), ""]
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data"), help="folder holding the real sets")
    p.add_argument("--sets", default=",".join(SETS), help="comma-separated set names")
    p.add_argument("--preset", default="fast")
    p.add_argument("--mapper-threads", type=int, default=1)
    p.add_argument("--out", default=str(ROOT / "reports" / "bench"))
    p.add_argument("--work", default=str(ROOT / "data" / "bench" / "real"))
    p.add_argument("--no-alt", action="store_true", help="skip the run with the other side of exhaustive_below")
    p.add_argument("--merge", action="store_true", help="keep the other sets of an existing OUT/real.json")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t0 = time.perf_counter()
    start_load = list(os.getloadavg())
    root, work = Path(args.data), Path(args.work)
    out = Path(args.out)
    command = "python -m benchmarks.bench_real " + " ".join(argv if argv is not None else sys.argv[1:])
    commit = _git("rev-parse", "--short", "HEAD")  # at the start: the code that runs
    sets: dict[str, Any] = {}
    if args.merge and (out / "real.json").is_file():
        old = json.loads((out / "real.json").read_text())
        sets = old.get("sets", {})
        for d in sets.values():  # a report written before sets recorded their own invocation
            d.setdefault(
                "invocation",
                {k: old.get(k) for k in ("command", "git_commit", "wall_s", "load_average_start", "load_average_end")},
            )
    for name in [s for s in args.sets.split(",") if s]:
        if name not in SETS:
            raise SystemExit(f"error: --sets: unknown set '{name}' (known: {', '.join(SETS)})")
        if not (root / SETS[name]["dir"]).is_dir():
            print(f"[{name}] not found under {root}; skipped", flush=True)
            continue
        t_set, load = time.perf_counter(), list(os.getloadavg())
        sets[name] = bench_set(name, root, work, args.preset, args.mapper_threads, alt=not args.no_alt)
        sets[name]["invocation"] = {
            "command": command,
            "git_commit": commit,
            "wall_s": time.perf_counter() - t_set,
            "load_average_start": load,
            "load_average_end": list(os.getloadavg()),
        }
    report = {
        "command": command,
        "git_commit": commit,
        "git_dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "created_at": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine_info(),
        "load_average_start": start_load,
        "load_average_end": list(os.getloadavg()),
        "preset": args.preset,
        "mapper_threads": args.mapper_threads,
        "data": _rel(root),
        "sets": sets,
        "wall_s": time.perf_counter() - t0,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "real.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    (out / "real.md").write_text(render_markdown(report))
    print(f"wrote {out / 'real.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
