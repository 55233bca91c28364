"""CLI: every command has --help; bad input is one line + exit 2; inspect reports artifacts."""

from __future__ import annotations

import json

import pytest

from pipeline import cli
from pipeline.artifacts import RunLayout, read_json, write_json, write_table
from pipeline.config import build_config
from pipeline.mapping import build

COMMANDS = [
    "simulate",
    "paths",
    "perturb",
    "posegt",
    "build",
    "gc",
    "reconstruct",
    "evaluate",
    "localize",
    "navigate",
    "navreport",
    "report",
    "inspect",
    "timings",
    "demo",
]


def test_every_command_is_listed_here() -> None:
    import argparse

    sub = next(a for a in cli.make_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert sorted(sub.choices) == sorted(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS)
def test_help_in_process(command, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([command, "--help"])
    assert exc.value.code == 0
    assert "usage: pipeline " + command in capsys.readouterr().out


def test_help_as_a_user_runs_it(cli):
    res = cli("--help")
    assert res.returncode == 0 and "simulate" in res.stdout and "inspect" in res.stdout
    res = cli("build", "--help")
    assert res.returncode == 0 and "--preset" in res.stdout


def test_missing_run_dir_is_one_line(cli, tmp_path):
    for args in (
        ["inspect", str(tmp_path / "nope")],
        ["evaluate", str(tmp_path / "nope"), "--gt", str(tmp_path)],
        ["localize", str(tmp_path / "nope"), "--stream", str(tmp_path)],
        ["reconstruct", str(tmp_path / "nope")],
        ["timings", str(tmp_path)],  # a folder Snakemake never ran in
    ):
        res = cli(*args)
        assert res.returncode == 2, args
        assert res.stderr.strip().splitlines()[-1].startswith("error: "), res.stderr
        assert "Traceback" not in res.stderr


def test_debug_shows_traceback(cli, tmp_path):
    res = cli("--debug", "inspect", str(tmp_path / "nope"))
    assert res.returncode != 0 and "Traceback" in res.stderr


def test_bad_config_file_names_it(cli, tmp_path, image_folder):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("build:\n  features:\n    max_keypoints: lots\n")
    res = cli("build", str(image_folder), "--out", str(tmp_path / "run"), "--config", str(cfg))
    assert res.returncode == 2 and "bad.yaml" in res.stderr.splitlines()[-1]
    res = cli("build", str(image_folder), "--out", str(tmp_path / "run"), "--preset", "nonsense")
    assert res.returncode == 2 and "unknown preset" in res.stderr


def test_run_dir_from_another_config_is_refused(image_folder, tmp_path):
    from pipeline.errors import UserError

    run = tmp_path / "run"
    build.main(build_config("fast"), image_folder, run, until="ingest")
    with pytest.raises(UserError, match=r"other settings.*preset fast -> sift"):
        build.main(build_config("sift"), image_folder, run, until="ingest")
    build.main(build_config("sift"), image_folder, run, until="ingest", force=True)
    with pytest.raises(UserError, match=r"graph.kmeans_k: default -> 7"):  # an explicit override is a new request
        build.main(build_config("sift", {"graph": {"kmeans_k": 7}}), image_folder, run, until="ingest")


def test_same_request_under_new_defaults_is_brought_up_to_date(image_folder, tmp_path, monkeypatch):
    """After an upgrade that changes a preset's default, the same request reuses the run folder."""
    from pipeline import config
    from pipeline.errors import UserError

    run = tmp_path / "run"
    build.main(build_config("fast"), image_folder, run, until="ingest")
    before = json.loads((run / "run.json").read_text())
    assert before["requested"] == {"preset": "fast", "overrides": {}}
    upgraded = {**config.PRESETS["fast"], "graph": {"loop_rule": "kmeans", "kmeans_k": 7}}
    monkeypatch.setitem(config.PRESETS, "fast", upgraded)  # the new version's preset
    build.main(build_config("fast"), image_folder, run, until="ingest")  # not refused
    after = json.loads((run / "run.json").read_text())
    assert after["build_hash"] != before["build_hash"] and after["config"]["graph"]["kmeans_k"] == 7
    old = {k: v for k, v in before.items() if k != "requested"}  # a run.json from before requests were recorded
    (run / "run.json").write_text(json.dumps(old))
    with pytest.raises(UserError, match="another config"):
        build.main(build_config("fast"), image_folder, run, until="ingest")


def test_second_build_is_locked_out(image_folder, tmp_path):
    from pipeline.errors import UserError

    run = RunLayout(tmp_path / "run")
    with build.run_lock(run), pytest.raises(UserError, match="locked"):
        build.main(build_config("fast"), image_folder, run.root, until="ingest")


def test_inspect_lists_artifacts(image_folder, tmp_path, capsys):
    run = RunLayout(tmp_path / "run")
    build.main(build_config("fast"), image_folder, run.root, until="ingest")
    write_table(run.edges, "edges", {"i": [0], "j": [1], "weight": [50.0], "kind": ["msf"]}, config_hash="c0ffee")
    write_json(run.graph_stats, {"vertices": 6, "edges": 1, "components": 5})
    assert cli.main(["inspect", str(run.root)]) == 0
    out = capsys.readouterr().out
    assert "images.parquet" in out and "edges.parquet" in out and "c0ffee" in out and "components=5" in out
    assert cli.main(["inspect", str(run.root), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    rows = {a["file"]: a for a in data["artifacts"]}
    assert rows["images.parquet"]["rows"] == 6 and rows["images.parquet"]["schema_version"] == 1
    assert rows["edges.parquet"]["config_hash"] == "c0ffee"
    assert data["graph"]["vertices"] == 6


def test_algorithm_version_bump_redoes_the_stage_and_what_follows(image_folder, tmp_path, monkeypatch):
    from pipeline import config as config_mod
    from pipeline.artifacts import read_meta

    run = RunLayout(tmp_path / "run")
    cfg = build_config("fast")
    build.main(cfg, image_folder, run.root, until="describe")
    before = {p: read_meta(p)["config_hash"] for p in (run.images, run.descriptors)}
    mtime = run.descriptors.stat().st_mtime_ns
    stages = read_json(run.run_json)["stages"]
    build.main(cfg, image_folder, run.root, until="describe")  # same code: nothing redone
    assert run.descriptors.stat().st_mtime_ns == mtime
    again = read_json(run.run_json)["stages"]
    # an up-to-date stage keeps the time of the computation that made its output, and says it checked
    assert again["describe"]["wall_time_s"] == stages["describe"]["wall_time_s"]
    assert again["describe"]["finished_at"] == stages["describe"]["finished_at"] and "checked_at" in again["describe"]
    bumped = {**config_mod.ALGORITHM_VERSIONS, "descriptors": config_mod.ALGORITHM_VERSIONS["descriptors"] + 1}
    monkeypatch.setattr(config_mod, "ALGORITHM_VERSIONS", bumped)  # encode.py imports it per call
    build.main(cfg, image_folder, run.root, until="describe")
    assert read_meta(run.images)["config_hash"] == before[run.images]  # upstream untouched
    assert read_meta(run.descriptors)["config_hash"] != before[run.descriptors]  # the bumped stage redone


def test_runs_sharing_a_feature_cache_share_the_vlad_descriptors(image_folder, tmp_path, monkeypatch):
    import shutil

    from PIL import Image

    from pipeline.artifacts import read_table
    from pipeline.mapping.descriptors import encode

    cfg = build_config("fast")
    cache = tmp_path / "cache" / "features"
    first = RunLayout(tmp_path / "first")
    build.main(cfg, image_folder, first.root, until="describe", feature_cache=cache)
    entries = list((cache / "vlad").iterdir())
    assert len(entries) == 1 and (entries[0] / "descriptors.parquet").is_file()

    def no_fit(*args, **kwargs):
        raise AssertionError("the second run fitted a vocabulary instead of reusing the shared one")

    monkeypatch.setattr(encode, "_fit", no_fit)
    second = RunLayout(tmp_path / "second")  # another method on the same images: copies, computes nothing
    build.main(build_config("fast+no-msf"), image_folder, second.root, until="describe", feature_cache=cache)
    assert second.descriptors.read_bytes() == first.descriptors.read_bytes()
    assert second.vocabulary.read_bytes() == first.vocabulary.read_bytes()
    monkeypatch.undo()

    # another image list (one photo more) is another entry, computed for itself
    grown = tmp_path / "grown"
    shutil.copytree(image_folder, grown)
    Image.open(next(image_folder.glob("*.jpg"))).transpose(Image.Transpose.FLIP_LEFT_RIGHT).save(grown / "new.jpg")
    third = RunLayout(tmp_path / "third")
    build.main(cfg, grown, third.root, until="describe", feature_cache=cache)
    assert len(list((cache / "vlad").iterdir())) == 2
    assert read_table(third.descriptors, "descriptors").num_rows == 7
