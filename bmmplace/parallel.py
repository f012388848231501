"""Parallel and cluster execution: the one place that maps a function over chunks of views.

The ``parallel`` config section chooses the engine:

* ``local`` — a ``concurrent.futures.ProcessPoolExecutor`` of ``parallel.jobs`` workers
  (null or 0 = every core this process may use), started with the ``spawn`` method so it is
  safe whatever threads (BLAS, OpenCV, HDF5) the parent holds.  ``jobs: 1`` runs everything in
  this process, with no pool at all; a map of a single item does too.
* ``dask`` — tasks on a ``dask.distributed.Client``: connected to ``parallel.scheduler`` when
  it is an address (a cluster started by ``dask scheduler``/``dask worker``, dask-jobqueue on
  Slurm, dask-kubernetes…), else on a ``LocalCluster`` of ``jobs`` worker processes started
  here and closed at the end.

Results always come back in the order of the items, and each item is computed by the same
function on the same inputs whichever engine runs it, so every artifact equals the one
``jobs: 1`` writes, value for value (checked by ``tests/test_parallel.py``).  The engine is
not part of any stage's cache key for that reason.

``--jobs N`` means N cores.  With one job the maps run in this process with OpenCV's own
thread pool held to one thread (and BLAS's, when ``threadpoolctl`` is installed) for as long as
the engine is open; pool workers start with ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` and
``MKL_NUM_THREADS`` at 1 and OpenCV at one thread, so N workers never run more than N busy
threads.  A process that runs SIFT keeps glibc's allocator from returning every large buffer
to the kernel (``tune_malloc``, called by the camera task): SIFT allocates and frees image
pyramids of several MiB per frame, and mapping them afresh each time cost as much system time
(page faults) as the SIFT itself.

A map's tasks are submitted when ``imap`` is called, not when its first result is read, so a
stage can start all its maps before it writes the first result: the workers never wait on the
parent's writing.  A map of large items or results (``imap(ahead=k)``) submits its first ``k``
and then one more as each result is read, so the parent holds a few of them, not all.

Work functions must be importable module-level functions (they are pickled by reference).
A ``shared`` argument (a feature database, the config) is sent once per map: scattered to
every dask worker, or pickled with each pool task (maps are cut into a few tasks per worker,
so that is a few copies).
"""

from __future__ import annotations

import collections
import contextlib
import functools
import itertools
import logging
import multiprocessing
import os
import uuid
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from tqdm import tqdm

from bmmplace.errors import ConfigError, RunError, setting

log = logging.getLogger(__name__)

ENGINES = ("local", "dask")
_END = object()  # the end of a map's items
# How long a dask scheduler given by address may take to answer before the run stops.
CONNECT_TIMEOUT = "10s"


