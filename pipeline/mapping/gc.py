"""``pipeline gc RUN``: reclaim the disk held by images that are no longer in the RUN.

A build never deletes cached work: a photo removed tonight may be back tomorrow, and the tables
(images, descriptors, candidates, verified, edges) already leave removed images out. ``gc`` deletes
what only removed (or rejected) contents use, under the RUN's current settings:

* the local features (``features/<features_hash>/shards/``) of every content that is not an accepted
  image: a shard with none left is deleted, one with some is rewritten with only those; and the
  feature stores of other settings or of an older store format (``features/<other hash>/``), which
  this RUN cannot read;
* verification chunks (``verify_chunks/<verify_hash>/chunk-*.parquet`` + ``.npz``): a chunk whose
  pairs all involve such a content is deleted; a chunk with some live pairs is rewritten with only
  those (the new chunk is written before the old one is deleted, so a kill in between leaves both,
  which the verifier reads as one);
* stale temporary files left by killed writers.

Folders that are links to a shared cache (``build --feature-cache`` / ``--verify-cache``) are left
alone: other runs use them. ``gc`` takes the run lock, so it never runs beside a build. It reports
the files and bytes freed; ``--dry-run`` only reports.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import RunLayout, atomic_path, read_meta, read_table, write_table
from pipeline.config import BuildConfig, from_dict
from pipeline.errors import UserError

__all__ = ["format_report", "main"]

log = logging.getLogger(__name__)


def _size(p: Path) -> int:
    try:
        return p.stat().st_size
    except OSError:
        return 0


def _live(run: RunLayout) -> set[str]:
    t = read_table(run.images, "images", columns=["sha256", "status"]).to_pydict()
    return {sha for sha, st in zip(t["sha256"], t["status"]) if st == "ok" and sha}


def _gc_other_stores(features_dir: Path, current: str, dry_run: bool, report: dict[str, Any]) -> None:
    """Feature stores of other settings or of an older store format (the run cannot read them)."""
    import shutil

    for store in sorted(p for p in features_dir.iterdir() if p.is_dir() and p.name != current):
        files = [f for f in store.rglob("*") if f.is_file()]
        report["features_files"] += len(files)
        report["features_bytes"] += sum(_size(f) for f in files)
        if not dry_run:
            shutil.rmtree(store)


def _gc_features(features_dir: Path, features_hash: str, live: set[str], dry_run: bool, report: dict[str, Any]) -> None:
    from pipeline.mapping.features.store import FeatureStore

    files, freed = FeatureStore(features_dir, features_hash).retain(live, dry_run=dry_run)
    report["features_files"] += files
    report["features_bytes"] += freed


def _gc_chunk(parquet: Path, live: set[str], dry_run: bool, report: dict[str, Any]) -> None:
    meta = read_meta(parquet)
    extra = meta.get("extra", {})
    sha = extra.get("sha256", {})
    t = read_table(parquet, "verified").to_pydict()
    keep = [k for k, (i, j) in enumerate(zip(t["i"], t["j"])) if sha.get(str(i)) in live and sha.get(str(j)) in live]
    if len(keep) == len(t["i"]):
        return
    npz = parquet.with_suffix(".npz")
    freed = _size(parquet) + _size(npz)
    report["chunk_pairs_dropped"] += len(t["i"]) - len(keep)
    if not keep:
        report["chunks_deleted"] += 1
        report["chunks_bytes"] += freed
        if not dry_run:
            parquet.unlink(missing_ok=True)  # the parquet is the completion marker: first
            npz.unlink(missing_ok=True)
        return
    report["chunks_rewritten"] += 1
    if dry_run:
        return
    with np.load(npz, allow_pickle=False) as z:
        off, matches, mask = z["offsets"], z["matches"], z["inlier_mask"]
    new_off = [0]
    parts_m, parts_k = [], []
    for k in keep:
        parts_m.append(matches[off[k] : off[k + 1]])
        parts_k.append(mask[off[k] : off[k + 1]])
        new_off.append(new_off[-1] + int(off[k + 1] - off[k]))
    stem = parquet.with_name(parquet.stem + "-gc")
    with atomic_path(str(stem) + ".npz") as tmp, open(tmp, "wb") as fh:
        np.savez(
            fh,
            offsets=np.asarray(new_off, np.int64),
            matches=np.concatenate(parts_m) if parts_m else np.zeros((0, 2), np.int32),
            inlier_mask=np.concatenate(parts_k) if parts_k else np.zeros(0, bool),
        )
    rows = {c: [t[c][k] for k in keep] for c in t}
    ids = {str(v) for c in ("i", "j") for v in rows[c]}
    write_table(
        str(stem) + ".parquet",
        "verified",
        rows,
        config_hash=meta.get("config_hash", ""),
        extra={**extra, "sha256": {k: v for k, v in sha.items() if k in ids}},
    )
    parquet.unlink(missing_ok=True)
    npz.unlink(missing_ok=True)
    report["chunks_bytes"] += freed - _size(Path(str(stem) + ".parquet")) - _size(Path(str(stem) + ".npz"))


def main(run: RunLayout, dry_run: bool = False) -> dict[str, Any]:
    """Delete (or with ``dry_run`` count) what only removed images use; returns the report."""
    from pipeline.mapping.build import run_lock
    from pipeline.mapping.features.store import features_hash
    from pipeline.mapping.verify import clean_temporaries, verify_hash

    info = run.run_info()
    if "config" not in info:
        raise UserError(run.run_json, "has no 'config' entry: not written by 'build'")
    cfg = from_dict(BuildConfig, info["config"], "run.json config")
    report: dict[str, Any] = {
        "run": str(run.root),
        "dry_run": dry_run,
        "features_files": 0,
        "features_bytes": 0,
        "chunks_deleted": 0,
        "chunks_rewritten": 0,
        "chunk_pairs_dropped": 0,
        "chunks_bytes": 0,
        "skipped": [],
    }
    with run_lock(run):
        if not run.images.is_file():
            raise UserError(run.images, "file not found: nothing to collect before a first build")
        live = _live(run)
        feats = run.features_dir / features_hash(cfg.features)
        if run.features_dir.is_symlink():
            report["skipped"].append(f"{run.features_dir} (a shared feature cache)")
        else:
            if feats.is_dir():
                _gc_features(run.features_dir, feats.name, live, dry_run, report)
            _gc_other_stores(run.features_dir, feats.name, dry_run, report)
        chunks = run.verify_chunks / verify_hash(cfg)
        if run.verify_chunks.is_symlink():
            report["skipped"].append(f"{run.verify_chunks} (a shared verification cache)")
        elif chunks.is_dir():
            if not dry_run:
                clean_temporaries(chunks)
            for parquet in sorted(chunks.glob("chunk-*.parquet")):
                try:
                    _gc_chunk(parquet, live, dry_run, report)
                except UserError:
                    log.warning("gc: leaving unreadable chunk %s", parquet)
    report["bytes_freed"] = report["features_bytes"] + report["chunks_bytes"]
    log.info("gc: %s", format_report(report))
    return report


def format_report(report: dict[str, Any]) -> str:
    """One paragraph: what was (or would be) deleted and the bytes freed."""
    verb = "would free" if report["dry_run"] else "freed"
    text = (
        f"gc {report['run']}: {verb} {report['bytes_freed']:,} bytes "
        f"({report['features_files']} feature files, {report['features_bytes']:,} bytes; "
        f"{report['chunks_deleted']} verification chunks deleted and {report['chunks_rewritten']} rewritten, "
        f"{report['chunk_pairs_dropped']} pairs dropped, {report['chunks_bytes']:,} bytes)"
    )
    if report["skipped"]:
        text += "; skipped " + ", ".join(report["skipped"])
    return text
