"""Static checks run as tests, so `make test` fails on them: ruff, ruff format, snakefmt."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def _run(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_ruff_check():
    res = _run(str(BIN / "ruff"), "check", "pipeline", "tests", "benchmarks")
    assert res.returncode == 0, res.stdout + res.stderr


def test_ruff_format():
    res = _run(str(BIN / "ruff"), "format", "--check", "pipeline", "tests", "benchmarks")
    assert res.returncode == 0, res.stdout + res.stderr


def test_snakefmt():
    res = _run(str(BIN / "snakefmt"), "--check", "Snakefile", "workflows")
    assert res.returncode == 0, res.stdout + res.stderr
