"""Parallel work of the build stages on Dask: feature extraction and verification use one mechanism.

:func:`run_tasks` runs a list of calls of one function in this process (one worker, or too few
tasks to be worth starting worker processes), on a local ``distributed.LocalCluster`` of
``workers`` processes with one thread each, or on an existing scheduler (``build --scheduler
tcp://HOST:PORT``: ``cfg.verify.scheduler``, the one address for both stages). Every task writes
its own output files under the run folder (feature shards, verification chunks), so the workers
must see the run folder at the same path (a shared filesystem); the driver only collects the
small results the tasks return. Results come back as tasks finish (progress bar per task).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from pipeline.log import progress

__all__ = ["dask_client", "init_worker", "run_tasks"]

log = logging.getLogger(__name__)

_WORKER_READY: list[bool] = []


def init_worker() -> None:
    """One thread per worker process for torch, faiss, OpenCV (the parallelism is across processes)."""
    if _WORKER_READY:
        return
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("PIPELINE_THREADS", "1")
    import cv2
    import faiss

    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    _WORKER_READY.append(True)


def dask_client(scheduler: str, workers: int, n_tasks: int) -> Any:
    """A dask.distributed Client, or None to run in-process (one worker, or fewer than 2 tasks per worker)."""
    if scheduler:
        from distributed import Client

        log.info("connecting to dask scheduler %s", scheduler)
        return Client(scheduler)
    if workers <= 1 or n_tasks < 2 * workers:
        return None  # starting worker processes costs seconds: not worth it for a handful of tasks
    from distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=int(workers),
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.WARNING,
    )
    return Client(cluster)


def _on_worker(fn: Callable[..., Any], *args: Any) -> Any:
    init_worker()
    return fn(*args)


def run_tasks(
    fn: Callable[..., Any],
    calls: Sequence[tuple[Any, ...]],
    *,
    scheduler: str = "",
    workers: int = 1,
    desc: str = "tasks",
    unit: str = "task",
) -> Iterator[Any]:
    """``fn(*args)`` for every ``args`` of ``calls``; yields the results as they finish (any order
    on Dask, the calls' order in-process)."""
    client = dask_client(scheduler, workers, len(calls))
    if client is None:
        for args in progress(calls, desc=desc, total=len(calls), unit=unit):
            yield fn(*args)
        return
    from distributed import as_completed

    try:
        futures = [client.submit(_on_worker, fn, *args, pure=False) for args in calls]
        for fut in progress(as_completed(futures), desc=desc, total=len(futures), unit=unit):
            yield fut.result()
    finally:
        cluster = getattr(client, "cluster", None)
        client.close()
        if cluster is not None and not scheduler:
            cluster.close()
