"""report: README.md + index.html + figures from tiny hand-written runs; paper tables aggregation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.artifacts import DatasetLayout, RunLayout, read_json, write_json, write_table
from pipeline.errors import UserError
from pipeline.report import PAPER, main, paper_tables
from pipeline.report.markdown import aggregate, category_of, method_key, render

# 3 nodes in an L (0 at (1,1), 1 at (3,1), 2 at (3,3)), 2 images each; GT edges 0-1, 1-2.
NODE_XY = [(1.0, 1.0), (3.0, 1.0), (3.0, 3.0)]


def make_world(root: Path) -> DatasetLayout:
    gt = DatasetLayout(root)
    files = [f"img{k}.png" for k in range(6)]
    write_table(
        gt.images,
        "dataset_images",
        {
            "image_id": list(range(6)),
            "file": files,
            "node_id": [k // 2 for k in range(6)],
            "x_m": [NODE_XY[k // 2][0] for k in range(6)],
            "y_m": [NODE_XY[k // 2][1] for k in range(6)],
            "yaw_rad": [0.0] * 6,
        },
    )
    write_table(
        gt.nodes,
        "nodes",
        {"node_id": [0, 1, 2], "x_m": [p[0] for p in NODE_XY], "y_m": [p[1] for p in NODE_XY], "junction": [False] * 3},
    )
    write_table(gt.gt_edges, "gt_edges", {"node_a": [0, 1], "node_b": [1, 2], "geodesic_m": [2.0, 2.0]})
    occ = np.zeros((40, 40), dtype=np.uint8)  # 0.1 m cells over [0, 4) x [0, 4)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = 1
    occ[20, 0:25] = 1  # an inner wall at y = 2 m that the diagonal 0 -> 2 crosses
    np.save(gt.occupancy, occ)
    gt.occupancy_json.write_text(json.dumps({"resolution_m": 0.1, "origin_m": [0.0, 0.0]}))
    return gt


def make_run(root: Path, gt: DatasetLayout, preset: str, edges: list[tuple[int, int]]) -> RunLayout:
    run = RunLayout(root)
    write_json(
        run.run_json,
        {
            "images_root": str(gt.images_dir),
            "dataset_root": str(gt.root),
            "preset": preset,
            "config": {"descriptors": {"encoder": "vlad"}, "features": {"extractor": "aliked"}},
            "wall_time_s": 12.5,
            "stages": {"ingest": {"wall_time_s": 0.5}},
        },
    )
    write_table(
        run.images,
        "images",
        {
            "image_id": list(range(6)),
            "path": [f"img{k}.png" for k in range(6)],
            "sha256": ["0" * 64] * 6,
            "width": [32] * 6,
            "height": [24] * 6,
            "status": ["ok"] * 6,
            "reason": [None] * 6,
            "duplicate_of": [None] * 6,
        },
    )
    write_table(
        run.edges,
        "edges",
        {
            "i": [a for a, _ in edges],
            "j": [b for _, b in edges],
            "weight": [80.0] * len(edges),
            "kind": ["msf"] * len(edges),
        },
    )
    rng = np.random.default_rng(0)
    write_table(
        run.calibration_samples,
        "calibration_samples",
        {
            "anchor": [0] * 6,
            "image_id": list(range(6)),
            "distance": rng.uniform(0.3, 1.4, size=6).astype(np.float32),
            "num_matches": [300, 200, 150, 40, 20, 10],
            "inliers": [250, 180, 120, 12, 8, 3],
            "cluster": ["high", "high", "high", "low", "low", "low"],
        },
    )
    write_json(run.calibration, {"tau": 120.0, "d_vpr": 1.12, "fallback_used": False, "anchors": [0, 3]})
    return run


def test_report_files_hold_the_numbers(tmp_path: Path) -> None:
    gt = make_world(tmp_path / "home-0")
    write_json(gt.world_json, {"generator": "sim-2", "config": {"surface_detail": 0.3}})  # as the simulator writes
    # ravel: edges 0-1 (same node), 1-2 (node 0-1), 3-4 (node 1-2): all true; one false 0-5 (node 0-2)
    ravel = make_run(tmp_path / "ravel", gt, "paper", [(0, 1), (1, 2), (3, 4), (0, 5)])
    top2 = make_run(tmp_path / "top2", gt, "top2", [(0, 1), (0, 4), (1, 5), (2, 3)])
    out = main(
        "tiny",
        [ravel.root, top2.root],
        out_root=tmp_path / "reports",
        title="Tiny report",
        meta={"command": "python -m pipeline report tiny ..."},
    )
    assert out == tmp_path / "reports" / "tiny"
    md = (out / "README.md").read_text()
    html = (out / "index.html").read_text()
    ev = read_json(ravel.evaluation)  # computed by the report from run.json's dataset_root
    # 6 images -> 15 pairs; positives: 3 same-node + 2 GT edges x 4 = 11; tp 3, fp 1
    assert (ev["image"]["tp"], ev["image"]["fp"], ev["image"]["fn"], ev["image"]["tn"]) == (3, 1, 8, 3)
    p = f"{ev['image']['precision']:.4f}"
    assert p == "0.7500"
    for text in (md, html):
        assert "Tiny report" in text
        assert "python -m pipeline report tiny" in text
        assert "0.7500" in text  # ravel image-level precision
        assert f"{ev['image']['f1']:.4f}" in text
        assert "home-0" in text
        assert "120.0" in text and "1.120" in text  # calibration tau and d_VPR
        assert "0.7104" in text  # the paper's RAVEL precision beside ours
        assert "Wall time: 25.0 s" in text  # sum of the two run.json wall times
        assert "CPU(s)" in text
        assert "generator sim-2 (surface_detail 0.3): 1 world(s)" in text  # provenance names the world generator
    assert "| Run |" in md and "<table>" in html
    # ravel's one false node edge (0-2) is a near miss: its nodes share GT neighbour 1
    assert ev["node"]["false_edges_by_gt_hops"] == {"2": 1, "3-5": 0, "6+": 0}
    assert "## False node edges by ground-truth distance" in md
    assert any(line.startswith("| ravel | clean | 1 | 1.0 | 1.000 | 0.000 | 0.000 |") for line in md.splitlines()), md
    # methods at a glance: node pairs 0-1, 1-2 true and 0-2 false (P 2/3, R 1, F1 0.8); image graph
    # {0, 1, 2, 5} + {3, 4}: 2 components, the largest 4 of 6 images
    assert "## Methods at a glance" in md
    glance = f"| ravel | clean | 1 | 0.667 | 1.000 | 0.800 | {ev['image']['f1']:.3f} | 2.0 | 0.667 |"
    assert glance in md, md
    wc = ev["wall_crossing"]
    assert wc["available"] and wc["crossing"] == 1  # 0 -> 5 crosses the inner wall at y = 2 m
    for png in ("pr_scatter.png", "per_world_f1.png", "graph_ravel.png", "calibration_ravel.png", "graph_top2.png"):
        assert (out / png).stat().st_size > 2000, png
        assert png in md and png in html
    rep = read_json(out / "report.json")
    assert [r["method"] for r in rep["runs"]] == ["paper", "top2"]
    assert rep["runs"][0]["category"] == "home"


def test_report_gt_argument_and_errors(tmp_path: Path) -> None:
    gt = make_world(tmp_path / "commercial-1")
    run = make_run(tmp_path / "r", gt, "fast+no-msf", [(0, 2)])
    out = main("g", [run.root], out_root=tmp_path / "rep", gt=[gt.root], meta={"wall_time_s": 3.0, "command": "x"})
    md = (out / "README.md").read_text()
    assert "Wall time: 3.0 s (given)" in md
    assert "RAVEL w/o MSF" in md
    with pytest.raises(UserError):
        main("g", [run.root], out_root=tmp_path / "rep", gt=[gt.root, gt.root, gt.root])
    with pytest.raises(UserError):
        main("g", [], out_root=tmp_path / "rep")
    with pytest.raises(UserError):
        main("a/b", [run.root], out_root=tmp_path / "rep")


def test_report_refreshes_a_stale_evaluation_recorded_from_another_directory(tmp_path: Path) -> None:
    gt = make_world(tmp_path / "home-3")
    run = make_run(tmp_path / "r", gt, "fast", [(0, 1), (0, 5)])
    main("a", [run.root], out_root=tmp_path / "rep")
    ev = read_json(run.evaluation)
    assert ev["dataset"] == str(gt.root.resolve())
    # as an older version wrote it from another working directory: relative path, stale config hash
    ev["dataset"] = "data/somewhere/home-3"
    del ev["node"]["false_edges_by_gt_hops"]
    write_json(run.evaluation, ev, config_hash="old", input_fingerprint="old")
    main("a", [run.root], out_root=tmp_path / "rep")
    assert read_json(run.evaluation)["node"]["false_edges_by_gt_hops"] == {"2": 1, "3-5": 0, "6+": 0}


def test_report_without_ground_truth(tmp_path: Path) -> None:
    run = RunLayout(tmp_path / "plain")
    write_json(run.run_json, {"images_root": str(tmp_path), "dataset_root": None, "preset": "paper"})
    write_json(run.graph_stats, {"components": 2, "largest_component": 5, "mean_degree": 1.5, "diameter": 3})
    out = main("nogt", [run.root], out_root=tmp_path / "rep", meta={"command": "c"})
    md = (out / "README.md").read_text()
    assert "plain" in md and "Wall time: — s (unknown)" in md
    assert "| plain | — | 2 |" in md  # structure row from graph_stats.json


def test_report_records_the_commit_before_it_writes_its_files(tmp_path: Path, monkeypatch) -> None:
    """A report rewrites its own tracked files, which makes the tree dirty: the commit it states is
    the tree's state when it started, read once."""
    import pipeline.report as report

    states = iter(["abc123", "abc123-dirty"])
    monkeypatch.setattr(report, "git_commit", lambda: next(states))
    run = RunLayout(tmp_path / "plain")
    write_json(run.run_json, {"images_root": str(tmp_path), "dataset_root": None, "preset": "paper"})
    write_json(run.graph_stats, {"components": 1, "largest_component": 2, "mean_degree": 1.0, "diameter": 1})
    out = main("commit", [run.root], out_root=tmp_path / "rep", meta={"command": "c"})
    assert "Git commit: `abc123`" in (out / "README.md").read_text()
    assert read_json(out / "report.json")["meta"]["git_commit"] == "abc123"


