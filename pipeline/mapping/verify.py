"""Stage 5: geometric verification of every retrieval candidate, in parallel on Dask, resumable, incremental.

Every candidate pair (i, j) of ``candidates.parquet`` is matched with :func:`pipeline.mapping.matching.match_pair`
(LightGlue or MNN, then MAGSAC or COLMAP's two-view estimator) and the result is written to
``verified.parquet`` (i, j, distance, num_matches, inliers, model), sorted by (i, j).

Result cache (resume and nightly re-builds)
-------------------------------------------
Results are keyed on image CONTENT, not on image ids: ``(sha256_lo, sha256_hi, verify_hash)`` where
``sha256_lo < sha256_hi`` are the two images' SHA-256 and ``verify_hash`` hashes the matcher settings and
the feature config (:func:`verify_hash`). Each pair is always matched in that content order, so its
result does not depend on the ids ingest happened to give the images. The cache is the folder
``RUN/verify_chunks/<verify_hash>/``; every finished chunk of pairs is two files written atomically:

* ``chunk-<k>-<digest>.parquet``: table ``verified`` for the chunk's pairs (ids of the run that wrote it);
  its ``ulvn.extra`` holds ``sha256`` (image_id -> SHA-256 of those ids) and ``verify_hash``.
  The parquet is written last, so it is the completion marker of the chunk.
* ``chunk-<k>-<digest>.npz``: the pairs' matches, ``offsets`` int64 [P+1], ``matches`` int32 [T x 2] and
  ``inlier_mask`` bool [T]; rows ``offsets[p]:offsets[p+1]`` belong to row p of the parquet; column 0
  indexes the keypoints of the image with the SMALLER SHA-256 (read them with :func:`iter_matches`,
  which turns them into (i, j) order). The COLMAP export reads the inlier matches from here.

Beside them, one consolidated index of the folder, ``index.parquet`` (table ``verify_index``): a row per
pair of every chunk (lo, hi, num_matches, inliers, model, chunk name, row in the chunk), sorted by (chunk,
row). A lookup reads the index and the folder listing, then opens only the chunks that hold the pairs it
wants: reuse opens none (the results are in the index), :func:`iter_matches` opens one ``.npz`` per chunk
it needs, one at a time. The index is rewritten (atomically) when a verification has written new chunks,
and by a read that finds it stale: chunks the listing has and the index lacks (a killed run's, a
concurrent run's, a cache written before the index existed) are read and added, listed chunks that are
gone (gc) are dropped; a missing or unreadable index is rebuilt from the chunks. It is a cache of the
chunks, never their replacement: deleting it costs one read of every chunk. When two chunks hold the
same pair, the one whose name sorts first wins, as before the index.

A run killed at any point (even ``kill -9``) leaves only complete chunks; the next run indexes every
chunk of the folder, matches only the pairs that are missing and writes the same ``verified.parquet``
as an uninterrupted run. A re-build on a grown folder reuses every pair whose two images were verified
before with the same settings (ids may shift; the join is by SHA-256) and matches only the new pairs.
Calibration writes its anchor-vs-all pairs into the same cache, so verification reuses them too.
The folder only grows; delete it to reclaim space (the next run then re-matches everything).

Parallelism: a local ``distributed.LocalCluster`` with ``cfg.verify.workers`` processes and one thread
each; ``cfg.verify.scheduler`` connects to an existing scheduler instead (its workers must see the run
folder at the same path). With one worker, or fewer than two chunks per worker, the work runs in this process.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.artifacts import (
    RunLayout,
    atomic_path,
    file_fingerprint,
    fingerprint,
    is_fresh,
    iter_batches,
    read_meta,
    read_table,
    write_table,
)
from pipeline.config import ALGORITHM_VERSIONS, BuildConfig, config_hash
from pipeline.errors import UserError
from pipeline.mapping.faults import fault_point
from pipeline.mapping.matching import MODEL_NONE
from pipeline.mapping.tasks import run_tasks

__all__ = [
    "INDEX_NAME",
    "STALE_TEMPORARY_S",
    "clean_temporaries",
    "iter_matches",
    "load_image_table",
    "load_matches",
    "main",
    "read_verified",
    "stage_hash",
    "verify_hash",
    "verify_pairs",
    "write_chunk",
]

log = logging.getLogger(__name__)

MODEL_UNVERIFIED = "unverified"


def verify_hash(cfg: BuildConfig) -> str:
    """Hash of everything a pair's verification result depends on (matcher, RANSAC, features)."""
    from pipeline.mapping.matching import feature_store

    v = cfg.verify
    return config_hash(
        "verify-cache-v1",
        ALGORITHM_VERSIONS["verify"],
        feature_store(cfg, ".").config_hash,
        v.matcher,
        v.ransac,
        v.ransac_threshold_px,
        v.ransac_confidence,
        v.ransac_max_iters,
        v.mnn_max_ratio,
        v.min_matches,
    )


