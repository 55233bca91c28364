"""navreport: tables from navigate --out folders, the world named from summary.json."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.artifacts import TABLES, write_table
from pipeline.replay.navigation import summarize
from pipeline.report import navigation as navreport

_FILL = {"int32": 1, "double": 0.5, "string": "x", "bool": False, "list<item: int32>": [1, 2]}


def _folder(root: Path, world: str, variant: str, success: list[bool]) -> Path:
    """A navigate --out folder with len(success) episodes of two steps each (values: the columns' types)."""
    d = root / "nav" / variant  # the layout's parent is not the world: the report must read summary.json
    d.mkdir(parents=True)
    n = len(success)
    ep = {c.name: [_FILL[str(c.type)]] * n for c in TABLES["episodes"].columns}
    ep.update(episode=list(range(n)), success=success, spl=[0.8 if s else 0.0 for s in success])
    ep.update(reason=["success" if s else "step-limit" for s in success], goal_kind=["map"] * n)
    traj = {c.name: [_FILL[str(c.type)]] * (2 * n) for c in TABLES["trajectories"].columns}
    traj.update(episode=[k // 2 for k in range(2 * n)], step=[k % 2 for k in range(2 * n)])
    write_table(d / "episodes.parquet", "episodes", ep)
    write_table(d / "trajectories.parquet", "trajectories", traj)
    summary = summarize(ep, traj)
    summary.update(world=f"/data/worlds/{world}", rejected_pairs={"split": 0, "distance": 0}, accepted_pairs=n)
    summary.update(map_components=1, controller="image")
    (d / "summary.json").write_text(json.dumps(summary))
    return d


def test_report_names_the_world_and_counts_success(tmp_path: Path) -> None:
    a = _folder(tmp_path / "a", "home-1", "image", [True, False, False, True])
    b = _folder(tmp_path / "b", "home-1", "privileged", [True, True, True, False])
    md = navreport.main([a, b], tmp_path / "out", figures=False)
    text = md.read_text()
    rows = [line for line in text.splitlines() if line.startswith("| home-1 | image |")]
    assert rows and "| 4 | 50.0 |" in rows[0]
    assert any(line.startswith("| home-1 | privileged | 4 | 75.0 |") for line in text.splitlines())
    assert "| nav |" not in text  # not the folder's parent
    runs = json.loads((tmp_path / "out" / "results.json").read_text())["runs"]
    assert runs[0]["variant"] == "image" and np.isclose(runs[0]["spl"], 0.4)  # (0.8 + 0.8) / 4
