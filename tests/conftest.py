"""Shared fixtures: deterministic small inputs, a CLI runner, quiet progress bars."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PIPELINE_NO_PROGRESS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "2")

ROOT = Path(__file__).resolve().parent.parent


def run_cli(*args: str, cwd: Path | None = None, timeout: int = 600) -> subprocess.CompletedProcess:
    """Run ``python -m pipeline ARGS`` in a subprocess (the way users do) and capture its output."""
    env = dict(os.environ, PIPELINE_NO_PROGRESS="1")
    return subprocess.run(
        [sys.executable, "-m", "pipeline", *args],
        cwd=cwd or ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture
def cli():
    return run_cli


def textured_image(seed: int, size: tuple[int, int] = (160, 120)) -> np.ndarray:
    """A deterministic RGB image with real structure (crops of scikit-image's astronaut)."""
    from skimage import data, transform

    rng = np.random.default_rng(seed)
    base = data.astronaut()
    h, w = base.shape[:2]
    ch, cw = h // 2, w // 2
    y0, x0 = rng.integers(0, h - ch), rng.integers(0, w - cw)
    crop = base[y0 : y0 + ch, x0 : x0 + cw]
    out = transform.resize(crop, (size[1], size[0]), anti_aliasing=True, preserve_range=True)
    return out.astype(np.uint8)


@pytest.fixture
def image_folder(tmp_path: Path) -> Path:
    """Six small valid JPEGs in nested folders."""
    from PIL import Image

    folder = tmp_path / "photos"
    (folder / "sub").mkdir(parents=True)
    for k in range(6):
        target = folder / ("sub" if k % 2 else "") / f"img_{k:02d}.jpg"
        Image.fromarray(textured_image(k)).save(target, quality=92)
    return folder