def cpu_count() -> int:
    """Cores this process may run on (the affinity mask, e.g. a Slurm or container limit)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def settings(cfg: dict) -> dict:
    """The ``parallel`` section of a full config, checked: ``{"jobs", "engine", "scheduler", "chunk_size"}``.

    ``jobs`` comes back resolved (null/0 = ``cpu_count()``).  The schema already refuses bad
    types; this also guards library callers that pass hand-made dicts.
    """
    from bmmplace.config import section_defaults

    p = section_defaults("parallel", (cfg or {}).get("parallel"))
    jobs = p["jobs"]
    if jobs is None:
        jobs = 0
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 0:
        raise ConfigError(
            f"parallel.jobs must be null or an integer >= 0, not {jobs!r}",
            path="config",
            hint=f"e.g. {setting('parallel.jobs', 4)} (0 or null = all cores)",
        )
    if p["engine"] not in ENGINES:
        raise ConfigError(
            f"parallel.engine must be one of {', '.join(ENGINES)}, not {p['engine']!r}",
            path="config",
            hint=f"e.g. {setting('parallel.engine', 'dask')}",
        )
    scheduler = p["scheduler"]
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise ConfigError(
            f"parallel.scheduler must be null or a scheduler address, not {scheduler!r}",
            path="config",
            hint=f"e.g. {setting('parallel.scheduler', 'tcp://10.0.0.5:8786')}",
        )
    size = p["chunk_size"]
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise ConfigError(
            f"parallel.chunk_size must be an integer >= 1, not {size!r}",
            path="config",
            hint=f"e.g. {setting('parallel.chunk_size', 64)}",
        )
    return {"jobs": jobs or cpu_count(), "engine": p["engine"], "scheduler": scheduler, "chunk_size": size}


def chunk_bounds(n: int, size: int) -> list[tuple[int, int]]:
    """``[(start, stop), …]`` cutting ``range(n)`` into consecutive pieces of at most ``size``."""
    size = max(1, int(size))
    return [(a, min(n, a + size)) for a in range(0, n, size)]


def split_even(n: int, parts: int, multiple: int = 1) -> list[tuple[int, int]]:
    """``range(n)`` in at most ``parts`` consecutive pieces whose bounds are multiples of ``multiple``.

    Used where a function itself works in blocks of ``multiple`` rows (the feature database's
    matching): cutting only at its block bounds keeps every block, and so every floating-point
    sum, exactly as one call over all rows makes it.
    """
    if n <= 0:
        return []
    multiple = max(1, int(multiple))
    blocks = -(-n // multiple)
    per = -(-blocks // max(1, parts))
    return [(a * multiple, min(n, (a + per) * multiple)) for a in range(0, blocks, per)]


# Threads of the numeric libraries in a pool worker: read by OpenMP, OpenBLAS and MKL when they
# load, so they are in the environment the worker is spawned with.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
# glibc mallopt parameters: M_TRIM_THRESHOLD, M_MMAP_THRESHOLD.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD = 32 << 20  # glibc's largest dynamic threshold: a SIFT pyramid level of a 1080p frame is 8 MiB
# Free memory kept at the heap's top before it is given back: more than one frame's SIFT frees
# at once (a 960 x 540 frame, doubled, makes ~100 MiB of pyramids; with 64 MiB every other
# frame was faulted in afresh).  Memory the frame held anyway: the peak does not grow.
_TRIM_THRESHOLD = 256 << 20
_malloc_tuned = False


def tune_malloc() -> None:
    """Serve buffers up to 32 MiB from the heap and keep up to 256 MiB of it free (glibc only).

    By default glibc maps a large buffer with mmap and unmaps it on free, and gives the top of
    the heap back once 2x the last such buffer is free there; a SIFT frame allocates and frees
    several pyramids of MiBs, so every frame faulted them in again: on 960 x 540 frames that
    was as much system time as user time, and two workers faulting at once slowed each other.
    Kept in the heap, the buffers are reused.  Larger arrays (a long log's) are still mapped on
    their own and returned on free.  Only for work that allocates such buffers over and over
    (the heap then keeps what it could give back); a no-op where there is no glibc ``mallopt``.
    """
    global _malloc_tuned
    if _malloc_tuned:
        return
    _malloc_tuned = True
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # pragma: no cover - not glibc (musl, macOS)
        return
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)
    mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)


def trim_heap() -> None:
    """Give the heap's free memory back to the kernel (glibc ``malloc_trim``; a no-op elsewhere).

    glibc keeps freed buffers below its (dynamic, up to 32 MiB) mmap threshold in the heap, and
    after a large buffer is freed it keeps up to twice that free at the heap's top: a stage that
    frees its blocks as it writes them would otherwise not get smaller.  Called between the
    blocks of a stage that writes a long log's matrices, so peak memory follows what is held.
    """
    try:
        import ctypes

        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        pass


@contextlib.contextmanager
def _spawn_env():
    """``WORKER_ENV`` in ``os.environ`` while worker processes are spawned, then as it was."""
    saved = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class _OneCore:
    """Holds this process's compute threads to one while the engine runs maps in it.

    OpenCV's pool (``cv2.setNumThreads``), and the BLAS and OpenMP pools through
    ``threadpoolctl`` when it is installed (it is not a dependency; without it BLAS keeps its
    threads, which extraction does not use).  ``release`` restores what was there.
    """

    def __init__(self):
        self._cv2_threads = None
        self._limits = None
        try:
            import cv2

            self._cv2_threads = cv2.getNumThreads()
            cv2.setNumThreads(1)
        except ImportError:  # pragma: no cover - opencv is a dependency
            pass
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            pass
        else:
            self._limits = threadpool_limits(limits=1)

    def release(self) -> None:
        if self._cv2_threads is not None:
            import cv2

            cv2.setNumThreads(self._cv2_threads)
            self._cv2_threads = None
        if self._limits is not None:
            self._limits.restore_original_limits()
            self._limits = None


def _warm_up(modules) -> int:
    """A pool worker's first task: import the modules its tasks will come from."""
    import importlib

    for name in modules:
        importlib.import_module(name)
    return os.getpid()


def _call_shared(fn, shared, item):
    return fn(item, shared)


def _watch_parent(parent: int) -> None:
    # A pool worker waits on its task queue forever; if the run is killed (kill -9, the OOM
    # killer) nobody tells it, so it leaves as soon as its parent is gone.
    import time

    while os.getppid() == parent:
        time.sleep(0.5)
    os._exit(1)


def _worker_init(parent: int) -> None:
    import threading

    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="bmmplace-parent-watch").start()
    # One worker per core: OpenCV's own thread pool inside each worker would only oversubscribe.
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - opencv is a dependency
        pass


