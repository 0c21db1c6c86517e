"""Independent tasks in spawned worker processes or on a Ray cluster, shared by the stages that fan out
(collect, evaluate, navigate, demo).

Every executor's ``imap_unordered(fn, tasks)`` yields results as tasks finish,
in any order, so the caller can write each one as soon as it is done. ``fn``
must be a module-level function (picklable). ``LocalExecutor``: processes on
this machine; ``RayExecutor``: Ray tasks (the optional extra ``ray``);
``make_executor`` picks one for a command's ``--executor``.

Workers die with the process that started them, a ``kill -9`` included: on
Linux the kernel sends them SIGKILL when their parent ends
(``PR_SET_PDEATHSIG``; strictly, when the parent's thread that started them
ends, which is the thread that iterates ``imap_unordered``), elsewhere a
daemon thread in each worker exits it once ``os.getppid()`` changes. Without
this they would finish their task and then wait for ever on a task queue that
no one writes to. The multiprocessing resource tracker needs nothing of its
own: it exits when the last process holding its pipe (the parent and the
workers) is gone.
"""

from __future__ import annotations

import ctypes
import functools
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterable, Iterator, Literal, Protocol

from .errors import InputError

PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal this process gets when its parent ends (linux/prctl.h)"""
PARENT_POLL_S = 0.5
"""how often a worker without the parent-death signal looks whether its parent is still there"""


class TaskExecutor(Protocol):
    def imap_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]: ...


class WorkerDied(InputError):
    """A worker process died (killed, out of memory) or could not start; ``task``: its task when known (one
    process a task), else None."""

    def __init__(self, task: Any = None):
        self.task = task
        super().__init__("a worker process died (killed, out of memory, or it could not start); run with one "
                         "worker to see why, or start Python from a file rather than stdin")


class LocalExecutor:
    """``workers`` spawned processes (``workers=1`` runs in this process: easiest to debug); each worker
    runs ``initializer(*initargs)`` first (not this process).

    ``process_per_task``: every task in a new spawned process of its own, also with one worker (the code as
    it is when the task starts, its memory given back when it ends, a death names its task). A worker that
    dies (or cannot start, e.g. when the main program came from stdin, which spawned processes cannot
    re-import) raises :class:`WorkerDied` instead of hanging the caller.
    """

    def __init__(self, workers: int = 1, initializer: Callable[..., None] | None = None, initargs: tuple = (),
                 process_per_task: bool = False):
        if workers < 1:
            raise InputError(f"workers must be >= 1, got {workers}", field="workers")
        self.workers, self.initializer, self.initargs = workers, initializer, initargs
        self.process_per_task = process_per_task

    def imap_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
        tasks = list(tasks)
        if self.workers == 1 and not self.process_per_task:
            yield from map(fn, tasks)
            return
        if self.process_per_task:  # threads that each wait on a process of their own
            pool, run = ThreadPoolExecutor(self.workers), functools.partial(self._in_new_process, fn)
        else:
            pool, run = self._processes(self.workers), fn
        with pool:
            futures = [pool.submit(run, t) for t in tasks]
            try:
                for future in as_completed(futures):
                    yield future.result()
            except BrokenProcessPool:
                raise WorkerDied() from None
            finally:
                for f in futures:
                    f.cancel()

    def _processes(self, workers: int) -> Executor:
        # MuJoCo and torch state is never forked
        return ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_start_worker,
                                   initargs=(os.getpid(), self.initializer, self.initargs))

    def _in_new_process(self, fn: Callable[[Any], Any], task: Any) -> Any:
        with self._processes(1) as pool:
            try:
                return pool.submit(fn, task).result()
            except BrokenProcessPool:
                raise WorkerDied(task) from None


class RayExecutor:
    """Tasks as Ray remote functions, at most ``max_in_flight`` submitted at once; joins the Ray this process
    has initialised, else the cluster at ``address``, else starts a local Ray with ``num_cpus``. Each task runs
    ``initializer(*initargs)`` first (a Ray worker process serves many tasks, so it must be idempotent)."""

    def __init__(self, address: str | None = None, num_cpus: int | None = None, max_in_flight: int = 64,
                 initializer: Callable[..., None] | None = None, initargs: tuple = ()):
        try:
            import ray
        except ImportError:
            raise InputError("the Ray executor needs ray: pip install 'vertiadaptor[ray]'") from None
        self.ray = ray
        if not ray.is_initialized():
            ray.init(address=address, num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        self.max_in_flight, self.initializer, self.initargs = max_in_flight, initializer, initargs

    def imap_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
        remote = self.ray.remote(_initialized_call)
        pending, queue = [], list(tasks)
        while queue or pending:
            while queue and len(pending) < self.max_in_flight:
                pending.append(remote.remote(self.initializer, self.initargs, fn, queue.pop(0)))
            done, pending = self.ray.wait(pending, num_returns=1)
            yield self.ray.get(done[0])


def _initialized_call(initializer: Callable[..., None] | None, initargs: tuple, fn: Callable[[Any], Any],
                      task: Any) -> Any:
    """A Ray task: ``initializer(*initargs)``, then ``fn(task)``."""
    if initializer is not None:
        initializer(*initargs)
    return fn(task)


def make_executor(kind: Literal["local", "ray"], workers: int, address: str | None = None,
                  initializer: Callable[..., None] | None = None) -> TaskExecutor:
    """The executor of ``--executor kind``: ``workers`` local processes, or Ray (the cluster at ``address``;
    without one a Ray started here with ``workers`` CPUs); ``initializer`` runs in every worker first."""
    if kind == "local":
        return LocalExecutor(workers, initializer)
    if kind == "ray":
        return RayExecutor(address=address, num_cpus=None if address else workers, initializer=initializer)
    raise InputError(f"executor must be 'local' or 'ray', got {kind!r}", field="executor")


def _start_worker(parent_pid: int, initializer: Callable[..., None] | None, initargs: tuple) -> None:
    """A worker's first call: die with the parent ``parent_pid``, then the caller's ``initializer``."""
    exit_with_parent(parent_pid)
    if initializer is not None:
        initializer(*initargs)


def exit_with_parent(parent_pid: int) -> None:
    """End this process when its parent ``parent_pid`` ends: the parent-death signal SIGKILL on Linux, else a
    daemon thread that watches the parent; at once if the parent is gone already."""
    if not _parent_death_signal(signal.SIGKILL):
        watch_parent(parent_pid)
    if os.getppid() != parent_pid:  # the parent ended before the signal was armed
        os._exit(1)


def watch_parent(parent_pid: int) -> None:
    """The portable way: a daemon thread that exits this process (code 1) once ``os.getppid()`` is no longer
    ``parent_pid`` (the orphan was adopted by init or a subreaper), looking every :data:`PARENT_POLL_S`."""
    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="watch-parent", daemon=True).start()


def _parent_death_signal(signum: int) -> bool:
    """Ask the Linux kernel to send ``signum`` to this process when its parent ends; False where there is no
    such call (not Linux, no libc) or it is refused."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return False
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    prctl.restype = ctypes.c_int
    return prctl(PR_SET_PDEATHSIG, signum, 0, 0, 0) == 0


def single_torch_thread() -> None:
    """Worker initializer: one torch thread per process, so that ``workers`` processes share the cores."""
    import torch

    torch.set_num_threads(1)
