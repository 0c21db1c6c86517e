"""Independent tasks in spawned worker processes, shared by the stages that fan out (collect, evaluate).

``LocalExecutor.imap_unordered(fn, tasks)`` yields results as tasks finish, in
any order, so the caller can write each one as soon as it is done. ``fn`` must
be a module-level function (picklable).
"""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterable, Iterator

from .errors import InputError


class LocalExecutor:
    """``workers`` spawned processes (``workers=1`` runs in this process: easiest to debug); each worker
    runs ``initializer(*initargs)`` first (not this process).

    A worker that dies (or cannot start, e.g. when the main program came from
    stdin, which spawned processes cannot re-import) raises an InputError
    instead of hanging the caller.
    """

    def __init__(self, workers: int = 1, initializer: Callable[..., None] | None = None, initargs: tuple = ()):
        if workers < 1:
            raise InputError(f"--workers must be >= 1, got {workers}")
        self.workers, self.initializer, self.initargs = workers, initializer, initargs

    def imap_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
        tasks = list(tasks)
        if self.workers == 1:
            yield from map(fn, tasks)
            return
        ctx = mp.get_context("spawn")  # MuJoCo and torch state is never forked
        with ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=self.initializer,
                                 initargs=self.initargs) as pool:
            futures = [pool.submit(fn, t) for t in tasks]
            try:
                for future in as_completed(futures):
                    yield future.result()
            except BrokenProcessPool as e:
                raise InputError(f"a worker process died ({e}); run with --workers 1 to see why, or "
                                 "start Python from a file rather than stdin") from None
            finally:
                for f in futures:
                    f.cancel()


def single_torch_thread() -> None:
    """Worker initializer: one torch thread per process, so that ``workers`` processes share the cores."""
    import torch

    torch.set_num_threads(1)
