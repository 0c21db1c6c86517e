import os

import pytest

from vertiadaptor.collect.executors import LocalExecutor, make_executor
from vertiadaptor.errors import InputError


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
