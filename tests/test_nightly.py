"""Nightly archive builds (issue 30): stable ids, pinned calibration, incremental == full rebuild,
removals and gc, a touch costs nothing downstream, kill -9 resume per stage, the run lock across
processes. Real builds (ALIKED + MNN, small images), real subprocesses."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from pipeline.artifacts import RunLayout, read_json, read_table
from pipeline.config import build_config
from pipeline.mapping import build, history
from pipeline.mapping.features.store import open_store

from .conftest import ROOT, run_cli

SETTINGS = {
    "features": {"max_keypoints": 256},
    "verify": {"workers": 1, "chunk_size": 6},
    "descriptors": {"vocabulary_size": 16},
}
SET_FLAGS = [
    "--set",
    "build.features.max_keypoints=256",
    "--set",
    "build.verify.workers=1",
    "--set",
    "build.verify.chunk_size=6",
    "--set",
    "build.descriptors.vocabulary_size=16",
]


def _cfg(**calibration):
    s = dict(SETTINGS)
    if calibration:
        s["calibration"] = calibration
    return build_config("fast", s)


def _photo(k: int, path: Path) -> None:
    """The k-th view of a slow pan over one scene: neighbours overlap, so the map has real edges."""
    from skimage import data, transform

    base = data.astronaut()
    x = 8 + 16 * k
    crop = base[40:300, x : x + 280]
    img = transform.resize(crop, (120, 150), anti_aliasing=True, preserve_range=True).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(path, quality=92)


def _images(run: Path) -> pd.DataFrame:
    return read_table(RunLayout(run).images, "images").to_pandas()


def canonical(run: Path, table: str) -> pd.DataFrame:
    """A pair table keyed on paths, sorted: comparable across RUNs whose image ids differ."""
    lay = RunLayout(run)
    t = read_table(getattr(lay, table), table).to_pandas()
    path = dict(zip(_images(run)["image_id"], _images(run)["path"]))
    a, b = t["i"].map(path), t["j"].map(path)
    t.insert(0, "path_a", np.where(a < b, a, b))
    t.insert(1, "path_b", np.where(a < b, b, a))
    return t.drop(columns=["i", "j"]).sort_values(["path_a", "path_b"]).reset_index(drop=True)


def canonical_descriptors(run: Path) -> pd.DataFrame:
    t = read_table(RunLayout(run).descriptors, "descriptors").to_pandas()
    path = dict(zip(_images(run)["image_id"], _images(run)["path"]))
    t["path"] = t["image_id"].map(path)
    t["descriptor"] = t["descriptor"].map(lambda v: np.asarray(v, np.float32).tobytes())
    return t.drop(columns=["image_id"]).sort_values("path").reset_index(drop=True)


def assert_same_map(run_a: Path, run_b: Path) -> None:
    pd.testing.assert_frame_equal(canonical_descriptors(run_a), canonical_descriptors(run_b), check_exact=True)
    for table in ("candidates", "verified", "edges"):
        pd.testing.assert_frame_equal(canonical(run_a, table), canonical(run_b, table), check_exact=True)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> dict[str, Path]:
    """Ten photos p00..p09 and their map (fresh RUN, one feature cache shared by the module's runs)."""
    root = tmp_path_factory.mktemp("nightly")
    photos = root / "photos"
    for k in range(10):
        _photo(k, photos / f"p{k:02d}.jpg")
    for k in range(10, 14):  # spare views the tests add
        _photo(k, root / "spare" / f"a{k:02d}.jpg")
    cache = root / "feature-cache"
    build.main(_cfg(), photos, root / "run", feature_cache=cache)
    return {"root": root, "photos": photos, "run": root / "run", "cache": cache, "spare": root / "spare"}


def _copy(base: dict[str, Path], tmp_path: Path) -> tuple[Path, Path]:
    """A private copy of the base photos and RUN (same folder path recorded: --force not needed)."""
    photos, run = tmp_path / "photos", tmp_path / "run"
    shutil.copytree(base["photos"], photos)
    shutil.copytree(base["run"], run, symlinks=True)
    info = RunLayout(run).run_json
    info.write_text(info.read_text().replace(str(base["photos"].resolve()), str(photos.resolve())))  # moved with it
    return photos, run


# ------------------------------------------------------------------------------ stable identity
def test_ids_are_stable_over_add_change_remove_rename(tmp_path):
    photos = tmp_path / "photos"
    for k in range(5):
        _photo(k, photos / f"p{k:02d}.jpg")
    run = tmp_path / "run"
    cfg = _cfg()
    build.main(cfg, photos, run, until="ingest")
    first = dict(zip(_images(run)["path"], _images(run)["image_id"]))
    assert first == {f"p{k:02d}.jpg": k for k in range(5)}  # a fresh RUN: 0..N-1 in path order

    _photo(7, photos / "a_first.jpg")  # sorts before every existing file
    _photo(8, photos / "p02.jpg")  # new content under an old path
    (photos / "p03.jpg").unlink()
    (photos / "sub").mkdir()
    (photos / "p04.jpg").rename(photos / "sub" / "moved.jpg")
    build.main(cfg, photos, run, until="ingest")
    now = dict(zip(_images(run)["path"], _images(run)["image_id"]))
    assert now["p00.jpg"] == 0 and now["p01.jpg"] == 1
    assert now["p02.jpg"] == 2  # changed content keeps the id of its path
    assert now["sub/moved.jpg"] == 4  # same content, new path: recognised
    assert now["a_first.jpg"] == 5  # a new file gets a new id, never a shifted one
    assert 3 not in now.values()
    row = history.read(RunLayout(run))[-1]
    assert (row["added"], row["changed"], row["renamed"], row["removed"]) == (1, 1, 1, 1)

    _photo(9, photos / "p03.jpg")  # a new file under a removed path, other content: a new id
    build.main(cfg, photos, run, until="ingest")
    again = dict(zip(_images(run)["path"], _images(run)["image_id"]))
    assert again["p03.jpg"] == 6  # id 3 stays retired
    assert {k: again[k] for k in now} == now


# ---------------------------------------------------- incremental == full rebuild, pinned calibration
def test_incremental_equals_full_rebuild_with_pinned_calibration(base, tmp_path):
    photos, run = _copy(base, tmp_path)
    for name in ("a10.jpg", "a11.jpg", "a12.jpg"):  # sort before the old files
        shutil.copy(base["spare"] / name, photos / name)
    (photos / "p05.jpg").unlink()
    (photos / "p07.jpg").rename(photos / "z_renamed.jpg")
    shutil.copy(base["spare"] / "a13.jpg", photos / "p02.jpg")  # changed content
    build.main(_cfg(), photos, run, feature_cache=base["cache"])
    row = history.read(RunLayout(run))[-1]
    assert row["calibration"] == "kept"
    assert (row["added"], row["changed"], row["renamed"], row["removed"]) == (3, 1, 1, 1)
    cal = read_json(RunLayout(run).calibration)
    assert cal == read_json(RunLayout(base["run"]).calibration)  # tau and d_VPR kept, file untouched

    full = tmp_path / "full"
    shutil.copytree(base["cache"], full / "features")  # a real folder: descriptors are computed, not shared
    build.main(_cfg(), photos, full, calibration_file=RunLayout(run).calibration)
    assert history.read(RunLayout(full))[-1]["calibration"] == "pinned"
    pinned = read_json(RunLayout(full).calibration)
    assert (pinned["tau"], pinned["d_vpr"]) == (cal["tau"], cal["d_vpr"])
    assert not (_images(full)["image_id"].to_numpy() == _images(run)["image_id"].to_numpy()).all()
    assert len(read_table(RunLayout(run).edges, "edges")) >= 8
    assert_same_map(run, full)


def test_a_grown_build_updates_the_neighbour_lists_and_equals_a_full_rebuild(base, tmp_path):
    """Exact retrieval on (exhaustive_below = 0): the grown night searches only the new images."""
    from pipeline.artifacts import read_meta

    photos, run = _copy(base, tmp_path)
    cfg = build_config("fast", {**SETTINGS, "retrieval": {"exhaustive_below": 0, "max_per_image": 3}})
    build.main(cfg, photos, run, feature_cache=base["cache"], force=True)  # other settings: the lists of the ten
    assert read_meta(RunLayout(run).candidates)["extra"]["search"]["lists"]["searched"] == 10
    for name in ("a10.jpg", "a11.jpg"):
        shutil.copy(base["spare"] / name, photos / name)
    (photos / "p04.jpg").unlink()
    build.main(cfg, photos, run, feature_cache=base["cache"])
    lists = read_meta(RunLayout(run).candidates)["extra"]["search"]["lists"]
    assert (lists["searched"], lists["against_new"], lists["removed"]) == (2, 9, 1)

    full = tmp_path / "full"
    shutil.copytree(base["cache"], full / "features")
    build.main(cfg, photos, full, calibration_file=RunLayout(run).calibration)
    assert read_meta(RunLayout(full).candidates)["extra"]["search"]["lists"]["searched"] == 11
    assert_same_map(run, full)


def _geometries(db_path: Path) -> dict[tuple[str, str], tuple]:
    """Every two-view geometry of a COLMAP database keyed by image names: (config, inliers, F, E, H)."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        name = {im.image_id: im.name for im in db.read_all_images()}
        out = {}
        for a, b in (pycolmap.pair_id_to_image_pair(p) for p in db.read_two_view_geometries()[0]):
            g = db.read_two_view_geometry(a, b)
            out[(name[a], name[b])] = (
                int(g.config),
                np.asarray(g.inlier_matches).tobytes(),
                *(b"" if m is None else np.asarray(m, np.float64).tobytes() for m in (g.F, g.E, g.H)),
            )
        return out
    finally:
        db.close()


def test_a_grown_run_exports_the_database_a_fresh_export_writes(base, tmp_path):
    from pipeline.mapping import export

    photos, run = _copy(base, tmp_path)
    for name in ("a10.jpg", "a11.jpg"):
        shutil.copy(base["spare"] / name, photos / name)
    build.main(_cfg(), photos, run, feature_cache=base["cache"])
    lay = RunLayout(run)
    grown = read_json(lay.colmap_dir / "export.json")
    assert 0 < grown["reused_geometries"] < grown["pairs"]  # the old pairs' geometry kept, the new estimated
    fresh = tmp_path / "fresh"
    shutil.copytree(run, fresh, symlinks=True)
    (RunLayout(fresh).colmap_dir / "export.json").unlink()
    RunLayout(fresh).colmap_db.unlink()
    export.main(_cfg(), RunLayout(fresh))
    assert read_json(RunLayout(fresh).colmap_dir / "export.json")["reused_geometries"] == 0
    ours, theirs = _geometries(lay.colmap_db), _geometries(RunLayout(fresh).colmap_db)
    assert len(ours) == grown["pairs"] and ours == theirs


def test_recalibration_by_flag_and_by_growth(base, tmp_path):
    photos, run = _copy(base, tmp_path)
    build.main(_cfg(), photos, run, feature_cache=base["cache"], until="calibrate")
    assert history.read(RunLayout(run))[-1]["calibration"] == "kept"
    before = read_json(RunLayout(run).calibration)
    build.main(_cfg(), photos, run, feature_cache=base["cache"], until="calibrate", recalibrate=True)
    row = history.read(RunLayout(run))[-1]
    assert row["calibration"] == "computed" and "--recalibrate" in row["calibration_reason"]
    assert not (RunLayout(run).root / ".recalibrate").exists()
    after = read_json(RunLayout(run).calibration)  # the same images: the same thresholds, computed again
    assert (after["tau"], after["d_vpr"]) == (before["tau"], before["d_vpr"])
    for name in ("a10.jpg", "a11.jpg"):
        shutil.copy(base["spare"] / name, photos / name)
    cfg = _cfg(recompute_growth=1.2)  # 12 >= 1.2 x 10 accepted images
    build.main(cfg, photos, run, feature_cache=base["cache"], until="calibrate", force=True)
    row = history.read(RunLayout(run))[-1]
    assert row["calibration"] == "computed" and "grew from 10 to 12" in row["calibration_reason"]
    assert read_json(RunLayout(run).calibration)["computed_on"]["images"] == 12


def test_a_pin_from_a_missing_or_foreign_file_is_one_line(base, tmp_path, image_folder):
    bad = tmp_path / "calibration.json"
    bad.write_text('{"tau": "x"}')
    r = run_cli("build", str(image_folder), "--out", str(tmp_path / "r"), "--calibration", str(bad))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "tau" in r.stderr
    r = run_cli("build", str(image_folder), "--out", str(tmp_path / "r"), "--calibration", str(tmp_path / "nope"))
    assert r.returncode == 2 and "not found" in r.stderr


# ------------------------------------------------------------------------ a touch, removals, gc
def test_a_touch_costs_a_hash_and_nothing_downstream(base, tmp_path):
    photos, run = _copy(base, tmp_path)
    lay = RunLayout(run)
    outputs = [lay.images, lay.descriptors, lay.calibration, lay.candidates, lay.verified, lay.edges, lay.colmap_db]
    before = {p: p.stat().st_mtime_ns for p in outputs}
    later = time.time() + 5
    os.utime(photos / "p04.jpg", (later, later))
    build.main(_cfg(), photos, run, feature_cache=base["cache"])
    row = history.read(lay)[-1]
    assert row["touched"] == 1 and row["added"] == row["changed"] == 0 and row["pairs_verified"] == 0
    assert {p: p.stat().st_mtime_ns for p in outputs} == before
    build.main(_cfg(), photos, run, feature_cache=base["cache"])  # and the new mtime is remembered
    assert history.read(lay)[-1]["touched"] == 0


def test_removed_images_leave_every_table_and_gc_frees_their_files(base, tmp_path):
    photos, run = _copy(base, tmp_path)
    lay = RunLayout(run)
    # own feature folder (not the shared cache) and own verification chunks, so gc may delete
    (run / "features").unlink()
    shutil.copytree(base["cache"], run / "features")
    gone = _images(run).set_index("path").loc["p06.jpg"]
    (photos / "p06.jpg").unlink()
    build.main(_cfg(), photos, run)
    gid = int(gone["image_id"])
    assert gid not in set(_images(run)["image_id"])
    assert gid not in set(read_table(lay.descriptors, "descriptors").column("image_id").to_pylist())
    for table in ("candidates", "verified", "edges"):
        t = read_table(getattr(lay, table), table).to_pandas()
        assert gid not in set(t["i"]) | set(t["j"])
    store = open_store(_cfg(), lay)
    assert store.has(gone["sha256"])
    before = sum(p.stat().st_size for p in store.shards())
    r = run_cli("gc", str(run))
    assert r.returncode == 0, r.stderr
    freed = int(r.stdout.split("freed ")[1].split(" bytes")[0].replace(",", ""))
    after = open_store(_cfg(), lay)
    assert not after.has(gone["sha256"])  # its shard was rewritten without it (or deleted)
    assert all(after.has(s) for s in _images(run).query("status == 'ok'")["sha256"])
    assert freed > 0 and sum(p.stat().st_size for p in after.shards()) < before
    edges = canonical(run, "edges")
    build.main(_cfg(), photos, run, force=True)  # nothing live was collected: no pair is matched again
    assert history.read(lay)[-1]["pairs_verified"] == 0
    pd.testing.assert_frame_equal(canonical(run, "edges"), edges, check_exact=True)


def test_a_file_that_vanishes_before_features_is_rejected_and_the_build_goes_on(base, tmp_path):
    photos, run = _copy(base, tmp_path)
    _photo(15, photos / "a10.jpg")  # a view no other test extracted: its features are not in the cache
    build.main(_cfg(), photos, run, feature_cache=base["cache"], until="ingest")
    (photos / "a10.jpg").unlink()
    for stage in build.STAGE_NAMES[1:]:  # the rest of the build, without the ingest that would notice
        build.main(_cfg(), photos, run, feature_cache=base["cache"], only=stage)
    row = _images(run).set_index("path").loc["a10.jpg"]
    assert row["status"] == "rejected" and row["reason"].startswith("vanished after ingest")
    assert RunLayout(run).edges.is_file()


# ----------------------------------------------------------------------- kill -9 and the lock
def _cli_build(photos: Path, run: Path, fault: str | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PIPELINE_NO_PROGRESS="1")
    env.pop("PIPELINE_FAULT", None)
    if fault:
        env["PIPELINE_FAULT"] = fault
    cmd = [sys.executable, "-m", "pipeline", "build", str(photos), "--out", str(run), "--preset", "fast", *SET_FLAGS]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)


@pytest.mark.parametrize("fault", ["ingest:4", "describe:3", "verify:2", "prune:1"])
def test_kill_9_in_a_stage_then_rerun_gives_the_uninterrupted_tables(base, tmp_path, fault):
    run = tmp_path / "run"
    shutil.copytree(base["cache"], run / "features")  # features are not what is tested here: reuse them
    killed = _cli_build(base["photos"], run, fault)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    done = _cli_build(base["photos"], run)
    assert done.returncode == 0, done.stderr[-2000:]
    for table in ("images", "descriptors", "candidates", "verified", "edges"):
        a = read_table(getattr(RunLayout(run), table), table)
        b = read_table(getattr(RunLayout(base["run"]), table), table)
        assert a.equals(b), table  # same folder, fresh RUN: same ids, so the tables are equal as stored


def test_the_run_lock_holds_across_processes_and_dies_with_its_holder(base, tmp_path):
    photos, run = _copy(base, tmp_path)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pipeline.artifacts import RunLayout; from pipeline.mapping.build import run_lock\n"
            f"with run_lock(RunLayout({str(run)!r})):\n    print('held', flush=True); time.sleep(600)",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        for args in (
            ["build", str(photos), "--out", str(run), "--preset", "fast", *SET_FLAGS],
            ["reconstruct", str(run)],
        ):
            r = run_cli(*args)
            assert r.returncode == 2 and "locked" in r.stderr, (args, r.stderr)
        r = run_cli("evaluate", str(run), "--gt", str(photos))
        assert r.returncode == 2  # (no ground truth here: refused before or at the lock, in one line)
        r = run_cli("gc", str(run))
        assert r.returncode == 2 and "locked" in r.stderr
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    r = run_cli("build", str(photos), "--out", str(run), "--preset", "fast", *SET_FLAGS, "--until", "ingest")
    assert r.returncode == 0, r.stderr


def test_inspect_shows_the_last_builds(base, capsys):
    from pipeline import cli

    assert cli.main(["inspect", str(base["run"])]) == 0
    out = capsys.readouterr().out
    assert "builds (RUN/history.parquet)" in out and "computed" in out


def test_the_nightly_workflow_calls_build_then_gc(tmp_path, image_folder):
    snakemake = str(Path(sys.executable).parent / "snakemake")
    cmd = [snakemake, "-s", str(ROOT / "Snakefile"), "--configfile", str(ROOT / "workflows/config/default.yaml")]
    cmd += ["--directory", str(tmp_path), "-n", "-p", "nightly", "--config", f"images={image_folder}"]
    res = subprocess.run(
        [*cmd, f"run={tmp_path / 'run'}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = res.stdout + res.stderr
    assert "nightly_build" in out and "nightly_gc" in out
    assert f"build {image_folder} --out {tmp_path / 'run'} --preset fast" in out and f"gc {tmp_path / 'run'}" in out


def test_network_descriptors_are_encoded_for_new_content_only(tmp_path):
    photos = tmp_path / "photos"
    for k in range(3):
        _photo(k, photos / f"p{k:02d}.jpg")
    cfg = build_config("fast", {"descriptors": {"encoder": "cnn-gem", "image_size": 96}})
    run = tmp_path / "run"
    build.main(cfg, photos, run, until="ingest")
    build.main(cfg, photos, run, only="describe")  # the network reads the images, not the features
    first = canonical_descriptors(run)
    _photo(5, photos / "a05.jpg")
    build.main(cfg, photos, run, until="ingest")
    build.main(cfg, photos, run, only="describe")
    from pipeline.artifacts import read_meta

    extra = read_meta(RunLayout(run).descriptors)["extra"]
    assert (extra["encoded"], extra["reused"]) == (1, 3)
    now = canonical_descriptors(run)
    pd.testing.assert_frame_equal(now[now["path"] != "a05.jpg"].reset_index(drop=True), first, check_exact=True)
