"""Where a world's example windows come from relative to its queries: other-drive, same-drive, any."""

import pytest
import torch

from vertiadaptor.dataset.sampler import world_windows

LENGTHS = [100, 37, 64, 250]


def _covered(windows, length):
    return [{(e, t) for t in range(t0, t0 + length)} for e, t0 in windows]


@pytest.mark.parametrize("seed", range(40))
def test_other_drive_examples_share_no_drive_with_a_query(seed):
    g = torch.Generator().manual_seed(seed)
    windows = world_windows(LENGTHS, 7, 10, g, examples=3, source="other-drive")
    examples, queries = windows[:3], windows[3:]
    assert len({e for e, _ in examples}) == 1
    assert not {e for e, _ in examples} & {e for e, _ in queries}
    for (e, t0) in windows:
        assert 0 <= t0 and t0 + 10 <= LENGTHS[e]
    cells = _covered(windows, 10)
    assert sum(map(len, cells)) == len(set().union(*cells))  # pairwise disjoint


@pytest.mark.parametrize("seed", range(40))
def test_same_drive_queries_come_after_every_example(seed):
    g = torch.Generator().manual_seed(seed)
    windows = world_windows(LENGTHS, 6, 10, g, examples=2, source="same-drive")
    assert len({e for e, _ in windows}) == 1
    last_example = max(t0 for _, t0 in windows[:2]) + 10
    assert all(t0 >= last_example for _, t0 in windows[2:])
    assert LENGTHS[windows[0][0]] // 10 >= 6


def test_the_example_drive_is_any_that_holds_the_examples_and_leaves_the_queries_room():
    lengths = [100, 25, 64, 250]  # drive 1 holds 2 windows of 10: never the example drive for 3 examples
    drives = {world_windows(lengths, 7, 10, torch.Generator().manual_seed(s), 3, "other-drive")[0][0]
              for s in range(200)}
    assert drives == {0, 2, 3}
    with pytest.raises(ValueError, match="other-drive"):
        world_windows([100], 4, 10, torch.Generator(), 2, "other-drive")  # one drive: no other for the queries