def stage_hash(cfg: BuildConfig) -> str:
    """Config hash recorded in verified.parquet (the cache hash plus whether verification is on)."""
    return config_hash("verify", verify_hash(cfg), cfg.verify.enabled)


def load_image_table(run: RunLayout) -> pd.DataFrame:
    """images.parquet as a DataFrame (image_id, path, sha256, width, height, status, ...)."""
    return read_table(run.images, "images").to_pandas()


def read_verified(run: RunLayout, columns: list[str]) -> tuple[dict[str, np.ndarray], np.ndarray, bool]:
    """Numeric ``columns`` of verified.parquet, read one row group at a time, with what its ``model``
    column says, compared in Arrow (never E Python strings): a mask [E] of the pairs whose model is
    not 'none', and whether the run is unverified (it has pairs and every one is 'unverified')."""
    import pyarrow.compute as pc

    parts: dict[str, list[np.ndarray]] = {c: [] for c in columns}
    modelled: list[np.ndarray] = []
    unverified, n = True, 0
    for b in iter_batches(run.verified, "verified", columns=[*columns, "model"]):
        for c in columns:
            parts[c].append(b.column(c).to_numpy(zero_copy_only=False))
        m = b.column("model")
        modelled.append(np.asarray(pc.not_equal(m, MODEL_NONE).to_numpy(zero_copy_only=False), bool))
        unverified = unverified and bool(pc.all(pc.equal(m, MODEL_UNVERIFIED)).as_py() is not False)
        n += b.num_rows
    types = {"i": np.int32, "j": np.int32, "distance": np.float32, "num_matches": np.int32, "inliers": np.int32}
    out = {c: np.concatenate(v) if v else np.zeros(0, types.get(c, np.float64)) for c, v in parts.items()}
    return out, np.concatenate(modelled) if modelled else np.zeros(0, bool), unverified and n > 0


# --------------------------------------------------------------------------- worker side


def write_chunk(
    out_stem: str,
    rows: dict[str, list[Any]],
    sha_of: dict[str, str],
    offsets: list[int],
    matches: list[np.ndarray],
    masks: list[np.ndarray],
    vhash: str,
) -> Path:
    """Write one chunk's two cache files (the ``.npz`` first, the parquet, its completion marker, last).

    rows: columns i, j, distance, num_matches, inliers, model of table ``verified``; sha_of: image id
    (as a string) -> SHA-256; matches / masks: per pair, [K x 2] int32 in SHA-256 order and [K] bool,
    with ``offsets`` their running sum [P+1]. Returns the parquet's path.
    """
    parquet = Path(out_stem + ".parquet")
    with atomic_path(out_stem + ".npz") as tmp, open(tmp, "wb") as fh:
        np.savez(
            fh,
            offsets=np.asarray(offsets, np.int64),
            matches=np.concatenate(matches) if matches else np.zeros((0, 2), np.int32),
            inlier_mask=np.concatenate(masks) if masks else np.zeros(0, bool),
        )
    write_table(
        parquet,
        "verified",
        rows,
        config_hash=vhash,
        extra={"sha256": sha_of, "verify_hash": vhash, "match_columns": "sha256-order"},
    )
    return parquet