def _rec(method: str, world: str, f1: float, noise: bool = False) -> dict:
    return {
        "method": method,
        "world": world,
        "noise": noise,
        "metrics": {"precision": f1, "recall": f1, "f1": f1, "accuracy": 0.99},
    }


def test_paper_tables_aggregate_by_world_and_category() -> None:
    recs = [
        _rec("paper", "home-0", 0.6),
        _rec("paper", "home-0", 0.8),  # repeated run of one world: averaged first -> 0.7
        _rec("paper", "home-1", 0.9),
        _rec("paper", "commercial-0", 0.5),
        _rec("paper", "home-0", 0.35, noise=True),
        _rec("top2", "home-0", 0.4),
        _rec("fast+topk-ann", "home-1", 0.2),
    ]
    agg = aggregate(recs)
    home = agg[("ravel", "home", False)]["f1"]
    assert home["mean"] == pytest.approx(0.8) and home["worlds"] == 2
    assert home["std"] == pytest.approx(np.std([0.7, 0.9], ddof=1))
    assert agg[("ravel", "all", False)]["f1"]["mean"] == pytest.approx((0.7 + 0.9 + 0.5) / 3)
    assert ("topk-ann", "home", False) in agg
    sections = paper_tables(recs)
    titles = [s.title for s in sections]
    assert any("ablation" in t for t in titles) and any("noise" in t for t in titles)
    text = render("t", sections)
    assert f"{(0.7 + 0.9 + 0.5) / 3:.4f}" in text  # ours, RAVEL over all worlds
    assert "0.7365" in text and "0.2156" in text  # paper RAVEL F1 and Top-k ANN F1
    assert "-6.56%" in text  # paper RAVEL+noise change
    # ours +noise: 0.35 against the clean RAVEL runs of the same world (home-0: 0.7)
    assert "0.3500 (-50.00%)" in text
    assert PAPER["ravel"]["RAVEL (Ours)"][2] == 0.7365
    assert method_key("fast+no-msf") == "no-msf" and method_key("sift") == "ravel"
    assert method_key("fast+cnn-gem") == "ravel-cnn-gem" and method_key("fast+loop-factor") == "ravel-factor"
    assert method_key("fast+cnn-gem+top2") == "top2"
    assert method_key("fast+nonzero-tau") == "ravel-nz" and method_key("fast+no-msf+nonzero-tau") == "no-msf-nz"
    assert category_of("commercial-3") == "commercial" and category_of("kitti") == "other"


