"""Where the runs execute: local processes (``concurrent.futures``) or a Dask cluster (``dask.distributed``).

Both take the same job function and yield results as runs finish; neither is ours beyond this adapter.
``--cluster local`` starts a ``distributed.LocalCluster`` (one single-threaded worker process per flight slot),
``--cluster tcp://host:8786`` connects to a running scheduler whose workers have the project installed
(``pip install mpcflight``) and see the sweep's output folder at the same path (a shared file system) for
the missions and logs; the results come back over Dask either way.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from typing import Any

from distributed import Client, LocalCluster
from distributed import as_completed as dask_completed

from mpcflight.sweep.worker import init_worker

__all__ = ["Backend", "DaskBackend", "LocalBackend", "make_backend"]

Job = dict[str, Any]


class Backend:
    name = "?"
    workers = 0

    def run(self, fn: Callable[[Job], dict[str, Any]], jobs: list[Job]) -> Iterator[tuple[Job, dict[str, Any]]]:
        """Yield (job, result) as each finishes; an executor failure becomes a failed result, not an exception."""
        raise NotImplementedError

    def close(self, cancel: bool = False) -> None:
        raise NotImplementedError

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(cancel=exc[0] is not None)


def _failure(job: Job, exc: BaseException) -> dict[str, Any]:
    return {"run_id": job["run_id"], "cell_id": job["cell_id"], "trial": job["trial"], "params": job["params"],
            "fingerprint": job["fingerprint"], "status": "failed",
            "error": f"executor: {type(exc).__name__}: {exc}"}


class LocalBackend(Backend):
    """A process pool on this machine; ``workers`` defaults to every core (one lockstep flight per core)."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = max(1, workers or os.cpu_count() or 1)
        # spawn: a fresh interpreter per worker, nothing inherited from the sweep's threads or event loops
        self._pool = ProcessPoolExecutor(
            max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"), initializer=init_worker
        )

    def run(self, fn: Callable[[Job], dict[str, Any]], jobs: list[Job]) -> Iterator[tuple[Job, dict[str, Any]]]:
        futures: dict[Future, Job] = {self._pool.submit(fn, job): job for job in jobs}
        for fut in as_completed(futures):
            job = futures[fut]
            try:
                yield job, fut.result()
            except Exception as exc:  # a worker that died (killed, out of memory)
                yield job, _failure(job, exc)

    def close(self, cancel: bool = False) -> None:
        self._pool.shutdown(wait=not cancel, cancel_futures=cancel)


class DaskBackend(Backend):
    """A Dask cluster: ``address`` of a scheduler, or ``"local"`` for a LocalCluster of ``workers`` processes."""

    name = "dask"

    def __init__(self, address: str, workers: int | None = None) -> None:
        self._cluster = None
        if address == "local":
            n = max(1, workers or os.cpu_count() or 1)
            self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                         dashboard_address=None, silence_logs=logging.ERROR)
            self._client = Client(self._cluster)
            self.name = f"dask LocalCluster ({n} workers)"
        else:
            try:
                # dask's own connect timeout (distributed.comm.timeouts.connect, 30 s unless configured)
                self._client = Client(address)
            except (OSError, TimeoutError) as exc:
                raise RuntimeError(f"--cluster {address}: cannot reach the Dask scheduler ({exc})") from exc
            self.name = f"dask {address}"
        self.workers = sum(w.get("nthreads", 1) for w in self._client.scheduler_info()["workers"].values()) or 1
        self._futures: list[Any] = []

    def run(self, fn: Callable[[Job], dict[str, Any]], jobs: list[Job]) -> Iterator[tuple[Job, dict[str, Any]]]:
        futures = {self._client.submit(fn, job, key=f"flight-{job['run_id']}-{job['fingerprint']}", pure=False): job
                   for job in jobs}
        self._futures = list(futures)
        for fut in dask_completed(self._futures):
            job = futures[fut]
            try:
                yield job, fut.result()
            except Exception as exc:
                yield job, _failure(job, exc)
            fut.release()

    def close(self, cancel: bool = False) -> None:
        with contextlib.suppress(Exception):
            if cancel and self._futures:
                self._client.cancel(self._futures)
            self._client.close()
        if self._cluster is not None:
            with contextlib.suppress(Exception):
                self._cluster.close()


def make_backend(cluster: str | None, workers: int | None) -> Backend:
    return LocalBackend(workers) if not cluster else DaskBackend(cluster, workers)
