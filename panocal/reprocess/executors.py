"""Who runs the per-set jobs: in-process, a local process pool, or a Dask cluster, behind one interface.

    with make_executor("process", workers=2) as ex:
        for job, result, lost in ex.run(run_set, jobs):
            ...   # result is what run_set returned; lost is a one-line message when no worker
                  # could finish the job (it died every time it ran it)

=====================  ==============================================================================
``inline``             the jobs run one after the other in this process
``process``            a :class:`concurrent.futures.ProcessPoolExecutor` (the default; ``spawn``ed
                       workers, one per CPU unless ``workers`` says otherwise)
``dask``               a :class:`distributed.LocalCluster` that we start and stop: worker processes
                       bound to 127.0.0.1, one thread each, no dashboard
``dask://HOST:PORT``   a running Dask scheduler (its workers must see the session and output folders
                       at the same paths)
=====================  ==============================================================================

Every executor calls the same pure job, so the results are the same whichever runs them.

A worker that dies (killed, out of memory, a crash in native code):

* process pool: the pool breaks (``BrokenProcessPool``); it is recreated and every set that was
  in flight is submitted again. At most ``workers`` sets are in flight, so a death costs at most
  that many reruns. A set that was in flight in ``max_attempts`` broken pools is given up on.
* Dask: the scheduler reschedules the tasks of a dead worker on the others (its nanny restarts
  it); a task that was on ``distributed.scheduler.allowed-failures`` dead workers comes back as
  ``KilledWorker`` and is reported lost. ``retries`` reruns a task that raised.

A parent that dies (``kill -9``, out of memory): the process pool's workers die with it, so none
goes on writing into the output folder while a rerun works there. Each worker asks the kernel for
``SIGKILL`` when its parent goes (Linux ``prctl(PR_SET_PDEATHSIG)``), and a watchdog thread in it
checks ``os.getppid()`` twice a second (elsewhere, and should the parent thread that started it
end first). The pool's multiprocessing resource tracker has no job of its own: it exits when the
last of its clients (the parent and the workers) has gone.
"""

from __future__ import annotations

import abc
import ctypes
import logging
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from panocal.errors import PanocalError

__all__ = ["Executor", "InlineExecutor", "ProcessExecutor", "DaskExecutor", "make_executor", "ExecutorError",
           "EXECUTORS", "worker_setup", "in_worker", "die_with_parent"]

EXECUTORS = ("inline", "process", "dask", "dask://HOST:PORT")
Outcome = tuple[Any, Any, "str | None"]


class ExecutorError(PanocalError):
    """An executor could not be started (bad name, Dask missing, scheduler unreachable)."""


_SET_UP = False


def worker_setup() -> None:
    """Once per worker process: OpenCV single-threaded (the workers are the parallelism; its results
    do not depend on its thread count)."""
    global _SET_UP
    if _SET_UP:
        return
    _SET_UP = True
    try:
        import cv2  # heavy: OpenCV, only when an image is handled here

        cv2.setNumThreads(1)
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except (ImportError, AttributeError):
        pass


def in_worker() -> bool:
    """Whether this process is an executor's worker (:func:`worker_setup` ran): a set's work then runs
    on one thread, the workers being the parallelism."""
    return _SET_UP


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
WATCHDOG_PERIOD_S = 0.5


