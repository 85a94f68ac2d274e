"""Where many independent tasks run: here, on a local Dask cluster, or on a running one.

One task is a plain-data argument to a module-level function and gives back plain data (no GTSAM
object crosses a process). ``jobs == 1`` without a scheduler runs the tasks here, in order; otherwise
Dask (`distributed`, the optional extra ``vislam[dask]``) runs them: on a ``LocalCluster`` of ``jobs``
single-threaded worker processes, or on the cluster whose scheduler is at ``scheduler``
(``tcp://host:port``, started with ``dask scheduler`` and joined with ``dask worker``). Dask reruns a
task whose worker died on another worker (up to its ``distributed.scheduler.allowed-failures``).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from vislam.core.errors import ClusterError

CONNECT_TIMEOUT_S = 20


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ClusterError("parallel runs (--jobs above 1, --scheduler) need Dask: pip install 'vislam[dask]'") from None
    return distributed


class Pool:
    """Where tasks run: here (``jobs == 1``, no scheduler), on a new ``LocalCluster`` of ``jobs``
    single-threaded worker processes, or on the cluster at ``scheduler``. Connects on entry, so that
    nothing is written before the workers are known to be there; a local cluster closes on exit."""

    def __init__(self, jobs: int = 1, scheduler: str | None = None):
        self.jobs, self.scheduler = jobs, scheduler
        self.client = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> "Pool":
        if self.jobs == 1 and self.scheduler is None:
            return self
        try:
            self._connect(_distributed())
        except BaseException:  # a failed start (or Ctrl-C during it) closes what did start
            self._stack.close()
            raise
        return self

    def _connect(self, distributed) -> None:
        if self.scheduler is not None:
            try:
                self.client = self._stack.enter_context(distributed.Client(self.scheduler, timeout=CONNECT_TIMEOUT_S))
            except (OSError, TimeoutError, ValueError) as exc:
                raise ClusterError(f"cannot reach the Dask scheduler at {self.scheduler}: {exc}") from None
        else:
            import dask

            # Dask's nanny gives workers MALLOC_TRIM_THRESHOLD_=65536, which makes glibc hand every large
            # temporary back to the kernel: the EKF's covariance updates then spend half their time
            # in page faults (25-seed Monte Carlo, 2 workers: 1.16x faster than 1 job with it, see
            # bench/scripts/bench_sweep.py). Workers keep glibc's defaults, as a process of their own would.
            with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
                cluster = self._stack.enter_context(distributed.LocalCluster(
                    n_workers=self.jobs, threads_per_worker=1, processes=True, dashboard_address=None,
                    silence_logs=logging.ERROR))
            self.client = self._stack.enter_context(distributed.Client(cluster))

    def __exit__(self, *exc) -> bool:
        self._stack.close()
        return False

    def as_completed(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """``(index, fn(tasks[index]))`` as each task finishes. A task that raised, or whose workers kept
        dying, gives its exception in place of the result (the caller decides: count it or re-raise)."""
        if self.client is None:
            for i, task in enumerate(tasks):
                try:
                    yield i, fn(task)
                except Exception as exc:  # the caller counts or re-raises it, as for a Dask task
                    yield i, exc
            return
        futures = self.client.map(fn, list(tasks), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for future in _distributed().as_completed(futures):
            try:
                result = future.result()
            except Exception as exc:  # a task's own error, or KilledWorker
                result = exc
            yield index[future.key], result