def _match_chunk(
    cfg: BuildConfig,
    features_dir: str,
    rows: list[tuple[int, int, str, str, float]],
    out_stem: str,
    vhash: str,
) -> dict[str, Any]:
    """Verify one chunk of pairs and write its two cache files; runs on a Dask worker.

    rows: (i, j, sha256_i, sha256_j, distance) with i < j. Features are read once per image per chunk.
    Returns the results as plain lists (i, j, num_matches, inliers, model, lo, hi), the chunk's name
    and the compute time.
    """
    from pipeline.mapping.features.store import LocalFeatures
    from pipeline.mapping.matching import feature_store, match_pair

    t0 = time.perf_counter()
    store = feature_store(cfg, features_dir)
    feats: dict[str, LocalFeatures] = {}

    def get(sha: str) -> LocalFeatures:
        f = feats.get(sha)
        if f is None:
            if store.has(sha):
                f = store.read(sha)
            else:
                log.warning("no stored features for image %s; it gets no matches", sha[:12])
                f = LocalFeatures(
                    np.zeros((0, 2), np.float32),
                    np.zeros(0, np.float32),
                    np.zeros((0, 1), np.float32),
                    (1, 1),
                    (1, 1),
                    "",
                )
            feats[sha] = f
        return f

    out: dict[str, list[Any]] = {k: [] for k in ("i", "j", "distance", "num_matches", "inliers", "model")}
    keys: dict[str, list[str]] = {"lo": [], "hi": []}
    offsets = [0]
    all_matches: list[np.ndarray] = []
    all_masks: list[np.ndarray] = []
    sha_of: dict[str, str] = {}
    for i, j, si, sj, dist in rows:
        lo, hi = (si, sj) if si <= sj else (sj, si)
        keys["lo"].append(lo)
        keys["hi"].append(hi)
        r = match_pair(cfg, get(lo), get(hi))
        out["i"].append(int(i))
        out["j"].append(int(j))
        out["distance"].append(float(dist))
        out["num_matches"].append(int(r.num_matches))
        out["inliers"].append(int(r.inliers))
        out["model"].append(r.model)
        all_matches.append(np.asarray(r.matches, np.int32).reshape(-1, 2))
        all_masks.append(np.asarray(r.inlier_mask, bool).reshape(-1))
        offsets.append(offsets[-1] + len(r.matches))
        sha_of[str(int(i))] = si
        sha_of[str(int(j))] = sj
    parquet = write_chunk(out_stem, out, sha_of, offsets, all_matches, all_masks, vhash)
    out.update(keys)
    out["chunk"] = [parquet.stem]
    out["seconds"] = [time.perf_counter() - t0]
    return out


# --------------------------------------------------------------------------- driver side


def _run_chunks(
    cfg: BuildConfig, features_dir: Path, tasks: list[tuple[list[Any], str]], vhash: str, desc: str
) -> Iterator[dict[str, Any]]:
    """Run :func:`_match_chunk` for every (rows, out_stem) task (:func:`pipeline.mapping.tasks.run_tasks`);
    yields results as they finish."""
    calls = [(cfg, str(features_dir), rows, stem, vhash) for rows, stem in tasks]
    yield from run_tasks(
        _match_chunk, calls, scheduler=cfg.verify.scheduler, workers=cfg.verify.workers, desc=desc, unit="chunk"
    )


STALE_TEMPORARY_S = 3600.0  # a chunk's temporary file older than this was left by a killed writer, s