def die_with_parent(parent_pid: int) -> None:
    """Make this process die when ``parent_pid`` (its parent) does: ``PR_SET_PDEATHSIG`` =
    ``SIGKILL`` on Linux, and a daemon thread that kills this process once ``os.getppid()`` is no
    longer ``parent_pid`` (re-parented to init or a subreaper), every :data:`WATCHDOG_PERIOD_S`."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the watchdog below still does it
    if os.getppid() != parent_pid:  # the parent died before we asked
        os.kill(os.getpid(), signal.SIGKILL)

    def watch() -> None:
        while True:
            time.sleep(WATCHDOG_PERIOD_S)
            if os.getppid() != parent_pid:
                os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="panocal-parent-watchdog", daemon=True).start()


def _pool_init(parent_pid: int | None = None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    if parent_pid is not None:
        die_with_parent(parent_pid)
    worker_setup()


class _SetUpThen:
    """``fn`` after :func:`worker_setup` (for Dask workers, which have no initializer)."""

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, item):
        worker_setup()
        return self.fn(item)


class Executor(abc.ABC):
    """Runs ``fn(item)`` for every item and yields ``(item, result, None)`` as each finishes, or
    ``(item, None, message)`` for an item no worker could finish. Use as a context manager."""

    name: str = ""
    workers: int = 1

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @abc.abstractmethod
    def run(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Outcome]: ...

    def close(self) -> None:
        pass

    def describe(self) -> str:
        return f"{self.name}, {self.workers} worker{'s' if self.workers != 1 else ''}"


class InlineExecutor(Executor):
    """The jobs one after the other in this process."""

    name = "inline"

    def run(self, fn, items):
        for item in items:
            yield item, fn(item), None


class ProcessExecutor(Executor):
    """A local process pool; a pool broken by a dying worker is recreated and its sets resubmitted."""

    name = "process"

    def __init__(self, workers: int | None = None, *, max_attempts: int = 3):
        self.workers = int(workers or os.cpu_count() or 1)
        if self.workers < 1:
            raise ExecutorError(f"process executor: workers must be >= 1, got {workers}")
        self.max_attempts = int(max_attempts)
        self._pool = None
        self.restarts = 0  # pools recreated after a worker died

    def _new_pool(self):
        # spawn: the parent runs threads (progress bar, OpenCV), which fork would copy mid-flight
        # the workers die with this process (die_with_parent), wherever it is killed
        return ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_pool_init, initargs=(os.getpid(),))

    def run(self, fn, items):
        pending = deque(enumerate(items))
        attempts: dict[int, int] = {}
        running: dict[Any, tuple[int, Any]] = {}
        if self._pool is None:
            self._pool = self._new_pool()
        while pending or running:
            broken = False
            while pending and len(running) < self.workers and not broken:
                k, item = pending.popleft()
                try:
                    running[self._pool.submit(fn, item)] = (k, item)
                except BrokenProcessPool:
                    pending.appendleft((k, item))
                    broken = True
            if running:
                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            else:
                done = set()
            lost: list[tuple[int, Any]] = []
            for fut in done:
                k, item = running.pop(fut)
                try:
                    result = fut.result()
                except BrokenProcessPool:
                    broken = True
                    lost.append((k, item))
                    continue
                except Exception as exc:  # the job could not be sent or its result not returned
                    yield item, None, f"{type(exc).__name__}: {exc}"
                    continue
                yield item, result, None
            if broken:
                # every future still in the broken pool fails too: collect them all
                lost += list(running.values())
                running.clear()
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = self._new_pool()
                self.restarts += 1
                for k, item in sorted(lost, key=lambda x: x[0], reverse=True):
                    attempts[k] = attempts.get(k, 0) + 1
                    if attempts[k] >= self.max_attempts:
                        yield item, None, (f"a worker process died each of the {attempts[k]} times this set was "
                                           f"being processed")
                    else:
                        pending.appendleft((k, item))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor(Executor):
    """A Dask cluster: a :class:`distributed.LocalCluster` of ours (``address=None``) or a running
    scheduler (``address="tcp://HOST:PORT"``)."""

    name = "dask"

    def __init__(self, address: str | None = None, workers: int | None = None, *, retries: int = 2,
                 start_timeout_s: float = 60.0):
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise ExecutorError("the dask executor needs dask and distributed: pip install 'dask[distributed]'") from None
        from distributed import Client, LocalCluster  # optional: Dask's distributed, only for the dask executor

        self.retries = int(retries)
        self.address = address
        self._cluster = None
        if address is None:
            n = int(workers or os.cpu_count() or 1)
            if n < 1:
                raise ExecutorError(f"dask executor: workers must be >= 1, got {workers}")
            try:
                self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                             dashboard_address=None, silence_logs=logging.ERROR,
                                             worker_dashboard_address=None)
                self.client = Client(self._cluster, timeout=f"{start_timeout_s}s")
                self.client.wait_for_workers(n, timeout=start_timeout_s)
            except Exception as exc:
                self.close()
                raise ExecutorError(f"dask executor: cannot start a local cluster of {n} workers: "
                                    f"{type(exc).__name__}: {exc}") from None
        else:
            try:
                self.client = Client(address, timeout=f"{start_timeout_s}s")
            except Exception as exc:  # OSError, TimeoutError, ...
                raise ExecutorError(f"{address}: cannot reach the Dask scheduler ({type(exc).__name__}: {exc}); "
                                    f"start one with `dask scheduler` and `dask worker {address}`") from None
        n_now = len(self.client.scheduler_info().get("workers", {}))
        self.workers = n_now or int(workers or 1)

    @property
    def cluster(self):
        return self._cluster

    def worker_pids(self) -> dict[str, int]:
        """Worker address -> process id (for tests that kill one)."""
        return self.client.run(os.getpid)

    def run(self, fn, items):
        from distributed import as_completed  # optional: Dask's distributed, only for the dask executor

        items = list(items)
        tag = uuid.uuid4().hex[:8]
        wrapped = _SetUpThen(fn)
        futures = {}
        for k, item in enumerate(items):
            key = f"panocal-{_key_part(getattr(item, 'name', str(k)))}-{tag}-{k}"
            futures[self.client.submit(wrapped, item, key=key, pure=False, retries=self.retries)] = item
        for fut in as_completed(list(futures)):
            item = futures.pop(fut)
            if fut.status == "finished":
                yield item, fut.result(), None
            else:
                exc = fut.exception()
                if type(exc).__name__ == "KilledWorker":
                    yield item, None, "Dask workers died each time they processed this set (KilledWorker)"
                else:
                    yield item, None, f"{type(exc).__name__}: {exc}"
            fut.release()

    def close(self) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            try:
                client.close()
            except Exception:
                pass
            self.client = None
        if self._cluster is not None:
            try:
                self._cluster.close()
            except Exception:
                pass
            self._cluster = None

    def describe(self) -> str:
        where = "local cluster" if self.address is None else self.address
        return f"dask ({where}), {self.workers} worker{'s' if self.workers != 1 else ''}"


def _key_part(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s)[:60]


def make_executor(spec: str = "process", workers: int | None = None) -> Executor:
    """``inline``, ``process``, ``dask`` or ``dask://HOST:PORT`` (see the module docstring).

    >>> make_executor("inline").describe()
    'inline, 1 worker'
    >>> make_executor("dask:/host")
    Traceback (most recent call last):
    ...
    panocal.reprocess.executors.ExecutorError: unknown executor 'dask:/host' (expected inline, process, dask, dask://HOST:PORT)
    """
    spec = (spec or "process").strip()
    if workers is not None and int(workers) < 1:
        raise ExecutorError(f"--workers must be >= 1, got {workers}")
    if spec == "inline":
        return InlineExecutor()
    if spec == "process":
        return ProcessExecutor(workers)
    if spec == "dask":
        return DaskExecutor(None, workers)
    if spec.startswith("dask://"):
        hostport = spec[len("dask://"):]
        if not re.fullmatch(r"[A-Za-z0-9_.\-\[\]:]+:\d+", hostport):
            raise ExecutorError(f"executor {spec!r}: expected dask://HOST:PORT, e.g. dask://10.0.0.5:8786")
        return DaskExecutor(f"tcp://{hostport}", workers)
    raise ExecutorError(f"unknown executor {spec!r} (expected {', '.join(EXECUTORS)})")
