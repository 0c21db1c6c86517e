"""Independent tasks in spawned worker processes, shared by the stages that fan out (collect, evaluate, demo).

``LocalExecutor.imap_unordered(fn, tasks)`` yields results as tasks finish, in
any order, so the caller can write each one as soon as it is done. ``fn`` must
be a module-level function (picklable).
"""

from __future__ import annotations

import functools
import multiprocessing as mp
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterable, Iterator

from .errors import InputError


class WorkerDied(InputError):
    """A worker process died (killed, out of memory) or could not start; ``task``: its task when known (one
    process a task), else None."""

    def __init__(self, task: Any = None):
        self.task = task
        super().__init__("a worker process died (killed, out of memory, or it could not start); run with "
                         "--workers 1 to see why, or start Python from a file rather than stdin")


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
            raise InputError(f"--workers must be >= 1, got {workers}")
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
        return ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=self.initializer,
                                   initargs=self.initargs)

    def _in_new_process(self, fn: Callable[[Any], Any], task: Any) -> Any:
        with self._processes(1) as pool:
            try:
                return pool.submit(fn, task).result()
            except BrokenProcessPool:
                raise WorkerDied(task) from None


def single_torch_thread() -> None:
    """Worker initializer: one torch thread per process, so that ``workers`` processes share the cores."""
    import torch

    torch.set_num_threads(1)