def test_pearson_table_groups_runs_by_encoder() -> None:
    from pipeline.report import _pearson_table

    recs = [
        {"pearson_r": {"r": 0.5, "pairs": 10, "encoder": "vlad", "extractor": "aliked"}, "noise": False},
        {"pearson_r": {"r": 0.7, "pairs": 30, "encoder": "vlad", "extractor": "aliked"}, "noise": False},
        {"pearson_r": {"r": 0.1, "pairs": 5, "encoder": "cnn-gem", "extractor": "aliked"}, "noise": True},
        {"pearson_r": {"r": None, "pairs": 0, "encoder": "vlad"}, "noise": False},  # no pairs: left out
    ]
    sec = _pearson_table(recs)
    assert sec.rows == [
        ["cnn-gem", "+noise", "1", "0.100", "0.000", "5"],
        ["vlad on aliked", "clean", "2", "0.600", "0.100", "40"],
    ]


def test_config_variant_and_sensitivity_table() -> None:
    from pipeline.config import build_config, to_dict
    from pipeline.report import _sensitivity_table, config_variant

    section = {"graph": {"kmeans_k": 5}, "export": {"enabled": False}, "verify": {"workers": 1}}
    info = {"preset": "fast", "config": to_dict(build_config("fast", section))}
    assert config_variant(info) == {"graph.kmeans_k": 5}  # export / workers cannot change a map
    assert config_variant({"preset": "fast", "config": to_dict(build_config("fast"))}) == {}

    def rec(world: str, variant: dict, f1: float) -> dict:
        key = "ravel" + (" [" + ", ".join(f"{k}={v}" for k, v in variant.items()) + "]" if variant else "")
        node = {"precision": f1, "recall": f1, "f1": f1}
        return {"method": "fast", "method_key": key, "variant": variant, "world": world, "node": node, "image": node}

    recs = [
        rec("a", {}, 0.5),
        rec("b", {}, 0.7),
        rec("a", {"graph.kmeans_k": 5}, 0.2),
        rec("b", {"graph.kmeans_k": 5}, 0.4),
    ]
    sec = _sensitivity_table(recs)
    assert [row[:4] for row in sec.rows] == [
        ["ravel", "(preset as is)", "clean", "2"],
        ["ravel", "graph.kmeans_k=5", "clean", "2"],
    ]
    assert [row[6] for row in sec.rows] == ["0.600", "0.300"]
    assert _sensitivity_table(recs[:2]) is None  # no variant, no section


