"""``inspect RUN``: every artifact present, with rows, schema version, creation time, config hash.

For the graph it also prints the stats of graph_stats.json; ``--json`` prints one JSON document.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pipeline.artifacts import RunLayout, read_json, read_meta
from pipeline.errors import UserError

__all__ = ["collect", "main"]


def collect(run_dir: Path) -> dict[str, Any]:
    """Describe the artifacts of ``run_dir`` (Parquet and JSON files, feature store, COLMAP db)."""
    run = RunLayout(run_dir)
    if not run.root.is_dir():
        raise UserError(run.root, "run directory not found")
    if not run.run_json.is_file():
        raise UserError(run.root, "not a run directory (no run.json)")
    info = read_json(run.run_json)
    out: dict[str, Any] = {
        "run": str(run.root),
        "preset": info.get("preset"),
        "build_hash": info.get("build_hash"),
        "source": info.get("source"),
        "wall_time_s": info.get("wall_time_s"),
        "artifacts": [],
    }
    for path in sorted(run.root.rglob("*.parquet")):
        if run.verify_chunks in path.parents or "cache" in path.relative_to(run.root).parts:
            continue
        entry: dict[str, Any] = {"file": path.relative_to(run.root).as_posix(), "kind": "parquet"}
        try:
            meta = read_meta(path)
            entry.update(
                table=meta.get("table"),
                rows=meta.get("rows"),
                schema_version=meta.get("schema_version"),
                created_at=meta.get("created_at"),
                config_hash=meta.get("config_hash"),
                producer=meta.get("producer"),
            )
        except UserError as exc:
            entry["error"] = exc.reason
        out["artifacts"].append(entry)
    for path in sorted(run.root.glob("*.json")):
        data = read_json(path)
        meta = data.get("_meta", {})
        out["artifacts"].append(
            {
                "file": path.name,
                "kind": "json",
                "created_at": meta.get("created_at"),
                "config_hash": meta.get("config_hash"),
            }
        )
    if run.features_dir.is_dir():
        from pipeline.mapping.features.store import FeatureStore

        n = sum(
            len(FeatureStore(run.features_dir, d.name).contents()) for d in run.features_dir.iterdir() if d.is_dir()
        )
        out["artifacts"].append({"file": "features/", "kind": "feature store", "rows": n})
    if run.colmap_db.is_file():
        out["artifacts"].append({"file": "colmap/database.db", "kind": "colmap database"})
    if run.graph_stats.is_file():
        stats = read_json(run.graph_stats)
        stats.pop("_meta", None)
        out["graph"] = stats
    if run.calibration.is_file():
        cal = read_json(run.calibration)
        out["calibration"] = {
            k: cal.get(k) for k in ("tau", "d_vpr", "fallback_used", "anchors", "status", "decision", "pinned_from")
        }
    from pipeline.mapping import history

    out["history"] = history.read(run)[-LAST_BUILDS:]
    return out


LAST_BUILDS = 10  # builds of RUN/history.parquet that inspect shows, count


def _history_lines(rows: list[dict[str, Any]]) -> list[str]:
    head = f"{'build':>5s} {'finished':20s} {'images':>6s} {'+new':>5s} {'~chg':>5s} {'mv':>4s} {'-del':>5s}"
    head += f" {'touch':>5s} {'matched':>7s} {'calibration':11s} {'wall_s':>8s}  slowest stage"
    lines = [head]
    for r in rows:
        st = r.get("stage_seconds") or {}
        slow = max(st.items(), key=lambda kv: kv[1]) if st else ("", 0.0)
        lines.append(
            f"{r['build']:5d} {r['finished_at']:20s} {r['images']:6d} {r['added']:5d} {r['changed']:5d} "
            f"{r['renamed']:4d} {r['removed']:5d} {r['touched']:5d} {r['pairs_verified']:7d} "
            f"{r['calibration']:11s} {r['wall_time_s']:8.1f}  {slow[0]} {slow[1]:.1f} s"
        )
    return lines


def main(run_dir: Path, as_json: bool = False) -> int:
    data = collect(run_dir)
    if as_json:
        print(json.dumps(data, indent=2, sort_keys=True))
        return 0
    print(f"run {data['run']}  preset={data['preset']}  build_hash={data['build_hash']}")
    print(f"source {data['source']}  wall_time_s={data['wall_time_s']}")
    print(f"{'artifact':34s} {'rows':>8s} {'schema':>6s}  {'created':20s}  config_hash")
    for a in data["artifacts"]:
        rows = "" if a.get("rows") is None else str(a["rows"])
        ver = "" if a.get("schema_version") is None else f"v{a['schema_version']}"
        line = f"{a['file']:34s} {rows:>8s} {ver:>6s}  {a.get('created_at') or '':20s}  {a.get('config_hash') or ''}"
        if a.get("error"):
            line += f"  ERROR: {a['error']}"
        print(line)
    if "calibration" in data:
        c = data["calibration"]
        print(f"calibration: tau={c['tau']} d_vpr={c['d_vpr']} fallback_used={c['fallback_used']}")
        if c.get("status"):
            print(f"calibration {c['status']}: {c.get('decision') or ''}")
    if "graph" in data:
        print("graph: " + ", ".join(f"{k}={v}" for k, v in sorted(data["graph"].items())))
    if data.get("history"):
        print(f"last {len(data['history'])} builds (RUN/history.parquet):")
        for line in _history_lines(data["history"]):
            print("  " + line)
    return 0
