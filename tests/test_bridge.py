"""The bridge pass (retrieval.bridge_k): a second retrieval around the pieces of a map that fell apart.

The scene of tests/test_colmap.py (eight cameras on an arc around one point cloud: every pair truly
overlaps; real MNN + MAGSAC verification) with global descriptors that follow the arc, and a
candidate list cut in the middle (cameras 0-3 and 4-7 only among themselves), so the first pass
gives two components. Real FAISS, real verification, fixed seeds.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from pipeline.artifacts import RunLayout, read_json, read_meta, read_table, write_table
from pipeline.config import BuildConfig, build_config
from pipeline.errors import UserError
from pipeline.mapping import bridge, build, prune, retrieve, verify

from .conftest import run_cli
from .test_colmap import scene_run

N = 8


def with_bridge(cfg: BuildConfig, k: int, rounds: int = 1) -> BuildConfig:
    return dataclasses.replace(cfg, retrieval=dataclasses.replace(cfg.retrieval, bridge_k=k, bridge_rounds=rounds))


def split_scene(root: Path, cut: bool = True) -> tuple[RunLayout, BuildConfig]:
    """The arc scene, verified and pruned; ``cut``: candidates only within cameras 0-3 and 4-7."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    run, cfg = scene_run(root, n_cams=N, graph={"msf": True})
    t = 0.15 * np.arange(N)
    g = np.zeros((N, 8), np.float32)
    g[:, 0], g[:, 1] = np.cos(t), np.sin(t)  # unit vectors along the arc: nearest descriptor = next camera
    write_table(run.descriptors, "descriptors", {"image_id": np.arange(N, dtype=np.int32), "descriptor": g})
    ii, jj = np.triu_indices(N, 1)
    keep = (ii // 4 == jj // 4) if cut else np.ones(len(ii), bool)
    ii, jj = ii[keep], jj[keep]
    d = np.linalg.norm(g[ii] - g[jj], axis=1).astype(np.float32)
    write_table(run.candidates, "candidates", {"i": ii.astype(np.int32), "j": jj.astype(np.int32), "distance": d})
    verify.main(cfg, run)
    prune.main(cfg, run)
    return run, cfg


def chunks(run: RunLayout, cfg: BuildConfig) -> set[str]:
    return {p.name for p in (run.verify_chunks / verify.verify_hash(cfg)).glob("chunk-*.parquet")}


@pytest.fixture(scope="module")
def bridged(tmp_path_factory: pytest.TempPathFactory) -> dict:
    run, cfg = split_scene(tmp_path_factory.mktemp("bridge"))
    before = read_json(run.graph_stats)
    verified = read_meta(run.verified)
    first_chunks = chunks(run, cfg)
    on = with_bridge(cfg, 1)
    out = bridge.main(on, run)
    return {"run": run, "cfg": on, "before": before, "verified": verified, "chunks": first_chunks, "out": out}


def test_the_pass_joins_pieces_that_share_overlap(bridged) -> None:
    run, before = bridged["run"], bridged["before"]
    assert before["components"] == 2 and before["largest_component"] == 4
    assert bridged["out"] == run.bridge
    stats = read_json(run.graph_stats)
    assert stats["components"] == 1 and stats["largest_component"] == N
    pairs = read_table(run.bridge, "verified").to_pandas()
    # cameras 4-7 (the piece that is not the largest: equal sizes go to the first in path order)
    # each ask for their one nearest camera of the other piece: camera 3
    assert list(zip(pairs["i"], pairs["j"])) == [(3, 4), (3, 5), (3, 6), (3, 7)]
    assert (pairs["inliers"] > stats["tau"]).all()
    b = stats["bridge"]
    assert (b["components_before"], b["components_after"]) == (2, 1)
    assert (b["largest_component_before"], b["largest_component_after"]) == (4, N)
    assert b["border_images"] == 4 and b["pairs_retrieved"] == 4 and b["pairs_already_verified"] == 0
    assert b["pairs_verified"] == b["pairs_matched"] == b["pairs_accepted"] == 4 and b["pairs_reused"] == 0
    assert b["bridge_edges"] >= 1 and b["seconds"] >= 0
    edges = read_table(run.edges, "edges").to_pandas()
    assert any(i < 4 <= j for i, j in zip(edges["i"], edges["j"]))
    meta = read_meta(run.edges)["extra"]
    assert meta["bridge"]["components_after"] == 1 and set(meta["pruned"]) == {"config_hash", "input_fingerprint"}
    assert read_meta(run.verified) == bridged["verified"]  # the first pass's table is left as it was
    new = chunks(run, bridged["cfg"]) - bridged["chunks"]
    assert new and all(name.startswith("chunk-bridge-") for name in new)  # verified through the cache


def test_a_rerun_is_up_to_date_and_a_recompute_verifies_nothing_new(bridged) -> None:
    run, cfg = bridged["run"], bridged["cfg"]
    files = [run.edges, run.graph_stats, run.bridge]
    mtimes = [p.stat().st_mtime_ns for p in files]
    prune.main(cfg, run)  # the bridged edges stand on this prune output: prune is up to date
    bridge.main(cfg, run)
    assert [p.stat().st_mtime_ns for p in files] == mtimes
    seen = chunks(run, cfg)
    run.bridge.unlink()  # compute the pass again: every pair comes from the verification cache
    bridge.main(cfg, run)
    b = read_meta(run.bridge)["extra"]
    assert b["pairs_verified"] == 4 and b["pairs_matched"] == 0 and b["pairs_reused"] == 4
    assert b["components_after"] == 1 and chunks(run, cfg) == seen


def test_prune_redoes_the_map_once_the_pass_is_off(bridged, tmp_path) -> None:
    import shutil

    run = RunLayout(tmp_path / "run")
    shutil.copytree(bridged["run"].root, run.root)
    off = with_bridge(bridged["cfg"], 0)
    prune.main(off, run)  # bridged edges are not this prune's output without the pass
    assert read_json(run.graph_stats)["components"] == 2
    assert "bridge" not in read_meta(run.edges)["extra"]
    bridge.main(bridged["cfg"], run)  # on again: prune's map now, so the pass runs (from the cache)
    b = read_meta(run.bridge)["extra"]
    assert b["components_after"] == 1 and b["pairs_matched"] == 0


def test_one_component_is_left_alone(tmp_path) -> None:
    run, cfg = split_scene(tmp_path, cut=False)
    assert read_json(run.graph_stats)["components"] == 1
    meta = read_meta(run.edges)
    before = chunks(run, cfg)
    bridge.main(with_bridge(cfg, 3), run)
    assert read_meta(run.edges) == meta  # prune's map, as prune wrote it
    b = read_meta(run.bridge)["extra"]
    assert b["components_before"] == b["components_after"] == 1 and b["rounds"] == []
    assert read_table(run.bridge, "verified").num_rows == 0 and chunks(run, cfg) == before


def test_off_by_default_and_not_part_of_the_build(tmp_path) -> None:
    cfg = build_config("fast")
    assert cfg.retrieval.bridge_k == 0
    assert "bridge" not in build._select(None, None, cfg) and "bridge" not in build._select(None, "bridge", cfg)
    assert "bridge" in build._select(None, None, with_bridge(cfg, 5))
    # the first pass's hash ignores the bridge settings: turning the pass on leaves candidates fresh
    assert retrieve.stage_hash(cfg.retrieval) == retrieve.stage_hash(with_bridge(cfg, 5, 3).retrieval)
    run = RunLayout(tmp_path)
    assert bridge.main(cfg, run) == run.edges and not run.bridge.exists()


def test_the_pass_through_build(bridged, tmp_path) -> None:
    import shutil

    run = RunLayout(tmp_path / "run")
    shutil.copytree(bridged["run"].root, run.root)
    run.bridge.unlink()
    images = Path(read_json(run.run_json)["images_root"])
    build.main(bridged["cfg"], images, run.root, force=True, only="bridge")
    assert read_json(run.graph_stats)["components"] == 1
    assert "bridge" in read_json(run.run_json)["stages"]


def test_bad_values_are_one_line(tmp_path, image_folder) -> None:
    with pytest.raises(UserError, match=r"retrieval\.bridge_rounds"):
        bridge.main(with_bridge(build_config("fast"), 2, 0), RunLayout(tmp_path))
    r = run_cli("build", str(image_folder), "--out", str(tmp_path / "r"), "--set", "build.retrieval.bridge_k=-1")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "bridge_k" in r.stderr


def _by_path(run: RunLayout, path: Path, table: str, cols: list[str]) -> list[tuple]:
    t = read_table(path, table).to_pandas()
    name = dict(zip(*(read_table(run.images, "images").to_pandas()[c] for c in ("image_id", "path"))))
    return sorted(
        (*sorted((name[i], name[j])), *(t[c].iloc[k] for c in cols)) for k, (i, j) in enumerate(zip(t["i"], t["j"]))
    )


def test_the_pass_does_not_depend_on_image_ids(bridged, tmp_path) -> None:
    """A RUN grown over nightly builds has ids out of path order: the pass must give the same map."""
    import shutil

    src, cfg = bridged["run"], bridged["cfg"]
    run = RunLayout(tmp_path / "run")
    shutil.copytree(src.root, run.root)  # the verification cache comes along: nothing is matched again
    for p in (run.verified, run.edges, run.graph_stats, run.bridge):
        p.unlink()
    new_id = np.array([5, 2, 7, 0, 3, 6, 1, 4])
    images = read_table(run.images, "images")
    ids = new_id[images.column("image_id").to_numpy()].astype(np.int32)
    write_table(run.images, "images", images.set_column(0, "image_id", pa.array(ids, images.schema.field(0).type)))
    desc = read_table(run.descriptors, "descriptors").to_pandas()
    g = np.stack(desc["descriptor"].to_numpy()).astype(np.float32)
    write_table(
        run.descriptors, "descriptors", {"image_id": new_id[desc["image_id"]].astype(np.int32), "descriptor": g}
    )
    cand = read_table(run.candidates, "candidates").to_pandas()
    a, b = new_id[cand["i"]], new_id[cand["j"]]
    write_table(
        run.candidates,
        "candidates",
        {"i": np.minimum(a, b).astype(np.int32), "j": np.maximum(a, b).astype(np.int32), "distance": cand["distance"]},
    )
    verify.main(cfg, run)
    prune.main(cfg, run)
    bridge.main(cfg, run)
    assert read_meta(run.bridge)["extra"]["pairs_matched"] == 0
    cols = ["distance", "num_matches", "inliers", "model"]
    assert _by_path(run, run.bridge, "verified", cols) == _by_path(src, src.bridge, "verified", cols)
    assert _by_path(run, run.edges, "edges", ["weight", "kind"]) == _by_path(
        src, src.edges, "edges", ["weight", "kind"]
    )
