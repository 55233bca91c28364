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

from pipeline.artifacts import RunLayout, fingerprint, is_fresh, read_table, write_table
from pipeline.config import BuildConfig, IngestConfig, config_hash
from pipeline.errors import UserError
from pipeline.log import progress

__all__ = ["Probe", "main", "probe", "scan", "walk_files"]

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


def main(cfg: BuildConfig, run: RunLayout) -> Path:
    """Write ``run.images`` for the folder recorded in run.json; raise when nothing is usable."""
    images_dir = run.images_root()
    if not images_dir.is_dir():
        raise UserError(images_dir, "image folder not found")
    chash = config_hash(cfg.ingest)
    files = walk_files(images_dir, cfg.ingest.follow_symlinks)
    listing = []
    for p in files:
        try:
            st = p.stat()
            listing.append((p.relative_to(images_dir).as_posix(), st.st_size, st.st_mtime_ns))
        except OSError:
            listing.append((p.relative_to(images_dir).as_posix(), -1, -1))
    fp = fingerprint(str(images_dir.resolve()), listing)
    if is_fresh(run.images, chash, fp):
        log.info("ingest: %s is up to date (%d files)", run.images, len(files))
        _check_usable(run.images, images_dir)
        return run.images

    probes = scan(images_dir, cfg.ingest)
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
    write_table(
        run.images,
        "images",
        {
            "image_id": list(range(len(probes))),
            "path": [p.path for p in probes],
            "sha256": [p.sha256 for p in probes],
            "width": [p.width for p in probes],
            "height": [p.height for p in probes],
            "status": [p.status for p in probes],
            "reason": [p.reason for p in probes],
            "duplicate_of": duplicate_of,
        },
        config_hash=chash,
        input_fingerprint=fp,
        extra={"images_root": str(images_dir)},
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
    _check_usable(run.images, images_dir)
    return run.images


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
