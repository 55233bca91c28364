"""The verification cache's consolidated index: a lookup opens only the chunks it needs, and a cache
without an index (or with a stale one) reads as before."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.artifacts import read_table
from tests.test_colmap import scene_run


def verified_run(root: Path, n_cams: int = 7):
    """A verified scene of ``n_cams`` images: every pair a candidate, chunks of 3 pairs."""
    from dataclasses import replace

    from pipeline.mapping import verify

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    run, cfg = scene_run(root, n_cams=n_cams)
    cfg = replace(cfg, verify=replace(cfg.verify, chunk_size=3))
    verify.main(cfg, run)
    return run, cfg, run.verify_chunks / verify.verify_hash(cfg)


class Opened:
    """Records the chunk files verify reads (its two readers, called through)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        from pipeline.mapping import verify

        self.parquets: list[str] = []
        self.npz: list[str] = []
        table, matches = verify._read_chunk_table, verify._open_chunk_matches

        def read_table_spy(p: Path):
            self.parquets.append(Path(p).name)
            return table(p)

        def matches_spy(p: Path):
            self.npz.append(Path(p).name)
            return matches(p)

        monkeypatch.setattr(verify, "_read_chunk_table", read_table_spy)
        monkeypatch.setattr(verify, "_open_chunk_matches", matches_spy)


def direct_matches(folder: Path, chunk: str, row: int) -> tuple[np.ndarray, np.ndarray]:
    with np.load(folder / f"{chunk}.npz") as z:
        a, b = z["offsets"][row], z["offsets"][row + 1]
        return z["matches"][a:b], z["inlier_mask"][a:b]


def test_lookup_opens_only_the_chunks_of_its_pairs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pipeline.mapping import verify

    run, cfg, folder = verified_run(tmp_path)
    chunks = sorted(p.stem for p in folder.glob("chunk-*.parquet"))
    assert len(chunks) == 7 and (folder / verify.INDEX_NAME).is_file()
    index = read_table(folder / verify.INDEX_NAME, "verify_index").to_pandas()
    assert len(index) == 21 and sorted(index["chunk"].unique()) == chunks
    images = verify.load_image_table(run).set_index("image_id")["sha256"]
    # three pairs: two in one chunk, one in another
    first = index[index["chunk"] == chunks[1]].iloc[:2]
    other = index[index["chunk"] == chunks[5]].iloc[:1]
    wanted = pd.concat([first, other])
    id_of = {sha: int(i) for i, sha in images.items()}
    pairs = pd.DataFrame(
        {
            "i": [min(id_of[a], id_of[b]) for a, b in zip(wanted["lo"], wanted["hi"])],
            "j": [max(id_of[a], id_of[b]) for a, b in zip(wanted["lo"], wanted["hi"])],
        }
    )
    # every other chunk is unreadable now: a lookup that opened one would fail or miss
    for name in chunks:
        if name not in (chunks[1], chunks[5]):
            (folder / f"{name}.npz").write_bytes(b"not an npz")
            (folder / f"{name}.parquet").write_bytes(b"not a parquet")
    opened = Opened(monkeypatch)
    got = verify.load_matches(cfg, run, pairs)
    assert opened.parquets == []  # the index answered where the pairs are
    assert opened.npz == [f"{chunks[1]}.npz", f"{chunks[5]}.npz"]  # each needed chunk once, in name order
    assert len(got) == 3
    for (i, j), row in zip(zip(pairs["i"], pairs["j"]), wanted.itertuples()):
        m, k = direct_matches(folder, row.chunk, int(row.row))
        swap = images[i] > images[j]  # stored columns are in SHA-256 order, returned in (i, j) order
        np.testing.assert_array_equal(got[(i, j)][0], m[:, ::-1] if swap else m)
        np.testing.assert_array_equal(got[(i, j)][1], k)
        assert len(m) > 0


def test_reuse_reads_no_chunk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from pipeline.mapping import verify

    run, cfg, _ = verified_run(tmp_path)
    before = read_table(run.verified, "verified").to_pandas()
    run.verified.unlink()
    opened = Opened(monkeypatch)
    verify.main(cfg, run)
    assert opened.parquets == [] and opened.npz == []
    pd.testing.assert_frame_equal(read_table(run.verified, "verified").to_pandas(), before)


def test_cache_without_index_or_with_a_stale_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A cache written before the index (none), one whose index misses chunks (a killed or concurrent
    run wrote them) and one whose index lists chunks that are gone (gc) all read like the chunks."""
    from pipeline.mapping import verify

    run, cfg, folder = verified_run(tmp_path)
    index_file = folder / verify.INDEX_NAME
    full = read_table(index_file, "verify_index").to_pandas()
    matches = verify.load_matches(cfg, run, read_table(run.candidates, "candidates").to_pandas())
    chunks = sorted(folder.glob("chunk-*.parquet"))

    index_file.unlink()  # an existing run's cache
    opened = Opened(monkeypatch)
    rebuilt = verify._load_index(folder)
    assert sorted(opened.parquets) == sorted(p.name for p in chunks)  # every chunk once
    pd.testing.assert_frame_equal(rebuilt, full, check_dtype=False)
    assert index_file.is_file()
    again = verify.load_matches(cfg, run, read_table(run.candidates, "candidates").to_pandas())
    assert again.keys() == matches.keys()
    assert all(np.array_equal(again[p][0], matches[p][0]) for p in matches)
    assert len(opened.parquets) == len(chunks)  # the rewritten index served the second call

    # a chunk the index does not know: only it is read
    extra = chunks[2].with_name("chunk-zz-copy.parquet")
    shutil.copy(chunks[2], extra)
    shutil.copy(chunks[2].with_suffix(".npz"), extra.with_suffix(".npz"))
    opened.parquets.clear()
    grown = verify._load_index(folder)
    assert opened.parquets == [extra.name]
    assert len(grown) == len(full) + 3 and (grown["chunk"].iloc[-3:] == extra.stem).all()
    assert len(verify._load_cache(folder)) == len(full)  # the copy's pairs: the first chunk wins

    # chunks that are gone: their rows go, nothing is read
    for p in chunks[:2]:
        p.unlink()
        p.with_suffix(".npz").unlink()
    opened.parquets.clear()
    shrunk = verify._load_index(folder)
    assert opened.parquets == []
    gone = {p.stem for p in chunks[:2]}
    assert set(shrunk["chunk"]) == (set(full["chunk"]) - gone) | {extra.stem}
    # the copy of chunk 2 now comes after it; the deleted chunks' pairs are missing from the cache
    assert len(verify._load_cache(folder)) == len(full) - 6
    on_disk = read_table(index_file, "verify_index").to_pandas()
    pd.testing.assert_frame_equal(on_disk, shrunk, check_dtype=False)

    # an unreadable index is rebuilt from the chunks
    index_file.write_bytes(b"garbage")
    opened.parquets.clear()
    pd.testing.assert_frame_equal(verify._load_index(folder), shrunk, check_dtype=False)
    assert len(opened.parquets) == len(chunks) - 1
