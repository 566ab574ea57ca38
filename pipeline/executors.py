"""Executors: where a stage's partitions run.

One interface, ``map(fn, stage, keys) -> iterator of fn(stage, key)`` in completion
order.  A stage never knows which executor runs it, so the same partitions go to a
process pool here or to a Ray cluster (:class:`RayExecutor`, ``--executor ray``):
nothing may rely on shared memory, globals or one process.  Results must be small (JSON-able summaries); data goes
through files in the partition's work folder.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import shutil
import signal
import sys
import threading
import time
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, Iterator

from exaug.pipeline.errors import OutputError, StageError
from exaug.pipeline.machine import keep_freed_memory


class Executor:
    workers: int = 1
    #: Frames per partition of the frame-range stages, applied by the runner (None: each stage's default).
    partition_frames: int | None = None

    def map(self, fn: Callable, stage, keys: Iterable[str]) -> Iterator:
        raise NotImplementedError


class SerialExecutor(Executor):
    """Runs partitions in this process, in order (``--workers 1``)."""

    def map(self, fn, stage, keys):
        for k in keys:
            yield fn(stage, k)


def _die_with_parent(parent: int) -> None:
    """End this worker when the process that started it dies (a SIGKILLed run leaves no orphans
    computing partitions nobody will collect).  Linux: the kernel sends SIGKILL on the parent's
    death (PR_SET_PDEATHSIG); elsewhere a daemon thread polls the parent id."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1
            if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0:
                if os.getppid() != parent:  # the parent died before prctl took effect
                    os._exit(1)
                return
        except (OSError, AttributeError):  # pragma: no cover - no usable libc
            pass

    def watch():  # pragma: no cover - non-Linux
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="exaug-parent-watch").start()


def _init_worker(threads: int, parent: int | None = None) -> None:
    if parent is not None:
        _die_with_parent(parent)
    keep_freed_memory()
    # Each worker gets its share of the cores; BLAS/torch pools would otherwise oversubscribe.
    # The variables cover libraries a partition imports later; importing torch here
    # would cost every worker a second of start-up even for stages that never use it.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    if "torch" in sys.modules:  # pragma: no cover - only when a start method copies modules
        sys.modules["torch"].set_num_threads(threads)
    try:
        import cv2  # lazy: loads cv2

        cv2.setNumThreads(threads)
    except ImportError:  # pragma: no cover
        pass


class LocalExecutor(Executor):
    """A pool of ``workers`` spawned processes (``--workers N``)."""

    def __init__(self, workers: int = 2):
        self.workers = max(1, int(workers))

    def map(self, fn, stage, keys):
        keys = list(keys)
        if self.workers == 1 or len(keys) <= 1:
            yield from SerialExecutor().map(fn, stage, keys)
            return
        threads = max(1, (os.cpu_count() or 1) // self.workers)
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(threads, os.getpid())) as pool:
            pending = {pool.submit(fn, stage, k) for k in keys}
            workers = list(getattr(pool, "_processes", {}).values())  # to name how one died
            try:
                while pending:
                    done, pending = wait(pending, return_when=FIRST_EXCEPTION)
                    for f in done:
                        try:
                            yield f.result()  # re-raises a worker's error here
                        except BrokenProcessPool:
                            raise worker_died(stage, workers) from None
            finally:
                for f in pending:
                    f.cancel()


def worker_died(stage, workers: list) -> "StageError":
    """The error for a pool whose worker ended without raising (a signal: SIGBUS from a memory map
    on a full disk, SIGKILL from the out-of-memory killer, a crash in native code): one line naming
    the stage's output, how the worker ended and the output's free space, instead of
    BrokenProcessPool's traceback.  Nothing of the stage is published; finished partitions stay for
    a rerun."""
    how = "ended abruptly"
    for _ in range(20):  # the dead worker's exit code is set once the pool has reaped it
        codes = [p.exitcode for p in workers if p.exitcode not in (None, 0, -signal.SIGTERM)]
        if codes:
            code = codes[0]
            if code < 0:
                try:
                    how = f"was killed by {signal.Signals(-code).name}"
                except ValueError:
                    how = f"was killed by signal {-code}"
            else:
                how = f"exited with code {code}"
            break
        time.sleep(0.05)
    out = stage.out
    where = out.parent if out.parent.exists() else out
    try:
        free = shutil.disk_usage(where).free
        space = f"{free / 2**20:.1f} MiB free on {where}"
    except OSError:
        free, space = None, f"free space of {where} unknown"
    cause = {"SIGBUS": "a memory-mapped file could not be stored, as on a full disk",
             "SIGKILL": "often the out-of-memory killer",
             "SIGSEGV": "a crash in native code"}.get(how.rsplit(" ", 1)[-1])
    hint = f" ({cause})" if cause else ""
    if free is not None and free < 2**20:
        hint = " (the disk is full: free space and run again)"
    return StageError(f"{stage.label}: a worker process {how}{hint} while writing {out}; {space}; "
                      "nothing was published (finished partitions are kept for a rerun)")