class Engine:
    """Maps functions over items with the configured engine; use as a context manager.

    The pool or LocalCluster is started on the first map that has more than one item and is
    closed by ``close`` (or leaving the ``with`` block), so a stage that never needs it
    starts nothing; a scheduler given by address is connected to when the engine is made.
    """

    def __init__(self, cfg: dict):
        s = settings(cfg)
        self.jobs: int = s["jobs"]
        self.engine: str = s["engine"]
        self.scheduler: str | None = s["scheduler"]
        self.chunk_size: int = s["chunk_size"]
        self._pool: ProcessPoolExecutor | None = None
        self._client = None
        self._cluster = None
        self._one_core: _OneCore | None = None
        if self.engine == "dask" and self.scheduler is not None:
            # A scheduler given by address is dialled at once: an unreachable one stops the
            # stage before it reads any input, not after.
            self.client()

    # -- lifetime -----------------------------------------------------------------------------
    def __enter__(self) -> Engine:
        if self.in_process and self._one_core is None:
            self._one_core = _OneCore()  # --jobs 1: one core while the stage runs, released by close
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def close(self) -> None:
        if self._one_core is not None:
            self._one_core.release()
            self._one_core = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    @property
    def in_process(self) -> bool:
        """True when maps run in this process (local engine with one job)."""
        return self.engine == "local" and self.jobs == 1

    @property
    def workers(self) -> int:
        """How many tasks run at once (for cutting work into a few tasks per worker)."""
        if self.engine == "dask" and self._client is not None:
            return max(1, len(self._client.scheduler_info().get("workers", {})) or self.jobs)
        return self.jobs

    def client(self):
        """The ``dask.distributed.Client`` of the dask engine (started on first use), else None."""
        if self.engine != "dask":
            return None
        if self._client is None:
            self._client, self._cluster = _start_dask(self.scheduler, self.jobs)
        return self._client

    def start(self, *modules: str) -> None:
        """Start the local pool now, its workers importing ``modules`` (where the tasks to come
        are defined) while this process prepares the first map, e.g. reads the dataset.

        Nothing for one job or the dask engine.  For a stage that will map enough items for the
        pool (``imap`` runs fewer than two tasks a worker in this process, pool or not).
        """
        if self.engine == "local" and not self.in_process:
            self._executor(modules)

    def _executor(self, modules: tuple[str, ...] = ()) -> ProcessPoolExecutor:
        if self._pool is None:
            log.debug("parallel: starting a pool of %d worker processes", self.jobs)
            self._pool = ProcessPoolExecutor(
                max_workers=self.jobs,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init,
                initargs=(os.getpid(),),
            )
            # The pool spawns a worker per submit until it has ``jobs``: one warm-up task each,
            # now, so every worker is spawned with WORKER_ENV in its environment.
            with _spawn_env():
                for _ in range(self.jobs):
                    self._pool.submit(_warm_up, modules)
        return self._pool

    def runs_here(self, n_items: int) -> bool:
        """Whether a map of ``n_items`` runs in this process rather than on workers."""
        # A local pool costs about a second to start (spawned interpreters importing numpy
        # and OpenCV): fewer than two tasks a worker run here, where they finish sooner.
        return self.in_process or n_items < 2 or (self.engine == "local" and n_items < 2 * self.workers)

    # -- mapping ------------------------------------------------------------------------------
    def imap(
        self,
        fn: Callable,
        items: Iterable,
        *,
        shared=None,
        desc: str | None = None,
        progress: bool = False,
        ahead: int | None = None,
    ) -> Iterator:
        """``fn(item)`` (or ``fn(item, shared)`` when ``shared`` is given) for each item, yielded in order.

        On workers, every item is submitted by this call, before the first result is read: a
        caller may start several maps and then read them one after the other.  In this process
        an item is computed when its result is read.

        ``ahead``: on workers, at most this many items submitted and not yet read; ``items``
        (a sequence: its length decides where the map runs) is then taken one item at a time,
        the next each time a result is read, so a map whose items or results are large holds
        a few of them at once rather than all.  A result is let go once it has been yielded.
        """
        if ahead is None:
            items = list(items)
        n = len(items)
        call = fn if shared is None else functools.partial(_call_shared, fn, shared)
        if self.runs_here(n):
            return self._here(call, items, n, desc, progress)
        client = None
        if self.engine == "dask":
            client = self.client()
            # Keys named after the task's function (not the wrapper): the dashboard and the
            # scheduler's task prefixes say what runs.
            prefix = f"{getattr(fn, '__name__', 'task').lstrip('_')}-{uuid.uuid4().hex}"
            number = itertools.count()
            if shared is not None:
                [remote] = client.scatter([shared], broadcast=True, hash=False)

                def submit(item):
                    return client.submit(_call_shared, fn, remote, item, key=f"{prefix}-{next(number)}", pure=False)
            else:

                def submit(item):
                    return client.submit(fn, item, key=f"{prefix}-{next(number)}", pure=False)
        else:
            pool = self._executor()

            def submit(item):
                return pool.submit(call, item)

        rest = iter(items)
        window = collections.deque(submit(item) for item in itertools.islice(rest, max(1, ahead or n)))
        return self._in_order(window, rest, submit, client, n, desc, progress)

    @staticmethod
    def _bar(n: int, desc, progress) -> tqdm:
        return tqdm(total=n, desc=desc, unit="chunk", disable=not progress or n < 2)

    def _here(self, call, items, n, desc, progress) -> Iterator:
        with self._bar(n, desc, progress) as bar:
            for item in items:
                yield call(item)
                bar.update()

    def _in_order(self, window, rest, submit, client, n, desc, progress) -> Iterator:
        """The results of the submitted ``window``, in order, each read one submitting the next of ``rest``."""
        try:
            with self._bar(n, desc, progress) as bar:
                while window:
                    fut = window.popleft()
                    if client is not None:
                        result = fut.result()
                    else:
                        try:
                            result = fut.result()
                        except BrokenProcessPool as err:
                            raise RunError(
                                "a worker process died (killed, or out of memory)",
                                path="config",
                                hint="rerun with fewer parallel.jobs or a smaller parallel.chunk_size",
                            ) from err
                    # Out of the window, the future (and so its result) is the caller's alone.
                    del fut
                    item = next(rest, _END)
                    if item is not _END:
                        window.append(submit(item))
                    yield result
                    del result
                    bar.update()
        finally:
            if client is not None:
                client.cancel(list(window))
            else:
                for fut in window:
                    fut.cancel()

    def map(self, fn: Callable, items: Iterable, **kwargs) -> list:
        """``list(imap(...))``: every result, in the order of ``items``."""
        return list(self.imap(fn, items, **kwargs))


