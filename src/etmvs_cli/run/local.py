"""Per-view work in this process: inline, or side by side in threads.

Small tensor operations (a few hundred thousand elements, as in depth-map fusion) barely gain
from PyTorch's intra-op threads: each operation splits its loop, wakes the pool and waits for
it, and the Python between operations runs on one core. Giving each of several items (views)
its own thread, each running its operations on one core, keeps every core busy instead. PyTorch
releases the GIL inside its kernels, and so do the NumPy and OpenCV file readers.
"""

from __future__ import annotations

import itertools
import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from typing import TypeVar

from etmvs_cli.run.job import ViewJob

Item = TypeVar("Item")
Result = TypeVar("Result")


def worker_count(workers: int = -1) -> int:
    """``workers`` where it is positive, else every core this process may run on (its CPU
    affinity, which a container or ``taskset`` can make smaller than ``os.cpu_count()``)."""
    if workers >= 1:
        return workers
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


@contextmanager
def intra_op_threads(count: int) -> Iterator[None]:
    """Within the block, PyTorch operations use ``count`` threads; the previous count after it.

    The setting is process-wide (``torch.set_num_threads``), so it also applies to any other
    thread of the process that runs PyTorch operations meanwhile.
    """
    import torch  # here, so that choosing an executor does not load PyTorch

    previous = torch.get_num_threads()
    if count == previous:
        yield
        return
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def ordered_map(function: Callable[[Item], Result], items: Iterable[Item], workers: int) -> Iterator[Result]:
    """``function(item)`` for each item, yielded in the order of ``items``.

    With ``workers > 1`` the calls run in that many threads, at most ``2 * workers`` items ahead
    of the consumer (so finished results do not pile up); with one worker they run inline. An
    exception is raised where its item is reached; the items not yet started are dropped and
    those running are waited for.
    """
    if workers <= 1:
        for item in items:
            yield function(item)
        return
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="etmvs")
    pending: deque[Future] = deque()
    try:
        for item in items:
            pending.append(pool.submit(function, item))
            if len(pending) >= 2 * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for future in pending:
            future.cancel()
        pool.shutdown(wait=True)


def run_local(job: ViewJob, items: Iterable[Item], workers: int = 1) -> Iterator[Result]:
    """``job`` over ``items`` in this process (see :func:`ordered_map`); one state for all threads.

    ``job.setup()`` runs at the first item, so nothing is loaded when there is nothing to do.
    """
    iterator = iter(items)
    first = next(iterator, _NOTHING)
    if first is _NOTHING:
        return
    state = job.setup()

    def work(item: Item) -> Result:
        return job.work(state, item)

    yield from ordered_map(work, itertools.chain([first], iterator), workers)


_NOTHING = object()
