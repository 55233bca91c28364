"""Artifacts: schema validation, metadata round-trip, atomic writes, version checks, docs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline import artifacts as A
from pipeline.errors import UserError

ROOT = Path(__file__).resolve().parent.parent


def _edges(n: int = 5) -> dict:
    return {
        "i": list(range(n)),
        "j": [k + 1 for k in range(n)],
        "weight": [10.0 * k for k in range(n)],
        "kind": ["msf"] * n,
    }


def test_metadata_round_trip(tmp_path):
    path = A.write_table(tmp_path / "edges.parquet", "edges", _edges(), config_hash="abc", input_fingerprint="fp1")
    meta = A.read_meta(path)
    assert meta["table"] == "edges" and meta["schema_version"] == 1
    assert meta["config_hash"] == "abc" and meta["input_fingerprint"] == "fp1"
    assert meta["producer"].startswith("pipeline ") and meta["rows"] == 5
    assert meta["created_at"].endswith("Z")
    table = A.read_table(path, "edges")
    assert table.column("j").to_pylist() == [1, 2, 3, 4, 5]
    assert table.schema.field("i").type == pa.int32()
    # readable by any Parquet client, metadata included
    raw = pq.read_schema(path).metadata[b"ulvn"]
    assert json.loads(raw)["table"] == "edges"
    assert A.is_fresh(path, "abc", "fp1") and not A.is_fresh(path, "abc", "fp2")


def test_same_values_same_content_hash(tmp_path):
    a = A.read_meta(A.write_table(tmp_path / "a.parquet", "edges", _edges()))
    b = A.read_meta(A.write_table(tmp_path / "b.parquet", "edges", _edges()))
    c = A.read_meta(A.write_table(tmp_path / "c.parquet", "edges", _edges(4)))
    assert a["content"] == b["content"] != c["content"]


def test_descriptor_vectors_are_fixed_size_lists(tmp_path):
    vecs = np.eye(3, 8, dtype=np.float32)
    path = A.write_table(tmp_path / "d.parquet", "descriptors", {"image_id": [0, 1, 2], "descriptor": vecs})
    t = A.read_table(path, "descriptors")
    assert pa.types.is_fixed_size_list(t.schema.field("descriptor").type)
    assert t.schema.field("descriptor").type.list_size == 8
    back = np.stack(t.column("descriptor").to_numpy(zero_copy_only=False))
    np.testing.assert_array_equal(back, vecs)


def test_reader_rejects_wrong_table_version_and_foreign_files(tmp_path):
    path = A.write_table(tmp_path / "edges.parquet", "edges", _edges())
    with pytest.raises(UserError, match="expected 'candidates'"):
        A.read_table(path, "candidates")
    # an artifact from an incompatible (future) version
    t = pq.read_table(path)
    meta = json.loads(t.schema.metadata[b"ulvn"])
    meta["schema_version"] = 99
    pq.write_table(t.replace_schema_metadata({b"ulvn": json.dumps(meta).encode()}), tmp_path / "future.parquet")
    with pytest.raises(UserError, match="incompatible"):
        A.read_table(tmp_path / "future.parquet", "edges")
    pq.write_table(pa.table({"x": [1]}), tmp_path / "foreign.parquet")
    with pytest.raises(UserError, match="not written by this pipeline"):
        A.read_table(tmp_path / "foreign.parquet", "edges")
    (tmp_path / "junk.parquet").write_text("hello")
    with pytest.raises(UserError, match="not a readable Parquet"):
        A.read_table(tmp_path / "junk.parquet", "edges")


def test_writer_validates_columns(tmp_path):
    with pytest.raises(ValueError, match="missing columns"):
        A.write_table(tmp_path / "e.parquet", "edges", {"i": [0], "j": [1]})


KILLER = r"""
import os, sys
import pyarrow.parquet as pq
from pipeline import artifacts as A
real = pq.write_table
def dying_write(table, where, **kw):
    # write half of the rows, then die like kill -9 (no cleanup handlers run)
    real(table.slice(0, table.num_rows // 2), where, **kw)
    os._exit(9)
pq.write_table = dying_write
n = 100000
A.write_table(sys.argv[1], "edges", {"i": list(range(n)), "j": list(range(1, n + 1)), "weight": [1.0] * n, "kind": ["msf"] * n})
"""


def test_killed_writer_leaves_no_partial_file(tmp_path):
    target = tmp_path / "edges.parquet"
    proc = subprocess.run([sys.executable, "-c", KILLER, str(target)], cwd=ROOT)
    assert proc.returncode == 9
    assert not target.exists(), "a killed writer must not leave a file at the final path"
    # an existing good file survives a killed rewrite untouched
    A.write_table(target, "edges", _edges())
    before = target.read_bytes()
    proc = subprocess.run([sys.executable, "-c", KILLER, str(target)], cwd=ROOT)
    assert proc.returncode == 9
    assert target.read_bytes() == before
    assert A.read_table(target, "edges").num_rows == 5


def test_json_artifacts_carry_provenance(tmp_path):
    p = A.write_json(tmp_path / "c.json", {"tau": 12.5}, config_hash="h", input_fingerprint="f")
    data = A.read_json(p)
    assert data["tau"] == 12.5 and data["_meta"]["config_hash"] == "h"
    assert A.is_fresh(p, "h", "f")
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(UserError, match="not valid JSON"):
        A.read_json(tmp_path / "bad.json")


def test_schema_docs_are_current():
    committed = (ROOT / "docs" / "schemas.md").read_text()
    assert committed == A.render_schema_docs(), "run: python -m pipeline.artifacts > docs/schemas.md"
