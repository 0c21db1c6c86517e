import os

import pytest

from vertiadaptor.collect.executors import LocalExecutor, make_executor
from vertiadaptor.errors import InputError
from vertiadaptor.parallel import WorkerDied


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
    with pytest.raises(InputError, match="--workers"):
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
