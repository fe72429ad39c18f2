"""Work on the rows of point arrays in chunks on a thread pool.

NumPy's element-wise loops, its fancy indexing and scipy's KD-tree queries release the GIL on
large arrays, so that chunks of rows on threads keep every core busy. Where each row's result
depends on that row alone (a transform, a crop test, a gather, a nearest-neighbour query) the
chunked result is bit for bit the serial one; sums over rows are left to the caller, whose
order of additions would change.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from itertools import pairwise
from typing import TypeVar

import numpy as np

from etmvs_cli.run.local import worker_count

T = TypeVar("T")

#: Below this many rows a chunk costs less than handing it to a thread.
MIN_CHUNK_ROWS = 8192
#: Above this many rows a chunk's temporaries outgrow the few hundred kilobytes that a thread's
#: malloc arena reuses from chunk to chunk: freed chunks of megabytes stay resident there, in
#: every thread's arena, and add up to a hundred megabytes and more.
MAX_CHUNK_ROWS = 16_384


def row_slices(
    rows: int, workers: int = -1, chunks_per_worker: int = 1, min_rows: int = MIN_CHUNK_ROWS,
    max_rows: int = MAX_CHUNK_ROWS,
) -> list[slice]:
    """Consecutive slices covering ``range(rows)``: at least ``chunks_per_worker`` per thread where
    that leaves each ``min_rows`` rows, and none over ``max_rows`` rows."""
    threads = worker_count(workers)
    chunks = max(1, min(threads * chunks_per_worker, rows // max(min_rows, 1)), -(-rows // max_rows))
    bounds = [rows * i // chunks for i in range(chunks + 1)]
    return [slice(start, stop) for start, stop in pairwise(bounds) if stop > start]


def map_rows(
    function: Callable[[slice], T], rows: int, workers: int = -1, chunks_per_worker: int = 1,
    min_rows: int = MIN_CHUNK_ROWS, max_rows: int = MAX_CHUNK_ROWS,
) -> list[T]:
    """``function`` on each of :func:`row_slices`, results in row order; on ``workers`` threads
    (-1: all cores), handed out as threads become free (work that is uneven along the rows wants
    several chunks per thread)."""
    slices = row_slices(rows, workers, chunks_per_worker, min_rows, max_rows)
    threads = min(worker_count(workers), len(slices))
    if threads <= 1:
        return [function(chunk) for chunk in slices]
    with ThreadPoolExecutor(max_workers=threads) as pool:
        return list(pool.map(function, slices))


def take_rows(array: np.ndarray, rows: np.ndarray, workers: int = -1) -> np.ndarray:
    """``array[rows]`` for ``array`` (N, ...) and valid integer ``rows`` (M,) -> (M, ...), in chunks."""
    out = np.empty((len(rows),) + array.shape[1:], dtype=array.dtype)
    # "clip" writes straight into ``out`` ("raise" would buffer); the rows are valid already
    map_rows(lambda chunk: np.take(array, rows[chunk], axis=0, out=out[chunk], mode="clip"), len(rows), workers)
    return out


def select_rows(array: np.ndarray, mask_of: Callable[[np.ndarray], np.ndarray], workers: int = -1) -> np.ndarray:
    """``array[mask_of(array)]`` for ``array`` (N, ...) and ``mask_of``: (n, ...) -> (n,) bool, row by
    row: the mask is made in chunks."""
    mask = np.empty(len(array), dtype=bool)

    def test(chunk: slice) -> None:
        mask[chunk] = mask_of(array[chunk])

    map_rows(test, len(array), workers)
    return array[mask]
