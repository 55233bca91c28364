"""Ingest: every bad image kind is rejected with a reason, good odd ones are accepted."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pipeline.artifacts import RunLayout, read_table
from pipeline.config import build_config
from pipeline.errors import UserError
from pipeline.mapping import build

from .conftest import textured_image


def _ingest(folder: Path, run_dir: Path, **ingest) -> dict[str, dict]:
    cfg = build_config("fast", {"ingest": ingest} if ingest else {})
    build.main(cfg, folder, run_dir, until="ingest")
    t = read_table(RunLayout(run_dir).images, "images").to_pylist()
    return {row["path"]: row for row in t}


@pytest.fixture
def messy(tmp_path: Path) -> Path:
    f = tmp_path / "messy"
    f.mkdir()
    rgb = textured_image(1, (120, 90))
    Image.fromarray(rgb).save(f / "good.jpg", quality=90)
    (f / "empty.jpg").write_bytes(b"")
    good = (f / "good.jpg").read_bytes()
    (f / "truncated.jpg").write_bytes(good[: len(good) // 2])
    (f / "notes.txt").write_text("not a photo")
    (f / "fake.png").write_text("PNG? no")
    Image.fromarray(textured_image(2, (400, 400))).save(f / "huge.png")  # over the test's pixel limit
    Image.fromarray(np.arange(64 * 48, dtype=np.uint16).reshape(48, 64) * 20).save(f / "sixteen_bit.png")
    Image.fromarray(rgb).convert("L").save(f / "grey.png")
    Image.fromarray(rgb).convert("CMYK").save(f / "cmyk.jpg")
    Image.fromarray(rgb).convert("RGBA").save(f / "alpha.png")
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90: stored 120x90, shown 90x120
    Image.fromarray(textured_image(3, (120, 90))).save(f / "rotated.jpg", exif=exif)
    Image.fromarray(textured_image(4, (120, 90))).save(f / "café photo ü.jpg")
    shutil.copy(f / "good.jpg", f / "zz_copy_of_good.jpg")
    (f / "nested").mkdir()
    Image.fromarray(textured_image(5, (120, 90))).save(f / "nested" / "deep.jpg")
    os.symlink(f, f / "nested" / "loop")  # symlink loop back to the top
    os.symlink(f / "does-not-exist.jpg", f / "broken_link.jpg")
    return f


def test_every_kind_is_classified(messy, tmp_path):
    rows = _ingest(messy, tmp_path / "run", max_pixels=100_000)
    ok = {p for p, r in rows.items() if r["status"] == "ok"}
    assert ok == {
        "good.jpg",
        "sixteen_bit.png",
        "grey.png",
        "cmyk.jpg",
        "alpha.png",
        "rotated.jpg",
        "café photo ü.jpg",
        "nested/deep.jpg",
    }
    reason = {p: r["reason"] for p, r in rows.items()}
    assert reason["empty.jpg"] == "empty file"
    assert reason["truncated.jpg"].startswith("corrupt image")
    assert reason["notes.txt"].startswith("not an image")
    assert reason["fake.png"].startswith("not an image")
    assert reason["huge.png"].startswith("too many pixels")
    assert reason["broken_link.jpg"].startswith("unreadable")
    assert reason["zz_copy_of_good.jpg"] == "duplicate of good.jpg"
    assert rows["zz_copy_of_good.jpg"]["duplicate_of"] == rows["good.jpg"]["image_id"]
    # EXIF orientation 6 swaps the stored size
    assert (rows["rotated.jpg"]["width"], rows["rotated.jpg"]["height"]) == (90, 120)
    assert (rows["good.jpg"]["width"], rows["good.jpg"]["height"]) == (120, 90)
    # the loop was not followed into a second copy of everything
    assert not any(p.startswith("nested/loop/") for p in rows)
    # ids are dense and in sorted path order
    ordered = sorted(rows.values(), key=lambda r: r["image_id"])
    assert [r["image_id"] for r in ordered] == list(range(len(rows)))
    assert [r["path"] for r in ordered] == sorted(rows)
    assert all(len(r["sha256"]) == 64 for r in ordered if r["reason"] != "unreadable (broken symlink)")


@pytest.mark.skipif(os.geteuid() == 0, reason="root can read files without read permission")
def test_unreadable_file(tmp_path):
    f = tmp_path / "p"
    f.mkdir()
    Image.fromarray(textured_image(1)).save(f / "a.jpg")
    Image.fromarray(textured_image(2)).save(f / "b.jpg")
    os.chmod(f / "b.jpg", 0)
    rows = _ingest(f, tmp_path / "run")
    assert rows["b.jpg"]["reason"].startswith("unreadable")


def test_rerun_is_fresh_and_growth_is_seen(image_folder, tmp_path):
    run = tmp_path / "run"
    _ingest(image_folder, run)
    first = RunLayout(run).images.stat().st_mtime_ns
    _ingest(image_folder, run)
    assert RunLayout(run).images.stat().st_mtime_ns == first  # nothing new: not rewritten
    Image.fromarray(textured_image(42)).save(image_folder / "new.jpg")
    rows = _ingest(image_folder, run)
    assert "new.jpg" in rows and rows["new.jpg"]["status"] == "ok"


def test_empty_and_all_rejected_are_errors(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(UserError, match="no files found"):
        _ingest(empty, tmp_path / "run1")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "a.jpg").write_bytes(b"")
    (bad / "b.txt").write_text("x")
    with pytest.raises(UserError, match="all 2 files were rejected"):
        _ingest(bad, tmp_path / "run2")
    # the table with the reasons was still written
    assert RunLayout(tmp_path / "run2").images.is_file()


def test_cli_one_line_error_exit_2(cli, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    res = cli("build", str(empty), "--out", str(tmp_path / "run"), "--until", "ingest")
    assert res.returncode == 2
    errors = [line for line in res.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and str(empty) in errors[0] and "no files found" in errors[0]
    assert res.stderr.strip().splitlines()[-1] == errors[0]
    assert "Traceback" not in res.stderr
    res = cli("build", str(tmp_path / "missing"), "--out", str(tmp_path / "run"))
    assert res.returncode == 2 and "input folder not found" in res.stderr