class RayExecutor(Executor):
    """Partitions as Ray tasks (``--executor ray``), on a local Ray or a cluster (``--address``).

    Each partition is one task running the runner's partition body (process aside, publish by
    rename into the stage's partial folder), so the output folder must be on a filesystem every
    node sees at the same path; finalize runs here, as with the process pool, so the outputs are
    the same bytes.  A task asks for ``cpus`` CPUs and, when the stage runs a network on CUDA
    (``stage.device``), ``gpus`` GPUs.  A task whose worker process dies (killed, out of memory,
    a node lost) is retried ``max_retries`` times by Ray; an exception a stage raises is not
    retried (bad input stays bad) and stops the map like the process pool's.

    ``address``: None starts a local Ray with ``workers`` CPUs (``ray.init(num_cpus=...)``);
    ``"auto"`` or ``HOST:PORT`` joins a running cluster (``ray start --head`` there).  The Ray
    connection is opened on first use and left open for the following stages.  ``last_nodes``:
    partitions per node IP address of the last map (the stage report's ``nodes``).
    """

    def __init__(self, workers: int = 2, address: str | None = None, cpus: float = 1.0, gpus: float = 1.0,
                 max_retries: int = 3, partition_frames: int | None = None):
        self.workers = max(1, int(workers))
        self.address = address
        self.cpus = float(cpus)
        self.gpus = float(gpus)
        self.max_retries = int(max_retries)
        self.partition_frames = partition_frames

    def _ray(self):
        try:
            import ray  # lazy: loads ray
        except ImportError:
            raise OutputError("--executor ray needs Ray: pip install 'exaug[ray]' (make setup installs it)") from None
        # The first failing task's error reaches the user (one line); the other tasks of a stopped
        # map are cancelled, and Ray would print a traceback for each of them as "unhandled".
        os.environ.setdefault("RAY_IGNORE_UNHANDLED_ERRORS", "1")
        if not ray.is_initialized():
            # Workers find the project through the same installed package; the log of each task goes
            # to Ray's session folder, not to this terminal (the progress bar stays readable).
            kw = {"address": self.address} if self.address else {"num_cpus": self.workers}
            ray.init(log_to_driver=False, include_dashboard=False, **kw)
        return ray

    def map(self, fn, stage, keys):
        keys = list(keys)
        self.last_nodes: dict[str, int] = {}
        if not keys:
            return
        ray = self._ray()
        device = str(getattr(stage, "device", "cpu") or "cpu")
        gpus = self.gpus if device.startswith("cuda") else 0
        task = ray.remote(_ray_task).options(num_cpus=self.cpus, num_gpus=gpus, max_retries=self.max_retries,
                                             retry_exceptions=False)
        ref = ray.put(stage)
        threads = max(1, int(self.cpus))
        pending = {task.remote(fn, ref, k, threads): k for k in keys}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for r in done:
                    pending.pop(r)
                    node, res = _unwrap(ray, r)  # re-raises a task's error here
                    self.last_nodes[node] = self.last_nodes.get(node, 0) + 1
                    yield res
        finally:
            for r in pending:
                ray.cancel(r, force=True)


def _unwrap(ray, ref):
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as e:
        # The stage's own exception (StageError, InputError, ...) with its message, as the pool gives it.
        cause = getattr(e, "cause", None)
        if isinstance(cause, BaseException):
            raise cause from None
        raise


def _ray_task(fn, stage, key, threads):
    """(the node's IP address, ``fn(stage, key)``): the runner's report says where partitions ran."""
    import ray  # lazy: loads ray

    _init_worker(threads)  # a task gets the threads of the CPUs it asked for
    return ray.util.get_node_ip_address(), fn(stage, key)


#: The CLI's choice of executor (``--executor``, ``--address``, ``--partition-frames`` of
#: :func:`exaug.pipeline.cliutil.workers_option`), read by :func:`make_executor`.
_CLI: dict = {"kind": "process", "address": None, "partition_frames": None}


def configure(kind: str = "process", address: str | None = None, partition_frames: int | None = None) -> None:
    """Set what :func:`make_executor` builds for this process's commands (the CLI calls it)."""
    _CLI.update(kind=kind, address=address, partition_frames=partition_frames)


def make_executor(workers: int, kind: str | None = None, address: str | None = None,
                  partition_frames: int | None = None) -> Executor:
    """``kind`` "process" (the default): serial for one worker, else a process pool; "ray": a
    :class:`RayExecutor` (``address`` as there).  Arguments left out come from :func:`configure`."""
    kind = kind or _CLI["kind"]
    address = address or _CLI["address"]
    pf = partition_frames or _CLI["partition_frames"]
    if kind == "ray":
        return RayExecutor(workers, address=address, partition_frames=pf)
    if kind != "process":
        raise ValueError(f"executor must be 'process' or 'ray', got {kind!r}")
    ex = SerialExecutor() if workers <= 1 else LocalExecutor(workers)
    ex.partition_frames = pf
    return ex