def clean_temporaries(folder: Path, older_than_s: float = STALE_TEMPORARY_S) -> None:
    """Remove temporary files a killed writer left behind (finished files are renamed, never partial).

    Only those older than ``older_than_s``: the cache folder is shared by concurrent runs (every
    method of a benchmark world), and a younger temporary may be another process's write in flight.
    """
    if folder.is_dir():
        now = time.time()
        for p in folder.glob(".*.tmp*"):
            try:
                if now - p.stat().st_mtime > older_than_s:
                    p.unlink(missing_ok=True)
            except FileNotFoundError:  # renamed into place meanwhile
                pass


INDEX_NAME = "index.parquet"  # the cache folder's consolidated index (table verify_index)
_INDEX_COLUMNS = ["lo", "hi", "num_matches", "inliers", "model", "chunk", "row"]


def _empty_index() -> pd.DataFrame:
    return pd.DataFrame(
        {c: pd.Series(dtype=object if c in ("lo", "hi", "model", "chunk") else np.int64) for c in _INDEX_COLUMNS}
    )


def _read_chunk_table(parquet: Path) -> tuple[dict[str, Any], pd.DataFrame]:
    """A chunk's ``ulvn.extra`` and its verified rows (the one place a chunk's parquet is read)."""
    extra = read_meta(parquet).get("extra", {})
    return extra, read_table(parquet, "verified", columns=["i", "j", "num_matches", "inliers", "model"]).to_pandas()


def _chunk_index(parquet: Path) -> pd.DataFrame | None:
    """The index rows of one finished chunk, None when it is unreadable or has no content keys."""
    try:
        extra, t = _read_chunk_table(parquet)
    except UserError:
        log.warning("ignoring unreadable verification chunk %s", parquet)
        return None
    sha = extra.get("sha256", {})
    si = t["i"].astype(str).map(sha)
    sj = t["j"].astype(str).map(sha)
    if si.isna().any() or sj.isna().any():
        log.warning("ignoring verification chunk without content keys %s", parquet)
        return None
    swap = si > sj
    return pd.DataFrame(
        {
            "lo": np.where(swap, sj, si),
            "hi": np.where(swap, si, sj),
            "num_matches": t["num_matches"].to_numpy(),
            "inliers": t["inliers"].to_numpy(),
            "model": t["model"].to_numpy(),
            "chunk": parquet.stem,
            "row": np.arange(len(t)),
        }
    )


def _write_index(folder: Path, index: pd.DataFrame) -> None:
    """Write the index atomically; a folder this process cannot write (a shared cache) keeps none."""
    data = {c: index[c].to_numpy() for c in _INDEX_COLUMNS if c not in ("lo", "hi", "model", "chunk")}
    for c in ("lo", "hi", "model", "chunk"):
        data[c] = index[c].astype(str).tolist()
    try:
        write_table(folder / INDEX_NAME, "verify_index", data, extra={"chunks": int(index["chunk"].nunique())})
    except OSError as exc:
        log.info("verification cache index not written (%s); it is rebuilt in memory on each read", exc)


def _load_index(folder: Path, fresh: list[pd.DataFrame] | None = None) -> pd.DataFrame:
    """Every pair of every finished chunk of ``folder`` (duplicates kept), sorted by (chunk, row).

    Reads ``index.parquet`` and the folder listing; reads the chunks the index lacks (``fresh``:
    index rows of chunks this process has just written, so they need no read), drops those that are
    gone, and rewrites the index when it changed.
    """
    if not folder.is_dir():
        return _empty_index()
    listed = sorted(p.stem for p in folder.glob("chunk-*.parquet"))
    path = folder / INDEX_NAME
    index = _empty_index()
    if path.is_file():
        try:
            index = read_table(path, "verify_index").to_pandas()
        except UserError as exc:
            log.warning("verification cache index unreadable (%s); rebuilding it from the chunks", exc)
    have = set(index["chunk"].unique())
    known = set(listed)
    gone = have - known
    given = {str(f["chunk"].iloc[0]): f for f in fresh or [] if len(f)}
    missing = [n for n in listed if n not in have]
    if not gone and not missing:
        return index
    parts = [index[~index["chunk"].isin(gone)]] if gone else [index]
    added = 0
    for name in missing:
        rows = given.get(name)
        if rows is None:
            rows = _chunk_index(folder / f"{name}.parquet")
        if rows is not None:
            parts.append(rows)
            added += 1
    if not gone and not added:  # only unreadable chunks are missing: nothing to write
        return index
    index = pd.concat(parts, ignore_index=True).sort_values(["chunk", "row"], kind="stable").reset_index(drop=True)
    index[["num_matches", "inliers", "row"]] = index[["num_matches", "inliers", "row"]].astype(np.int64)
    _write_index(folder, index)
    return index