def _start_dask(scheduler: str | None, jobs: int):
    """(client, cluster or None): connect to ``scheduler``, or start a LocalCluster of ``jobs`` processes."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError as err:  # pragma: no cover - dask and distributed are dependencies
        raise ConfigError(
            f"parallel.engine dask needs dask.distributed: {err}",
            path="config",
            hint=f"pip install 'dask[distributed]', or {setting('parallel.engine', 'local')}",
        ) from err
    if scheduler is None:
        log.info("parallel: starting a dask LocalCluster of %d worker processes", jobs)
        with _spawn_env():  # one thread per worker process, as the local pool's
            cluster = LocalCluster(
                n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None, host="127.0.0.1"
            )
        return Client(cluster), cluster
    log.info("parallel: connecting to the dask scheduler at %s", scheduler)
    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError, ValueError) as err:
        raise RunError(
            f"cannot reach the dask scheduler at {scheduler}: {type(err).__name__}: {err}".rstrip(": "),
            path="config",
            hint="start the scheduler and its workers, or fix parallel.scheduler; leave it null for a LocalCluster",
        ) from None
    return client, None


@contextlib.contextmanager
def client_for(cfg: dict):
    """``with client_for(cfg) as client``: the dask Client an estimator may run its E-step on
    (``fit(..., client=client)``), or None for the local engine; a LocalCluster started for it
    is closed on leaving the block."""
    with Engine(cfg) as eng:
        yield eng.client()
