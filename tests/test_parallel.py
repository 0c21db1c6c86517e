"""Executors: every result once, dead workers named, Ray's bounded submission and its initializer (a stand-in
``ray`` module), the choice of ``--executor``."""

import os
import sys
import types

import pytest

from vertiadaptor.errors import InputError
from vertiadaptor.parallel import LocalExecutor, RayExecutor, WorkerDied, make_executor


def square(x: int) -> int:
    return x * x


def die(x: int) -> int:
    os._exit(3)


@pytest.mark.parametrize("workers", [1, 2])
def test_local_executor_returns_every_result(workers):
    assert sorted(LocalExecutor(workers).imap_unordered(square, range(7))) == [x * x for x in range(7)]


def test_dead_worker_raises_instead_of_hanging():
    with pytest.raises(InputError, match="worker process died"):
        list(LocalExecutor(2).imap_unordered(die, range(3)))


def test_bad_executor_arguments():
    with pytest.raises(InputError, match="^workers must be >= 1"):
        LocalExecutor(0)
    with pytest.raises(InputError, match="'local' or 'ray'"):
        make_executor("dask", 2)


def pid(x: int) -> int:
    return os.getpid()


@pytest.mark.parametrize("workers", [1, 2])
def test_a_process_per_task_runs_every_task_in_a_new_process_and_names_the_one_that_died(workers):
    pids = list(LocalExecutor(workers, process_per_task=True).imap_unordered(pid, range(3)))
    assert len(set(pids)) == 3 and os.getpid() not in pids
    with pytest.raises(WorkerDied) as died:
        list(LocalExecutor(workers, process_per_task=True).imap_unordered(die, [7]))
    assert died.value.task == 7


class FakeRay(types.ModuleType):
    """The part of ``ray`` that ``RayExecutor`` calls, in this process: ``remote(f).remote(*args)`` runs
    ``f(*args)`` at once; ``wait`` returns the oldest pending reference; records ``init``'s arguments and the
    most references pending at once."""

    def __init__(self):
        super().__init__("ray")
        self.init_kwargs, self.most_pending = None, 0

    def is_initialized(self) -> bool:
        return self.init_kwargs is not None

    def init(self, **kwargs) -> None:
        self.init_kwargs = kwargs

    def remote(self, fn):
        return types.SimpleNamespace(remote=lambda *args: fn(*args))

    def wait(self, pending, num_returns):
        self.most_pending = max(self.most_pending, len(pending))
        return pending[:num_returns], pending[num_returns:]

    def get(self, ref):
        return ref


calls = []


def note_call(tag: str) -> None:
    calls.append(tag)


def test_ray_executor_submits_at_most_max_in_flight_and_initializes_every_task(monkeypatch):
    ray = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", ray)
    calls.clear()
    executor = RayExecutor(max_in_flight=2, initializer=note_call, initargs=("init",))
    assert list(executor.imap_unordered(square, range(5))) == [x * x for x in range(5)]
    assert ray.most_pending == 2 and calls == ["init"] * 5


@pytest.mark.parametrize("address, num_cpus", [(None, 3), ("ray://head:10001", None)])
def test_make_executor_starts_a_local_ray_with_the_workers_or_joins_the_address(monkeypatch, address, num_cpus):
    ray = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", ray)
    executor = make_executor("ray", 3, address, note_call)
    assert isinstance(executor, RayExecutor) and executor.initializer is note_call
    assert ray.init_kwargs["address"] == address and ray.init_kwargs["num_cpus"] == num_cpus
    local = make_executor("local", 3, address, note_call)
    assert isinstance(local, LocalExecutor) and (local.workers, local.initializer) == (3, note_call)


def test_the_ray_executor_without_ray_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(InputError, match=r"pip install 'vertiadaptor\[ray\]'"):
        make_executor("ray", 2)
