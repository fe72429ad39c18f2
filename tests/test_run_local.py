"""Running items side by side: order, errors, and PyTorch's thread count."""

from __future__ import annotations

import threading
import time

import pytest
import torch

from etmvs_cli.run.local import intra_op_threads, ordered_map


@pytest.mark.parametrize("workers", [1, 2, 4])
def test_results_come_in_the_order_of_the_items(workers):
    def slow_for_small(item: int) -> int:
        time.sleep(0.002 * (10 - item))  # early items finish last
        return item * item

    assert list(ordered_map(slow_for_small, range(10), workers)) == [i * i for i in range(10)]


def test_work_runs_in_several_threads():
    seen, barrier = set(), threading.Barrier(2, timeout=5)

    def meet(item: int) -> int:
        seen.add(threading.get_ident())
        barrier.wait()  # only returns once two items run at the same time
        return item

    assert list(ordered_map(meet, range(4), workers=2)) == [0, 1, 2, 3]
    assert len(seen) == 2


def test_an_error_is_raised_at_its_item_and_stops_the_rest():
    started = []

    def fail_at_three(item: int) -> int:
        started.append(item)
        if item == 3:
            raise ValueError("item 3 is bad")
        time.sleep(0.01)
        return item

    results = []
    with pytest.raises(ValueError, match="item 3"):
        for result in ordered_map(fail_at_three, range(100), workers=2):
            results.append(result)
    assert results == [0, 1, 2]
    assert len(started) < 100  # the items not yet started were dropped


def test_intra_op_threads_are_restored():
    before = torch.get_num_threads()
    with intra_op_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError):
        with intra_op_threads(1):
            raise RuntimeError("inside")
    assert torch.get_num_threads() == before
