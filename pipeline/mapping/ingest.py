"""Ingest: walk an image folder and write RUN/images.parquet (the first stage).

Every regular file below the folder becomes one row, in sorted POSIX-path order (so ids are
deterministic): accepted photos get ``status='ok'``; everything else is kept with
``status='rejected'`` and a ``reason``. Rejected rows never reach later stages, and the run goes on.

What is handled, and how:

==========================  ===================================================================
input                       outcome
==========================  ===================================================================
zero-byte file              rejected: ``empty file``
not an image                rejected: ``not an image (...)``
truncated / corrupt image   rejected: ``corrupt image (...)`` (the whole image is decoded)
decompression bomb          rejected: ``too many pixels`` (header size > ``max_pixels``, before decoding)
tiny image                  rejected: ``too small``
16-bit, greyscale, CMYK,    accepted (the feature loader converts to 8-bit RGB)
palette, alpha
EXIF orientation            accepted; width/height are those after applying the orientation
unicode / spaces in names   accepted (paths are stored as UTF-8 strings)
exact duplicate (sha256)    rejected: ``duplicate of <path>``, ``duplicate_of`` = first image_id
symlink loop                the looping folder is skipped once (logged); nothing is read twice
broken symlink / unreadable rejected: ``unreadable (...)``
==========================  ===================================================================

An empty folder, or one where every file is rejected, is a one-line error (exit 2) — after
images.parquet is written, so the reasons can be read.
"""

from __future__ import annotations

import hashlib
import logging
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.artifacts import RunLayout, fingerprint, read_meta, read_table, write_table
from pipeline.config import BuildConfig, IngestConfig, config_hash
from pipeline.errors import UserError
from pipeline.log import progress
from pipeline.mapping.faults import fault_point

__all__ = ["Probe", "assign_ids", "main", "mark_rejected", "path_rank", "probe", "scan", "walk_files"]

log = logging.getLogger(__name__)

# EXIF orientations 5..8 swap width and height.
_TRANSPOSED = {5, 6, 7, 8}


@dataclass
class Probe:
    """What ingest learned about one file."""

    path: str
    sha256: str
    width: int
    height: int
    status: str
    reason: str | None


