"""Thinning a point cloud to a minimum spacing, exactly as DTU's ``reducePts_haa.m`` does.

The points are visited in a random order; a visited point that is still in the cloud is kept
and removes every other point within ``radius`` (distance <= radius); a point already removed
neither keeps nor removes. The result is the greedy independent set in that order: a point is
kept if and only if no point kept before it lies within ``radius``.

Computed without a Python loop over points: the visiting order is cut into chunks. A chunk's
points near a point kept in an earlier chunk are removed with one nearest-neighbour query
against the points kept so far; the rest are decided together, in a few vectorised rounds over
the chunk's close pairs (a point is kept once every earlier-visited neighbour is removed, and
removed once one of them is kept), which gives the sequential result exactly.
"""

from __future__ import annotations

import numpy as np

from etmvs_cli.evaluation.neighbours import build_tree, spatial_order

_UNDECIDED, _KEPT, _REMOVED = 0, 1, 2
#: Points per chunk of the visiting order, and the fewest a dense chunk is cut down to.
_CHUNK_POINTS = 1_500_000
_MIN_CHUNK_POINTS = 10_000
#: Close pairs one chunk may hold (16 bytes each, twice while scipy returns them).
_MAX_PAIRS = 8_000_000
#: Points sampled to estimate a chunk's number of close pairs before listing them.
_DENSITY_SAMPLE = 2_000


def random_order(num_points: int, seed: int | tuple[int, ...]) -> np.ndarray:
    """The visiting order (num_points,): a random permutation drawn from ``seed`` (an int or a
    tuple of ints, as :func:`numpy.random.default_rng` takes it)."""
    return np.random.default_rng(seed).permutation(num_points)


def thin_points(
    points: np.ndarray,
    radius: float,
    order: np.ndarray,
    workers: int = -1,
    chunk_points: int = _CHUNK_POINTS,
    max_pairs: int = _MAX_PAIRS,
) -> np.ndarray:
    """Keep mask (N,) of ``points`` (N, 3) thinned to ``radius``, visiting them in ``order`` (N,).

    ``order`` is a permutation of ``range(N)``: ``order[0]`` is visited first. Two points are
    within the radius when ``sqrt(dx*dx + dy*dy + dz*dz) <= radius`` in float64. The result does
    not depend on ``chunk_points`` or ``max_pairs``, which only bound the time and memory.
    """
    points = np.asarray(points, dtype=np.float64)
    num = len(points)
    if len(order) != num:
        raise ValueError(f"order has {len(order)} entries for {num} points")
    rank = np.empty(num, dtype=np.int64)
    rank[order] = np.arange(num)
    # Work in spatial order (fast KD-tree queries); ``rank`` says when each point is visited.
    spatial = spatial_order(points)
    points, rank = points[spatial], rank[spatial]
    search = radius * (1.0 + 1e-9)  # candidates from the tree; the exact test follows
    kept = np.zeros(num, dtype=bool)
    kept_tree = None
    start, chunk = 0, chunk_points
    while start < num:
        stop = min(num, start + chunk)
        members = np.flatnonzero((rank >= start) & (rank < stop))
        if kept_tree is not None:
            members = members[~_near_kept(points[members], kept_tree, radius, search, workers)]
        tree = build_tree(points[members])
        while stop - start > _MIN_CHUNK_POINTS:
            expected = _expected_pairs(tree, points[members], search)
            if expected <= max_pairs:
                break
            stop = start + max(_MIN_CHUNK_POINTS, int((stop - start) * np.sqrt(max_pairs / expected) / 2))
            members = members[rank[members] < stop]
            tree = build_tree(points[members])
        pairs = tree.query_pairs(search, output_type="ndarray")
        first, second = pairs[:, 0], pairs[:, 1]
        close = _pair_distances(points, members[first], points, members[second]) <= radius
        first, second = first[close], second[close]
        second_later = rank[members[first]] < rank[members[second]]
        earlier = np.where(second_later, first, second)
        later = np.where(second_later, second, first)
        kept[members[_greedy_keep(len(members), earlier, later)]] = True
        if stop < num:
            kept_tree = build_tree(points[kept])
        chunk = min(chunk_points, 2 * (stop - start))
        start = stop
    mask = np.zeros(num, dtype=bool)
    mask[spatial[kept]] = True
    return mask


def _pair_distances(a: np.ndarray, a_index: np.ndarray, b: np.ndarray, b_index: np.ndarray) -> np.ndarray:
    """Distances (M,) between ``a[a_index]`` and ``b[b_index]`` (points (N, 3), indices (M,)),
    ``sqrt((dx*dx + dy*dy) + dz*dz)``, one axis at a time to keep the temporaries small."""
    total = np.zeros(len(a_index))
    for axis in range(3):
        diff = a[a_index, axis] - b[b_index, axis]
        total += diff * diff
    return np.sqrt(total)


def _near_kept(queries: np.ndarray, kept_tree, radius: float, search: float, workers: int) -> np.ndarray:
    """Mask (M,): is a kept point within ``radius`` of each query? Kept points are > radius
    apart, so the nearest one decides."""
    _, index = kept_tree.query(queries, k=1, distance_upper_bound=search, workers=workers)
    found = index < kept_tree.n
    near = np.zeros(len(queries), dtype=bool)
    near[found] = _pair_distances(queries, np.flatnonzero(found), kept_tree.data, index[found]) <= radius
    return near


def _expected_pairs(tree, points: np.ndarray, search: float) -> float:
    """Estimated number of close pairs among ``points`` (the tree's points), from a sample."""
    if len(points) <= _DENSITY_SAMPLE:
        return 0.0  # small enough to list whatever it holds
    sample = np.random.default_rng(0).choice(len(points), _DENSITY_SAMPLE, replace=False)
    neighbours = tree.query_ball_point(points[sample], search, return_length=True)
    return len(points) * (float(np.mean(neighbours)) - 1.0) / 2.0


def _greedy_keep(num: int, earlier: np.ndarray, later: np.ndarray) -> np.ndarray:
    """Keep mask (num,) of the greedy visit, given the close pairs as (earlier, later) node ids.

    Equal to visiting the nodes one by one: a node is kept iff no kept node visited before it
    is close. Each round keeps the nodes whose earlier neighbours are all removed and removes
    the nodes that have a kept earlier neighbour; random orders need only a few rounds.
    """
    state = np.full(num, _KEPT, dtype=np.int8)
    state[later] = _UNDECIDED
    pending = np.flatnonzero(state == _UNDECIDED)
    while len(pending):
        state[later[state[earlier] == _KEPT]] = _REMOVED
        live = (state[later] == _UNDECIDED) & (state[earlier] == _UNDECIDED)
        earlier, later = earlier[live], later[live]
        pending = pending[state[pending] == _UNDECIDED]
        blocked = np.zeros(num, dtype=bool)
        blocked[later] = True
        state[pending[~blocked[pending]]] = _KEPT
    return state == _KEPT
