"""Nearest-neighbour queries on point clouds with scipy's KD-tree, in parallel and cache-friendly.

KD-tree queries in random order miss the cache on every point; sorting the queries into spatial
order first makes them about five times faster on DTU-sized clouds.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from etmvs_cli.evaluation.rows import map_rows

#: Edge of the cells that order queries (mm on DTU): a few hundred points per cell.
_ORDER_CELL = 2.0
#: Chunks of queries per thread, and their least size: enough to even out the threads' loads.
_QUERY_CHUNKS_PER_WORKER = 16
_MIN_QUERY_CHUNK = 4096


def build_tree(points: np.ndarray, leafsize: int = 16, balanced: bool = False) -> cKDTree:
    """A KD-tree over ``points`` (N, 3); sliding-midpoint splits, which build fastest, unless
    ``balanced`` (median splits and boxes shrunk to the points, for many far queries).

    Small leaves suit searches of a small radius (the thinning); leaves of about 64 points make
    nearest-neighbour searches from far away (outliers, holes) visit fewer boxes.
    """
    return cKDTree(points, leafsize=leafsize, balanced_tree=balanced, compact_nodes=balanced)


def spatial_order(points: np.ndarray, cell: float = _ORDER_CELL) -> np.ndarray:
    """A permutation (N,) that visits ``points`` (N, 3) cell by cell (cells of edge ``cell``)."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    # 20 bits of cell index per axis; farther points (outliers) share the edge cells
    key = np.zeros(len(points), dtype=np.int64)
    for axis in range(3):
        coord = points[:, axis]
        if not (np.isfinite(coord.min()) and np.isfinite(coord.max())):
            coord = np.where(np.isfinite(coord), coord, 0.0)
        cells = np.minimum((coord - coord.min()) * (1.0 / cell), 2**20 - 1).astype(np.int64)
        key <<= 20
        key |= cells
    return np.argsort(key)


def nearest_neighbours(
    queries: np.ndarray, tree: cKDTree, max_distance: float, workers: int = -1, order_cell: float = _ORDER_CELL,
    order: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Distance (N,) and index (N,) of the nearest point of ``tree`` to each of ``queries`` (N, 3).

    Exact below ``max_distance``; distance ``inf`` and index ``tree.n`` where no point of the tree
    is closer than that (the smaller ``max_distance``, the less a query far from every target
    costs). ``order_cell``: the edge of the cells that order the queries, in the clouds' unit (a
    few hundred points per cell); ``order``: a spatial order (N,) of the queries to use instead
    (:func:`spatial_order` of points that a similarity has since moved is still one).

    The queries go to ``workers`` threads in many chunks, handed out as threads become free:
    scipy's own ``workers`` splits them in one range per thread, and in spatial order the costly
    ones (far from every target) bunch up, so that one thread ends up doing most of them.
    """
    distances = np.empty(len(queries))
    indices = np.empty(len(queries), dtype=np.int64)
    if len(queries) == 0 or tree.n == 0:
        distances.fill(np.inf)
        indices.fill(tree.n)
        return distances, indices
    if order is None:
        order = spatial_order(queries, order_cell)

    def search(chunk: slice) -> None:
        rows = order[chunk]
        distances[rows], indices[rows] = tree.query(queries[rows], k=1, distance_upper_bound=max_distance, workers=1)

    map_rows(search, len(queries), workers, chunks_per_worker=_QUERY_CHUNKS_PER_WORKER, min_rows=_MIN_QUERY_CHUNK)
    return distances, indices


def nearest_distances(
    queries: np.ndarray, tree: cKDTree, max_distance: float, workers: int = -1, order_cell: float = _ORDER_CELL
) -> np.ndarray:
    """The distances of :func:`nearest_neighbours`: (N,), ``inf`` beyond ``max_distance``."""
    return nearest_neighbours(queries, tree, max_distance, workers, order_cell)[0]