def _load_cache(folder: Path) -> pd.DataFrame:
    """The cached pairs: lo, hi (SHA-256, lo <= hi), num_matches, inliers, model, chunk, row; one row per
    pair (the chunk whose name sorts first when two hold it). Reads the index, not the chunks."""
    return _load_index(folder).drop_duplicates(["lo", "hi"], keep="first").reset_index(drop=True)


def _digest(lo: np.ndarray, hi: np.ndarray) -> str:
    h = hashlib.sha256()
    for a, b in zip(lo, hi):
        h.update(f"{a}:{b};".encode())
    return h.hexdigest()[:12]


def verify_pairs(
    cfg: BuildConfig, run: RunLayout, pairs: pd.DataFrame, tag: str = ""
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Verify ``pairs`` (columns i, j, distance; i < j) through the content-keyed result cache.

    Pairs already in ``RUN/verify_chunks/<verify_hash>/`` are reused; the others are matched in chunks of
    ``cfg.verify.chunk_size`` (in the given order, so sort for locality first), in parallel, each chunk
    written to the cache as it finishes. Returns (pairs with num_matches, inliers, model added, stats).
    """
    images = load_image_table(run)
    sha_by_id = pd.Series(images["sha256"].to_numpy(), index=images["image_id"].to_numpy())
    df = pairs[["i", "j", "distance"]].reset_index(drop=True).copy()
    df["sha_i"] = sha_by_id.reindex(df["i"].to_numpy()).to_numpy()
    df["sha_j"] = sha_by_id.reindex(df["j"].to_numpy()).to_numpy()
    if df["sha_i"].isna().any() or df["sha_j"].isna().any():
        raise UserError(run.candidates, "holds image ids that images.parquet does not know; re-run retrieval")
    swap = df["sha_i"] > df["sha_j"]
    df["lo"] = np.where(swap, df["sha_j"], df["sha_i"])
    df["hi"] = np.where(swap, df["sha_i"], df["sha_j"])

    vhash = verify_hash(cfg)
    folder = run.verify_chunks / vhash
    folder.mkdir(parents=True, exist_ok=True)
    clean_temporaries(folder)
    cache = _load_cache(folder)
    known = (
        df.merge(cache[["lo", "hi"]].assign(_hit=True), on=["lo", "hi"], how="left")["_hit"]
        .fillna(False)
        .to_numpy(bool)
    )
    reused = int(known.sum())

    cs = max(1, int(cfg.verify.chunk_size))
    tasks: list[tuple[list[Any], str]] = []
    for k, start in enumerate(range(0, len(df), cs)):
        part = df.iloc[start : start + cs][~known[start : start + cs]]
        if part.empty:
            continue
        rows = list(
            zip(
                part["i"].astype(int),
                part["j"].astype(int),
                part["sha_i"],
                part["sha_j"],
                part["distance"].astype(float),
            )
        )
        name = f"chunk-{tag}{k:06d}-{_digest(part['lo'].to_numpy(), part['hi'].to_numpy())}"
        tasks.append((rows, str(folder / name)))
    todo = int(sum(len(r) for r, _ in tasks))
    log.info(
        "verification: %d pairs, %d reused from earlier results, %d to match in %d chunks",
        len(df),
        reused,
        todo,
        len(tasks),
    )

    t0 = time.perf_counter()
    store_dir = Path(run.features_dir)
    busy = 0.0  # seconds spent inside the chunk tasks, summed over workers
    fresh: list[pd.DataFrame] = []
    indexed: list[pd.DataFrame] = []
    if tasks:
        for res in _run_chunks(cfg, store_dir, tasks, vhash, desc=f"verify {tag.rstrip('-')}".rstrip()):
            fault_point("verify" if not tag else "verify-" + tag.rstrip("-"))
            busy += float(res["seconds"][0])
            fresh.append(pd.DataFrame({k: res[k] for k in ("i", "j", "num_matches", "inliers", "model")}))
            indexed.append(
                pd.DataFrame(
                    {
                        **{k: res[k] for k in ("lo", "hi", "num_matches", "inliers", "model")},
                        "chunk": res["chunk"][0],
                        "row": np.arange(len(res["i"])),
                    }
                )
            )
        _load_index(folder, indexed)  # adds the new chunks to the index without reading them back
    wall = time.perf_counter() - t0
    rate = todo / wall if todo and wall > 0 else 0.0
    if todo:
        log.info(
            "verification: matched %d pairs in %.1f s wall (%.2f pairs/s; %.3f s per pair inside a worker)",
            todo,
            wall,
            rate,
            busy / todo,
        )

    res_cols = ["num_matches", "inliers", "model"]
    df["_order"] = np.arange(len(df))
    old = df[known].merge(cache[["lo", "hi", *res_cols]], on=["lo", "hi"], how="left")
    parts = [old]
    if fresh:
        new = pd.concat(fresh, ignore_index=True).drop_duplicates(["i", "j"])
        parts.append(df[~known].merge(new, on=["i", "j"], how="left"))
    merged = pd.concat(parts, ignore_index=True).sort_values("_order", kind="stable")
    if len(merged) != len(df) or merged["model"].isna().any():  # pragma: no cover - every pair was just matched
        raise RuntimeError("verification results are missing for some pairs")
    out = merged[["i", "j", "distance", *res_cols]].reset_index(drop=True)
    out[["num_matches", "inliers"]] = out[["num_matches", "inliers"]].astype(np.int32)
    stats = {
        "pairs": len(df),
        "reused_pairs": reused,
        "computed_pairs": todo,
        "seconds": round(wall, 3),
        "pairs_per_s": round(rate, 2),
        "worker_seconds_per_pair": round(busy / todo, 4) if todo else None,
    }
    return out, stats


def _open_chunk_matches(npz: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """offsets, matches and inlier_mask of one chunk's ``.npz`` (the one place they are read)."""
    with np.load(npz, allow_pickle=False) as z:
        return z["offsets"], z["matches"], z["inlier_mask"]


def iter_matches(
    cfg: BuildConfig, run: RunLayout, pairs: pd.DataFrame
) -> Iterator[tuple[int, int, np.ndarray | None, np.ndarray | None]]:
    """Stored matches of ``pairs`` (columns i, j), one chunk at a time.

    Yields (i, j, matches [K x 2] int32 with column 0 indexing image i, inlier_mask [K] bool) for every
    pair of ``pairs`` once: first the pairs found in the cache, grouped by chunk (each chunk's ``.npz``
    is read once, and only while its pairs are yielded), then the pairs without stored matches as
    (i, j, None, None), in the order of ``pairs``. Pairs with an image images.parquet does not know are
    left out.
    """
    images = load_image_table(run)
    sha_by_id = pd.Series(images["sha256"].to_numpy(), index=images["image_id"].to_numpy().astype(np.int64))
    want = pd.DataFrame({"i": pairs["i"].to_numpy().astype(np.int64), "j": pairs["j"].to_numpy().astype(np.int64)})
    si = sha_by_id.reindex(want["i"].to_numpy()).to_numpy()
    sj = sha_by_id.reindex(want["j"].to_numpy()).to_numpy()
    known = ~(pd.isna(si) | pd.isna(sj))
    want, si, sj = want[known].reset_index(drop=True), si[known], sj[known]
    swap = si > sj
    want["lo"], want["hi"], want["swap"] = np.where(swap, sj, si), np.where(swap, si, sj), swap
    want["_order"] = np.arange(len(want))
    folder = run.verify_chunks / verify_hash(cfg)
    cache = _load_cache(folder)[["lo", "hi", "chunk", "row"]]
    plan = want.merge(cache, on=["lo", "hi"], how="left").sort_values("_order", kind="stable")
    hit = plan["chunk"].notna().to_numpy()
    found = plan[hit].sort_values(["chunk", "_order"], kind="stable")
    served = np.zeros(len(plan), bool)
    for name, items in found.groupby("chunk", sort=True):
        npz = folder / f"{name}.npz"
        if not npz.is_file():
            continue
        off, m, mask = _open_chunk_matches(npz)
        for i, j, row, sw, order in zip(items["i"], items["j"], items["row"], items["swap"], items["_order"]):
            a, b = off[int(row)], off[int(row) + 1]
            mm = m[a:b]
            served[order] = True
            yield int(i), int(j), (mm[:, ::-1].copy() if sw else mm.copy()), mask[a:b].copy()
        del off, m, mask
    rest = plan[~served]
    for i, j in zip(rest["i"], rest["j"]):
        yield int(i), int(j), None, None


def load_matches(
    cfg: BuildConfig, run: RunLayout, pairs: pd.DataFrame
) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """Stored matches of ``pairs`` (columns i, j) from the verification cache, all in memory: for a few
    pairs; :func:`iter_matches` streams them.

    Returns {(i, j): (matches [K x 2] int32 with column 0 indexing image i, inlier_mask [K] bool)}; pairs
    without stored matches are absent (the caller re-matches them).
    """
    return {(i, j): (m, k) for i, j, m, k in iter_matches(cfg, run, pairs) if m is not None and k is not None}


def main(cfg: BuildConfig, run: RunLayout) -> Path:
    """Verify every candidate pair; writes ``run.verified`` (table 'verified', sorted by (i, j))."""
    cfg_hash = stage_hash(cfg)
    fp = fingerprint(file_fingerprint(run.images), file_fingerprint(run.candidates))
    if is_fresh(run.verified, cfg_hash, fp):
        log.info("verified.parquet is up to date; skipping")
        return run.verified
    cand = read_table(run.candidates, "candidates").to_pandas()
    cand = cand.sort_values(["i", "j"], kind="stable").reset_index(drop=True)
    if not cfg.verify.enabled:
        n = len(cand)
        data = {
            "i": cand["i"].to_numpy(),
            "j": cand["j"].to_numpy(),
            "distance": cand["distance"].to_numpy(),
            "num_matches": np.full(n, -1, np.int32),
            "inliers": np.full(n, -1, np.int32),
            "model": [MODEL_UNVERIFIED] * n,
        }
        log.info("verification disabled: %d candidates kept unverified", n)
        return write_table(
            run.verified, "verified", data, config_hash=cfg_hash, input_fingerprint=fp, extra={"verified": False}
        )
    out, stats = verify_pairs(cfg, run, cand)
    out = out.sort_values(["i", "j"], kind="stable")
    data = {c: out[c].to_numpy() for c in ("i", "j", "distance", "num_matches", "inliers")}
    data["model"] = out["model"].astype(str).tolist()
    stats["verify_hash"] = verify_hash(cfg)
    ok = int((out["inliers"] > 0).sum())
    log.info("verification: %d of %d pairs have a two-view model", ok, len(out))
    return write_table(run.verified, "verified", data, config_hash=cfg_hash, input_fingerprint=fp, extra=stats)
