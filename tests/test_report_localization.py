"""The localization report: aggregation by hand, and end to end on replays of synthetic worlds."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from pipeline.artifacts import DatasetLayout, RunLayout
from pipeline.config import LocalizeConfig
from pipeline.replay import localize
from pipeline.replay.sources.sim import make_world, write_synthetic
from pipeline.report import localization as locrep


def _rec(world: str, cond: str, method: str, acc: float, stream: str = "s0") -> dict:
    return {
        "world": world,
        "condition": cond,
        "method": method,
        "accuracy": acc,
        "stream": stream,
        "frames": 10,
        "vertices": 5,
    }


def test_aggregate_means_streams_then_worlds() -> None:
    recs = [
        _rec("a", "clean", "bpl", 0.8, "s0"),
        _rec("a", "clean", "bpl", 1.0, "s1"),  # world a: 0.9
        _rec("b", "clean", "bpl", 0.5),  # world b: 0.5
        _rec("a", "clean", "vpr", 0.7),
        {**_rec("b", "clean", "vpr", 0.0), "accuracy": None},  # no ground truth: ignored
    ]
    cells = locrep.aggregate(recs)
    bpl = cells[("clean", "bpl")]
    assert bpl["worlds"] == pytest.approx({"a": 0.9, "b": 0.5})
    assert bpl["mean"] == pytest.approx(0.7) and bpl["std"] == pytest.approx(0.2)
    assert cells[("clean", "vpr")]["n_worlds"] == 1


def test_targets_flag_a_baseline_above_bpl() -> None:
    recs = [_rec("a", "clean", "bpl", 0.9), _rec("a", "clean", "seq", 0.95), _rec("a", "clean", "vpr", 0.5)]
    recs += [_rec("a", c, "bpl", 0.96) for c in locrep.PERTURBED]
    text = "\n".join(locrep._targets(locrep.aggregate(recs)).text)
    assert "0.900 (NOT met)" in text
    assert "Baseline `seq`" in text and "does not hold" in text
    assert "BPL above `vpr` (0.500): met" in text
    assert "four perturbations: 0.960 (met)" in text


def _synthetic_run(root: Path, name: str, seed: int) -> tuple[RunLayout, DatasetLayout]:
    world = make_world("loop", size=24, steps=60, query_noise=2.2, seed=seed, alias_share=0.3)
    run, ds = write_synthetic(world, root)
    moved = DatasetLayout(Path(shutil.move(str(ds.root), str(root / name))))
    info = json.loads(run.run_json.read_text())
    info.update(dataset_root=str(moved.root), images_root=str(moved.images_dir))
    run.run_json.write_text(json.dumps(info))
    return run, moved


def test_report_from_real_replays(tmp_path, cli) -> None:
    runs = []
    for k, name in enumerate(("world-a", "world-b")):
        run, ds = _synthetic_run(tmp_path / name, name, seed=20 + k)
        for method in ("bpl", "bpl-k1", "vpr", "seq", "placenav"):
            localize.main(LocalizeConfig(), run, ds.stream("walk"), method=method)
        runs.append(run.root)
    res = cli("report", "syn", *map(str, runs), "--localization", "--out-root", str(tmp_path / "reports"))
    assert res.returncode == 0, res.stderr
    out = tmp_path / "reports" / "syn"
    readme = (out / "README.md").read_text()
    assert (out / "index.html").is_file() and (out / "belief.png").stat().st_size > 1000
    report = json.loads((out / "report.json").read_text())
    assert len(report["records"]) == 10 and {r["world"] for r in report["records"]} == {"world-a", "world-b"}
    # the table holds the mean over the two worlds of what the replays measured
    accs = [r["accuracy"] for r in report["records"] if r["method"] == "bpl"]
    mean = sum(accs) / 2
    row = next(line for line in readme.splitlines() if line.startswith("| bpl | BPL (Ours)"))
    assert f"{mean:.3f} ±" in row and "0.9549" in row
    assert "## BPL ablation" in readme and "| bpl-k1 |" in readme
    assert "## Per world (clean query streams)" in readme and "| world-a |" in readme
    support = [r["route_support"] for r in report["records"] if r["method"] == "bpl"]
    assert all(s is None or 0.0 <= s <= 1.0 for s in support) and "route steps in 3 hops" in readme
    assert "Perturbed conditions were not replayed" in readme
    assert "replays' wall time" in readme
    # a summary file opens the report; --wall-time replaces the summed wall time
    summary = tmp_path / "summary.md"
    summary.write_text("- First point, from a real run.\n\n- Second point.\n")
    args = ("--summary", str(summary), "--wall-time", "1234.5")
    res = cli("report", "syn", *map(str, runs), "--localization", "--out-root", str(tmp_path / "reports"), *args)
    assert res.returncode == 0, res.stderr
    readme = (out / "README.md").read_text()
    assert readme.index("## How this was produced") < readme.index("## Provenance")
    assert "- First point, from a real run." in readme and "- Second point." in readme
    assert "Wall time: 1234.5 s (the run behind the report" in readme
    assert "First point" in (out / "index.html").read_text()
    res = cli("report", "syn", *map(str, runs), "--localization", "--summary", str(tmp_path / "none.md"))
    assert res.returncode == 2 and "none.md" in res.stderr


def test_report_errors(tmp_path, cli) -> None:
    run, _ds = _synthetic_run(tmp_path / "w", "w", seed=1)
    res = cli("report", "x", str(run.root), "--localization", "--out-root", str(tmp_path / "r"))
    assert res.returncode == 2 and "no localization replays" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_protocols_get_their_own_tables() -> None:
    recs = [_rec("a", "clean", "bpl", 0.9, "path00"), _rec("a", "clean", "vpr", 0.8, "path01")]
    recs += [_rec("a", "clean", "bpl", 0.5, "stream00"), _rec("a", "clean", "vpr", 0.6, "stream00")]
    for r in recs:
        r["protocol"] = locrep.protocol_of(r["stream"])
    secs = locrep.protocol_tables(recs)
    titles = [s.title for s in secs]
    first_path = next(i for i, t in enumerate(titles) if t.startswith("Node paths: BPL vs baselines"))
    first_cont = next(i for i, t in enumerate(titles) if t.startswith("Continuous streams: BPL vs baselines"))
    assert first_path < first_cont  # the paper's protocol first
    paths_main = secs[first_path].rows
    assert paths_main[0][0] == "bpl" and paths_main[0][2].startswith("0.900")
    assert secs[first_cont].rows[0][2].startswith("0.500")
    # a single protocol keeps the plain titles
    assert locrep.protocol_tables(recs[2:])[0].title == "BPL vs baselines (clean query streams)"
    assert locrep.protocol_of("stream00") == "continuous" and locrep.protocol_of("query") == "continuous"
    # the map-view twins of the node paths get tables of their own, between the two
    views = [_rec("a", "rot+crop", "bpl", 0.7, "view00"), _rec("a", "clean", "bpl", 1.0, "view00")]
    for r in views:
        r["protocol"] = locrep.protocol_of(r["stream"])
    titles = [s.title for s in locrep.protocol_tables(recs + views)]
    order = [next(i for i, t in enumerate(titles) if t.startswith(p)) for p in ("Node", "Map views", "Continuous")]
    assert order == sorted(order) and locrep.protocol_of("view00") == "map-view"
    targets = next(s for s in locrep.protocol_tables(views) if s.title.startswith("Targets"))
    assert "not a target" in targets.text[0] and not any("0.955" in t for t in targets.text)
    assert any("0.93" in t for t in targets.text)  # the perturbation target is scored


def test_pose_oracle_by_hand(tmp_path) -> None:
    from pipeline.artifacts import write_table

    ds = tmp_path / "ds"
    # node 0 at x=0 facing +x and -x; node 1 at x=1 facing +x only
    write_table(
        ds / "images.parquet",
        "dataset_images",
        {
            "image_id": [0, 1, 2],
            "file": ["a.jpg", "b.jpg", "c.jpg"],
            "node_id": [0, 0, 1],
            "x_m": [0.0, 0.0, 1.0],
            "y_m": [0.0, 0.0, 0.0],
            "yaw_rad": [0.0, 3.14159, 0.0],
        },
    )
    write_table(
        ds / "streams" / "s" / "frames.parquet",
        "frames",
        {
            "t": [0.0, 1.0, 2.0],
            "file": ["0.jpg", "1.jpg", "2.jpg"],
            "x_m": [0.1, 0.9, 0.9],
            "y_m": [0.0, 0.0, 0.0],
            "yaw_rad": [0.0, 0.0, 3.14159],  # the last faces -x: only node 0 has such a view
            "node_id": [0, 1, 1],
            "difficult": [False, False, False],
        },
    )
    assert locrep.pose_oracle(ds, "s") == pytest.approx(2 / 3)
    assert locrep.pose_oracle(ds, "missing") is None


def test_query_pyramid_variants_stand_beside_their_method() -> None:
    recs = []
    for w, base in (("a", 0.5), ("b", 0.7)):
        for c in ("clean", *locrep.PERTURBED):
            recs += [_rec(w, c, "bpl", base), _rec(w, c, "bpl-pyr3", base + 0.2), _rec(w, c, "vpr", base - 0.1)]
    sec = next(s for s in locrep.tables(recs) if s.title == "Query pyramid")
    assert sec.headers == ["condition", "bpl", "bpl-pyr3"]  # vpr has no pyramid variant here
    crop = next(r for r in sec.rows if r[0] == "rot+crop")
    assert crop[1].startswith("0.600 ±") and crop[2].startswith("0.800 ±")
    assert sec.rows[-1][0] == "average of the 4 perturbations" and sec.rows[-1][2].startswith("0.800")
    assert all(s.title != "Other methods (clean query streams)" for s in locrep.tables(recs))


def test_verified_variants_state_the_weight_they_ran_with() -> None:
    recs = []
    for w, base in (("a", 0.5), ("b", 0.7)):
        for c in ("clean", *locrep.PERTURBED):
            recs += [
                _rec(w, c, "bpl", base),
                {**_rec(w, c, "bpl-verify", base + 0.3), "verify_top": 10, "verify_weight": 100.0},
            ]
    sec = next(s for s in locrep.tables(recs) if s.title == "Verified likelihood")
    assert sec.headers == ["condition", "bpl", "bpl-verify"]
    assert "10 nearest map vertices" in sec.text[0] and "log-likelihood of 100 " in sec.text[0]
    crop = next(r for r in sec.rows if r[0] == "rot+crop")
    assert crop[1].startswith("0.600 ±") and crop[2].startswith("0.900 ±")


def test_guided_verification_sits_beside_its_base_method() -> None:
    recs = []
    for w, base in (("a", 0.5), ("b", 0.7)):
        for c in ("clean", *locrep.PERTURBED):
            recs += [
                _rec(w, c, "bpl", base),
                {**_rec(w, c, "bpl-verify", base + 0.2), "verify_top": 10, "verify_weight": 100.0},
                {**_rec(w, c, "bpl-verify-guided", base + 0.25), "verify_top": 10, "verify_guided": 5},
            ]
    sec = next(s for s in locrep.tables(recs) if s.title == "Verified likelihood")
    assert sec.headers == ["condition", "bpl", "bpl-verify", "bpl-verify-guided"]
    assert "also the 5 vertices the filter's prediction ranks highest" in sec.text[0]
    crop = next(r for r in sec.rows if r[0] == "rot+crop")
    assert crop[3].startswith("0.850 ±")