def walk_files(root: Path, follow_symlinks: bool = True) -> list[Path]:
    """All regular files (and file symlinks) under ``root``, sorted, each real folder entered once."""
    root = Path(root)
    found: list[Path] = []
    seen_dirs: set[str] = set()

    def visit(folder: Path) -> None:
        real = os.path.realpath(folder)
        if real in seen_dirs:
            log.warning("skipping %s: symlink loop back to %s", folder, real)
            return
        seen_dirs.add(real)
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError as exc:
            log.warning("cannot list %s: %s", folder, exc.strerror)
            return
        for entry in entries:
            p = Path(entry.path)
            try:
                is_link = entry.is_symlink()
                if entry.is_dir(follow_symlinks=follow_symlinks):
                    if is_link and not follow_symlinks:
                        continue
                    visit(p)
                elif is_link and not follow_symlinks:
                    continue
                else:
                    found.append(p)  # regular files, broken links, special files: probe decides
            except OSError:
                found.append(p)

    visit(root)
    return sorted(found, key=lambda q: q.relative_to(root).as_posix())


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def probe(path: Path, rel: str, cfg: IngestConfig) -> Probe:
    """Hash and fully decode one file; never raises for bad content."""
    from PIL import Image, UnidentifiedImageError

    def rejected(reason: str, sha: str = "") -> Probe:
        return Probe(rel, sha, 0, 0, "rejected", reason)

    if not path.is_file():
        if path.is_symlink() and not path.exists():
            return rejected("unreadable (broken symlink)")
        if not path.exists():
            return rejected("unreadable (vanished while scanning)")
        return rejected("not a regular file")
    try:
        size = path.stat().st_size
        if size == 0:
            return rejected("empty file", hashlib.sha256(b"").hexdigest())
        sha = _sha256(path)
    except OSError as exc:
        return rejected(f"unreadable ({exc.strerror or exc})")

    saved_limit = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # our own header check below applies cfg.max_pixels
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                w, h = im.size
                if w * h > cfg.max_pixels:
                    return rejected(f"too many pixels ({w}x{h} > {cfg.max_pixels})", sha)
                orientation = 1
                try:
                    orientation = int(im.getexif().get(0x0112, 1) or 1)
                except Exception:  # a broken EXIF block does not make the photo unusable
                    orientation = 1
                im.load()  # full decode: catches truncated and corrupt files
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        return rejected(f"too many pixels (decompression-bomb guard, limit {cfg.max_pixels})", sha)
    except UnidentifiedImageError:
        return rejected("not an image (unrecognised format)", sha)
    except (OSError, SyntaxError, ValueError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return rejected(f"corrupt image ({msg})", sha)
    finally:
        Image.MAX_IMAGE_PIXELS = saved_limit
    if orientation in _TRANSPOSED:
        w, h = h, w
    if min(w, h) < cfg.min_side:
        return rejected(f"too small ({w}x{h} < {cfg.min_side} px)", sha)
    return Probe(rel, sha, w, h, "ok", None)


def scan(images_dir: Path, cfg: IngestConfig) -> list[Probe]:
    """Probe every file under ``images_dir`` and mark exact duplicates."""
    files = walk_files(images_dir, cfg.follow_symlinks)
    rows: list[Probe] = []
    for p in progress(files, desc="ingest", total=len(files), unit="file"):
        rows.append(probe(p, p.relative_to(images_dir).as_posix(), cfg))
    return rows


# --------------------------------------------------------------------------- stable identity
def _base(row: dict[str, Any]) -> Probe | None:
    """The probe result an earlier build stored for a row, before duplicate marking; None when the
    row must be probed again (a file that was unreadable or vanished may be readable now)."""
    reason = row.get("reason") or ""
    if reason.startswith(("unreadable", "vanished")):
        return None
    if row.get("duplicate_of") is not None:  # a duplicate was an accepted image before marking
        return Probe(row["path"], row["sha256"], row["width"], row["height"], "ok", None)
    return Probe(row["path"], row["sha256"], row["width"], row["height"], row["status"], row["reason"])


def _previous(run: RunLayout, chash: str) -> tuple[list[dict[str, Any]], dict[str, tuple[int, int, str]], int]:
    """(rows of the last images.parquet, stat state path -> (size, mtime_ns, sha256) when it was
    written with the same ingest settings, next unused image_id)."""
    rows: list[dict[str, Any]] = []
    next_id = 0
    if run.images.is_file():
        try:
            rows = read_table(run.images, "images").to_pylist()
            meta = read_meta(run.images)
        except UserError:
            log.warning("ingest: %s is unreadable; every image gets a new id", run.images)
            rows, meta = [], {}
        ids = [int(r["image_id"]) for r in rows]
        next_id = int(meta.get("extra", {}).get("next_image_id", max(ids, default=-1) + 1))
        next_id = max(next_id, max(ids, default=-1) + 1)
    state: dict[str, tuple[int, int, str]] = {}
    if rows and run.ingest_state.is_file():
        try:
            if read_meta(run.ingest_state).get("config_hash") == chash:
                t = read_table(run.ingest_state, "ingest_state").to_pydict()
                state = {
                    p: (int(s), int(m), h) for p, s, m, h in zip(t["path"], t["size_bytes"], t["mtime_ns"], t["sha256"])
                }
        except UserError:
            state = {}
    return rows, state, next_id


def assign_ids(
    previous: list[dict[str, Any]], probes: list[Probe], next_id: int
) -> tuple[list[int], int, dict[str, list[int]]]:
    """Stable image ids for ``probes`` (sorted by path) given the rows of the previous build.

    A path seen before keeps its id (also when its content changed); a new path whose content
    equals that of a path that is gone (a moved or renamed file) takes over that id; any other new
    path gets the next unused id, in path order. Ids of removed files are retired, never reused.
    Returns (ids, next unused id, {'renamed': [...], 'removed': [...]}).
    """
    by_path = {r["path"]: int(r["image_id"]) for r in previous}
    present = {p.path for p in probes}
    gone: dict[str, list[int]] = {}
    for r in sorted(previous, key=lambda r: int(r["image_id"])):
        if r["path"] not in present and r["sha256"]:
            gone.setdefault(r["sha256"], []).append(int(r["image_id"]))
    ids: list[int] = []
    renamed: list[int] = []
    for pr in probes:
        if pr.path in by_path:
            ids.append(by_path[pr.path])
        elif pr.sha256 and gone.get(pr.sha256):
            ids.append(gone[pr.sha256].pop(0))
            renamed.append(ids[-1])
        else:
            ids.append(next_id)
            next_id += 1
    taken = set(ids)
    removed = sorted(int(r["image_id"]) for r in previous if int(r["image_id"]) not in taken)
    return ids, next_id, {"renamed": renamed, "removed": removed}


def path_rank(images: Any) -> dict[int, int]:
    """image_id -> position in sorted path order (``images``: a pandas/pyarrow table or dict of
    columns with image_id and path). Stages that break ties by image order use this rank, so a
    run whose ids grew over many builds decides ties exactly as a fresh build of the same images
    (where image_id == rank)."""
    if hasattr(images, "to_pydict"):
        images = images.to_pydict()
    elif hasattr(images, "to_dict"):
        images = {c: images[c].tolist() for c in ("image_id", "path")}
    order = sorted(zip(images["path"], images["image_id"]))
    return {int(i): k for k, (_, i) in enumerate(order)}


def _stat(path: Path) -> tuple[int, int]:
    try:
        st = path.stat()
        return int(st.st_size), int(st.st_mtime_ns)
    except OSError:
        return -1, -1


def main(cfg: BuildConfig, run: RunLayout) -> Path:
    """Write ``run.images`` for the folder recorded in run.json; raise when nothing is usable.

    Incremental: a file whose size and mtime match the stat state of the last build
    (``RUN/ingest_state.parquet``) is neither read nor decoded; any other file is hashed, and only
    content never seen before is decoded. images.parquet is rewritten only when its content
    changes, so a touched but unchanged file costs one hash and nothing downstream.
    """
    images_dir = run.images_root()
    if not images_dir.is_dir():
        raise UserError(images_dir, "image folder not found")
    chash = config_hash(cfg.ingest)
    files = walk_files(images_dir, cfg.ingest.follow_symlinks)
    listing = [(p.relative_to(images_dir).as_posix(), *_stat(p)) for p in files]
    previous, state, next_id = _previous(run, chash)
    retry = any(_base(r) is None for r in previous)  # unreadable or vanished rows are probed again
    if (
        not retry
        and previous
        and state
        and len(state) == len(listing)
        and all(state.get(r, (0, 0))[:2] == (s, m) for r, s, m in listing)
    ):
        log.info("ingest: %s is up to date (%d files)", run.images, len(files))
        _check_usable(run.images, images_dir)
        return run.images

    old_by_path = {r["path"]: r for r in previous}
    base_by_sha: dict[str, Probe] = {}
    for r in previous:
        b = _base(r)
        if b is not None and r["sha256"]:
            base_by_sha.setdefault(r["sha256"], b)
    counts = {"hashed": 0, "decoded": 0, "unchanged": 0, "touched": 0, "changed": 0, "added": 0}
    probes: list[Probe] = []
    stats: list[tuple[int, int]] = []
    for p, (rel, size, mtime) in progress(list(zip(files, listing)), desc="ingest", total=len(files), unit="file"):
        fault_point("ingest")
        old = old_by_path.get(rel)
        st = state.get(rel)
        base = _base(old) if old is not None else None
        if base is not None and st is not None and st[:2] == (size, mtime) and st[2] == old["sha256"] and size >= 0:
            probes.append(Probe(rel, base.sha256, base.width, base.height, base.status, base.reason))
            stats.append((size, mtime))
            counts["unchanged"] += 1
            continue
        sha = ""
        if size > 0 and p.is_file():
            try:
                sha = _sha256(p)
                counts["hashed"] += 1
            except OSError:
                sha = ""
        known = base_by_sha.get(sha) if sha else None
        if known is not None:
            probes.append(Probe(rel, sha, known.width, known.height, known.status, known.reason))
        else:
            probes.append(probe(p, rel, cfg.ingest))
            counts["decoded"] += 1
        stats.append((size, mtime))
        if old is None:
            counts["added"] += 1
        elif old["sha256"] == probes[-1].sha256:
            counts["touched"] += 1
        else:
            counts["changed"] += 1

    ids, next_id, moves = assign_ids(previous, probes, next_id)
    first_by_sha: dict[str, int] = {}
    duplicate_of: list[int | None] = []
    for idx, pr in enumerate(probes):
        dup = None
        if pr.status == "ok":
            if pr.sha256 in first_by_sha:
                dup = first_by_sha[pr.sha256]
                pr.status, pr.reason = "rejected", f"duplicate of {probes[dup].path}"
            else:
                first_by_sha[pr.sha256] = idx
        duplicate_of.append(dup)
    data = {
        "image_id": ids,
        "path": [p.path for p in probes],
        "sha256": [p.sha256 for p in probes],
        "width": [p.width for p in probes],
        "height": [p.height for p in probes],
        "status": [p.status for p in probes],
        "reason": [p.reason for p in probes],
        "duplicate_of": [None if d is None else ids[d] for d in duplicate_of],
    }
    # A renamed file is counted as removed + added above; report it as what it is.
    counts["renamed"] = len(moves["renamed"])
    counts["added"] -= counts["renamed"]
    counts["removed"] = len(moves["removed"])
    changes = {**counts, "removed_ids": moves["removed"], "renamed_ids": moves["renamed"]}
    same = previous and _same_rows(previous, data) and read_meta(run.images).get("config_hash") == chash
    if not same:
        write_table(
            run.images,
            "images",
            data,
            config_hash=chash,
            input_fingerprint=fingerprint(str(images_dir.resolve())),
            extra={"images_root": str(images_dir), "next_image_id": next_id},
        )
    # the stat state is written after images.parquet: a kill in between only costs hashes next time
    write_table(
        run.ingest_state,
        "ingest_state",
        {
            "path": [p.path for p in probes],
            "size_bytes": [s for s, _ in stats],
            "mtime_ns": [m for _, m in stats],
            "sha256": [p.sha256 for p in probes],
        },
        config_hash=chash,
        extra={"changes": changes},
    )
    ok = sum(p.status == "ok" for p in probes)
    reasons: dict[str, int] = {}
    for p in probes:
        if p.status != "ok":
            key = (p.reason or "").split(" (")[0].split(" of ")[0]
            reasons[key] = reasons.get(key, 0) + 1
    log.info(
        "ingest: %d files, %d ok, %d rejected %s -> %s",
        len(probes),
        ok,
        len(probes) - ok,
        dict(sorted(reasons.items())) if reasons else "",
        run.images,
    )
    log.info(
        "ingest: %d added, %d changed, %d renamed, %d removed, %d touched (hash only), %d unchanged; "
        "%d files hashed, %d decoded%s",
        counts["added"],
        counts["changed"],
        counts["renamed"],
        counts["removed"],
        counts["touched"],
        counts["unchanged"],
        counts["hashed"],
        counts["decoded"],
        "" if not same else "; images.parquet unchanged",
    )
    _check_usable(run.images, images_dir)
    return run.images


def _same_rows(previous: list[dict[str, Any]], data: dict[str, list[Any]]) -> bool:
    """True when ``data`` (columns) holds exactly the rows of ``previous``."""
    if len(previous) != len(data["path"]):
        return False
    keys = list(data)
    rows = [dict(zip(keys, vals)) for vals in zip(*(data[k] for k in keys))]
    return [{k: r[k] for k in keys} for r in previous] == rows


def mark_rejected(run: RunLayout, reasons: dict[str, str]) -> int:
    """Mark the accepted images whose ``path`` is a key of ``reasons`` as rejected with that reason
    (a file that vanished or became unreadable after ingest); returns how many rows changed. Later
    stages leave them out; the next ingest probes the path again (it may be back)."""
    if not reasons:
        return 0
    meta = read_meta(run.images)
    t = read_table(run.images, "images").to_pydict()
    changed = 0
    for k, (path, status) in enumerate(zip(t["path"], t["status"])):
        if status == "ok" and path in reasons:
            t["status"][k], t["reason"][k] = "rejected", reasons[path]
            changed += 1
    if changed:
        write_table(
            run.images,
            "images",
            t,
            config_hash=meta.get("config_hash", ""),
            input_fingerprint=meta.get("input_fingerprint", ""),
            extra=meta.get("extra", {}),
        )
    return changed


def _check_usable(images_parquet: Path, images_dir: Path) -> None:
    table = read_table(images_parquet, "images", columns=["status", "reason"])
    status = table.column("status").to_pylist()
    if not status:
        raise UserError(images_dir, "no files found (empty image collection)")
    if "ok" not in status:
        reasons = sorted({r.split(" (")[0] for r in table.column("reason").to_pylist() if r})
        raise UserError(
            images_dir, f"all {len(status)} files were rejected ({'; '.join(reasons)}); see {images_parquet}"
        )
