"""Distributed builds: feature extraction and verification as Dask tasks on one real scheduler.

The test starts a ``dask scheduler`` and two ``dask worker`` processes on localhost (the commands
a cluster runs), builds a small map through ``build --scheduler tcp://...`` and checks that every
table equals the local, in-process build of the same photos. The workers share this machine's
filesystem, which stands for the shared filesystem a real cluster needs (docs/architecture.md).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.artifacts import RunLayout, read_table
from pipeline.config import build_config
from pipeline.mapping import build
from pipeline.mapping.features.store import FeatureStore, features_hash

DASK = Path(sys.executable).with_name("dask")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def scheduler(tmp_path: Path):
    """A real ``dask scheduler`` with two single-threaded ``dask worker`` processes; yields its address."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    root = Path(__file__).resolve().parent.parent  # the workers import this checkout's pipeline
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH", "")])))
    log = open(tmp_path / "dask.log", "w")  # noqa: SIM115 - closed below
    procs = [
        subprocess.Popen(
            [str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
        )
    ]
    procs += [
        subprocess.Popen(
            [str(DASK), "worker", address, "--nthreads", "1", "--nworkers", "1", "--no-dashboard"],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=tmp_path,
        )
        for _ in range(2)
    ]
    try:
        from distributed import Client

        deadline = time.time() + 120
        while True:
            try:
                with Client(address, timeout=5) as c:
                    c.wait_for_workers(2, timeout=max(1, deadline - time.time()))
                break
            except (OSError, TimeoutError):
                if time.time() > deadline:
                    raise
                time.sleep(1)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


@pytest.mark.timeout(900)
def test_build_on_a_real_scheduler_equals_the_local_build(tmp_path: Path, image_folder: Path, scheduler: str) -> None:
    from distributed import Client

    cfg = build_config(
        "sift",
        {
            "features": {"extractor": "cv-sift", "max_keypoints": 512},
            "verify": {"chunk_size": 2},  # several verification tasks, so that both workers get some
            "export": {"enabled": False},
        },
    )
    local = build.main(cfg, image_folder, tmp_path / "local", until="prune")
    remote = build.main(cfg, image_folder, tmp_path / "remote", until="prune", scheduler=scheduler)
    with Client(scheduler) as c:  # both workers ran tasks for the build (extraction and verification)
        executed = c.run(lambda dask_worker: dask_worker.state.executed_count)
    assert len(executed) == 2 and all(n > 0 for n in executed.values()), executed

    # the same features, image by image, written by the workers into the remote run's store
    a = FeatureStore(local.features_dir, features_hash(cfg.features))
    b = FeatureStore(remote.features_dir, features_hash(cfg.features))
    assert a.contents() == b.contents() and len(a.contents()) == 6
    for sha in a.contents():
        fa, fb = a.read(sha), b.read(sha)
        np.testing.assert_array_equal(fa.keypoints, fb.keypoints)
        np.testing.assert_array_equal(fa.descriptors, fb.descriptors)
    for name in ("candidates", "verified", "edges"):
        ta = read_table(getattr(RunLayout(local.root), name), name).to_pandas()
        tb = read_table(getattr(RunLayout(remote.root), name), name).to_pandas()
        pd.testing.assert_frame_equal(ta, tb)
    assert len(read_table(remote.verified, "verified")) > 0