def test_real_collection_table_names_the_pose_rule(tmp_path: Path) -> None:
    from pipeline.artifacts import write_json
    from pipeline.report import _real_table

    write_json(tmp_path / "posegt.json", {"config": {"pose_max_distance_m": 3.0, "pose_max_angle_deg": 60.0}})
    image = {"images": 51, "precision": 1.0, "recall": 0.5, "f1": 2 / 3, "accuracy": 0.96}
    recs = [
        {
            "run": "kitti/ravel",
            "method": "fast",
            "world": "kitti",
            "category": "other",
            "gt": str(tmp_path),
            "image": image,
        },
        {"run": "home-0/clean/ravel", "method": "fast", "world": "home-0", "category": "home", "image": image},
    ]
    sec = _real_table(recs)
    assert sec.rows == [
        ["kitti/ravel", "fast", "kitti", "poses: < 3.0 m and < 60 deg", "51", "1.0000", "0.5000", "0.6667", "0.9600"]
    ]
    assert _real_table(recs[1:]) is None


def test_figures_name_methods_as_the_tables_and_stay_readable(tmp_path: Path, monkeypatch) -> None:
    """The summary figures plot the headline (node-level) F1 under the tables' method names, fit a
    page at 100 % whatever the number of worlds, and the calibration inliers use log axes."""
    from PIL import Image

    from pipeline.report import figures
    from pipeline.report.markdown import method_label

    assert method_label("no-msf") == "RAVEL w/o MSF"
    assert method_label("no-msf-nz") == "RAVEL w/o MSF (tau non-zero)"
    assert method_label("ravel-cnn-gem") == "RAVEL (CNN-GeM)"
    assert method_label("ravel [graph.msf=False]") == "RAVEL [graph.msf=False]"
    records = [
        {"world": f"home-{w}", "method_key": key, "noise": False, "node": {"f1": f1, "precision": f1, "recall": f1}}
        for w in range(10)
        for key, f1 in (("ravel", 0.6 + 0.01 * w), ("top2", 0.5), ("no-msf-nz", 0.4), ("topk-ann", 0.3))
    ]
    png = figures.per_world_bars(records, tmp_path / "f1.png")
    assert png is not None
    width, height = Image.open(png).size
    assert width <= 1000 and height <= 800, (width, height)
    assert figures.pr_scatter(records, tmp_path / "pr.png") is not None

    run = make_run(tmp_path / "ravel", make_world(tmp_path / "home-0"), "paper", [(0, 1)])
    from matplotlib.figure import Figure

    seen: list[tuple[str, str]] = []
    real_savefig = Figure.savefig

    def spy(fig, *args, **kwargs):  # record the axes' scales of the figure being saved
        seen.extend((ax.get_xscale(), ax.get_yscale()) for ax in fig.axes)
        return real_savefig(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", spy)
    assert figures.calibration_histograms(run, tmp_path / "cal.png") is not None
    assert seen == [("symlog", "log"), ("linear", "log")]


def test_report_opens_with_its_workflow_config_and_records_no_machine_paths(tmp_path: Path, monkeypatch) -> None:
    from pipeline.report import opening_sections, portable

    monkeypatch.chdir(tmp_path)
    inside = str(tmp_path / "data" / "w" / "home-0")
    assert portable({"gt": inside, "other": ["/elsewhere/x", 3]}) == {
        "gt": "data/w/home-0",
        "other": ["/elsewhere/x", 3],
    }
    meta = {
        "workflow_config": {
            "path": "workflows/config/x.yaml",
            "settings": {"worlds": ["home-1"], "sim": {"scale": 0.6}},
        },
        "summary": ["Ran on the idle VM."],
    }
    sections = opening_sections(meta)
    assert [s.title for s in sections] == ["How this was produced", "Notes on the run (hand-written)"]
    assert "`worlds`: [home-1]" in sections[0].text[1] and "`sim.scale`: 0.6" in sections[0].text[1]
    gt = make_world(tmp_path / "data" / "w" / "home-0")
    run = make_run(tmp_path / "data" / "runs" / "ravel", gt, "paper", [(0, 1), (1, 2)])
    out = main("rel", [run.root], out_root=tmp_path / "reports", meta={"command": "x", **meta})
    text = (out / "report.json").read_text()
    assert str(tmp_path) not in text and '"data/w/home-0"' in text
    md = (out / "README.md").read_text()
    assert (
        md.index("## How this was produced")
        < md.index("## Notes on the run (hand-written)")
        < md.index("## Provenance")
    )


def test_report_command_states_the_workflow_and_its_wall_time(tmp_path: Path, monkeypatch) -> None:
    import re
    import time

    from pipeline import cli

    monkeypatch.chdir(tmp_path)
    run = make_run(tmp_path / "runs" / "ravel", make_world(tmp_path / "home-0"), "paper", [(0, 1)])
    cfg = tmp_path / "w.yaml"
    cfg.write_text("# a comment\nworlds: [home-0]\n")
    args = ["report", "r", str(run.root), "--out-root", "reports", "--workflow-config", str(cfg)]
    assert cli.main([*args, "--started-at", str(time.time() - 90)]) == 0
    md = (tmp_path / "reports" / "r" / "README.md").read_text()
    assert "--configfile w.yaml" in md and "`worlds`: [home-0]" in md
    wall = re.search(r"Wall time: ([0-9.]+) s \(this workflow run, from its start", md)
    assert wall is not None and float(wall.group(1)) >= 90.0
    assert cli.main(["report", "r", str(run.root), "--workflow-config", str(tmp_path / "none.yaml")]) == 2
