"""Executors: run independent tasks locally (processes) or on a Ray cluster.

Both expose ``imap_unordered(fn, tasks)``: results arrive as tasks finish, in
any order, so the caller can write each one as soon as it is done. ``fn``
must be a module-level function (picklable).
"""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterable, Iterator, Protocol

from ..errors import InputError


class Executor(Protocol):
    def imap_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]: ...


class LocalExecutor:
    """``workers`` spawned processes (``workers=1`` runs in this process: easiest to debug).

    A worker that dies (or cannot start, e.g. when the main program came from
    stdin, which spawned processes cannot re-import) raises an InputError
    instead of hanging the collection.
    """

    def __init__(self, workers: int = 1):
        if workers < 1:
            raise InputError(f"--workers must be >= 1, got {workers}")
        self.workers = workers

    def imap_unordered(self, fn, tasks):
        tasks = list(tasks)
        if self.workers == 1:
            yield from map(fn, tasks)
            return
        ctx = mp.get_context("spawn")  # MuJoCo and torch state is never forked
        with ProcessPoolExecutor(self.workers, mp_context=ctx) as pool:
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


class RayExecutor:
    """Tasks as Ray remote functions; ``address=None`` starts a local Ray with ``num_cpus``."""

    def __init__(self, address: str | None = None, num_cpus: int | None = None, max_in_flight: int = 64):
        try:
            import ray
        except ImportError:
            raise InputError("the Ray executor needs ray: pip install 'vertiadaptor[ray]'") from None
        self.ray = ray
        if not ray.is_initialized():
            ray.init(address=address, num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        self.max_in_flight = max_in_flight

    def imap_unordered(self, fn, tasks):
        remote = self.ray.remote(fn)
        pending, queue = [], list(tasks)
        while queue or pending:
            while queue and len(pending) < self.max_in_flight:
                pending.append(remote.remote(queue.pop(0)))
            done, pending = self.ray.wait(pending, num_returns=1)
            yield self.ray.get(done[0])


def make_executor(kind: str, workers: int, address: str | None = None) -> Executor:
    if kind == "local":
        return LocalExecutor(workers)
    if kind == "ray":
        return RayExecutor(address=address, num_cpus=None if address else workers)
    raise InputError(f"--executor must be 'local' or 'ray', got {kind!r}")
