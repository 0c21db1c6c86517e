"""Executors: run independent tasks locally (processes, ``vertiadaptor.parallel``) or on a Ray cluster.

Both expose ``imap_unordered(fn, tasks)``: results arrive as tasks finish, in
any order, so the caller can write each one as soon as it is done. ``fn``
must be a module-level function (picklable).
"""

from __future__ import annotations

from typing import Any, Callable, Iterable, Iterator, Protocol

from ..errors import InputError
from ..parallel import LocalExecutor


class Executor(Protocol):
    def imap_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]: ...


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
