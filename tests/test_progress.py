"""``Progress``: its counts, and ``ticks`` advancing it from this process and from worker processes."""

from __future__ import annotations

import pytest

from vertiadaptor.parallel import LocalExecutor
from vertiadaptor.progress import Progress


def _tick_times(job: tuple[int, object]) -> int:
    n, tick = job
    for _ in range(n):
        tick()
    return n


def test_counts_follow_start_and_advance():
    progress = Progress("test", enabled=False).start(10, 3)
    progress.advance(2)
    progress.advance()
    assert (progress.total, progress.done) == (10, 6)
    progress.start(4)
    assert (progress.total, progress.done) == (4, 0)


@pytest.mark.parametrize("workers", [1, 2])
def test_ticks_reach_the_bar_from_every_worker(workers):
    """Every tick of every task is counted by the time the block ends, once each."""
    progress = Progress("test", enabled=False).start(12)
    with progress.ticks(processes=workers > 1) as tick:
        done = list(LocalExecutor(workers).imap_unordered(_tick_times, [(n, tick) for n in (3, 4, 5)]))
    assert sorted(done) == [3, 4, 5] and progress.done == 12
