"""The 0.2 mm thinning of reducePts_haa.m: hand-made clusters and a brute-force oracle."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from etmvs_cli.evaluation.thinning import random_order, thin_points


def line(*xs: float) -> np.ndarray:
    return np.array([[x, 0.0, 0.0] for x in xs])


def sequential_greedy(points: np.ndarray, radius: float, order: np.ndarray) -> np.ndarray:
    """reducePts_haa.m, point by point: a visited point still present is kept and removes the
    points within the radius; a removed point does nothing."""
    tree = cKDTree(points)
    present = np.ones(len(points), dtype=bool)
    for index in order:
        if present[index]:
            candidates = np.array(tree.query_ball_point(points[index], 2 * radius), dtype=np.int64)
            near = np.sqrt(((points[candidates] - points[index]) ** 2).sum(axis=1)) <= radius
            present[candidates[near]] = False
            present[index] = True
    return present


def test_a_removed_point_neither_keeps_nor_removes():
    points = line(0.0, 0.15, 0.30, 0.45)
    # 1 is kept and removes 0 and 2; 2 (removed) does not remove 3, which is 0.30 from 1: kept
    assert thin_points(points, 0.2, np.array([1, 0, 2, 3])).tolist() == [False, True, False, True]
    # 0 kept, removes 1; 2 is 0.30 from 0: kept, removes 3
    assert thin_points(points, 0.2, np.array([0, 1, 2, 3])).tolist() == [True, False, True, False]
    # 3 kept, removes 2; 1 is 0.30 from 3: kept, removes 0
    assert thin_points(points, 0.2, np.array([3, 2, 1, 0])).tolist() == [False, True, False, True]


def test_the_radius_is_inclusive():
    assert thin_points(line(0.0, 0.2), 0.2, np.array([0, 1])).tolist() == [True, False]
    assert thin_points(line(0.0, 0.2000001), 0.2, np.array([1, 0])).tolist() == [True, True]


def test_a_cluster_keeps_its_first_visited_point():
    rng = np.random.default_rng(3)
    cluster = rng.uniform(-0.05, 0.05, size=(50, 3))  # all within 0.2 of each other
    far = np.array([[5.0, 5.0, 5.0]])
    order = rng.permutation(51)
    kept = thin_points(np.vstack([cluster, far]), 0.2, order)
    first_of_cluster = next(i for i in order if i < 50)
    assert np.flatnonzero(kept).tolist() == [first_of_cluster, 50]


def test_duplicate_points_leave_one():
    points = np.repeat(np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.5]]), 4, axis=0)
    assert thin_points(points, 0.2, np.arange(8)).tolist() == [True, False, False, False, True, False, False, False]


@pytest.mark.parametrize("chunk_points, max_pairs", [(10**7, 10**9), (3_000, 10**9), (3_000, 2_000), (10**7, 50_000)])
def test_equals_the_sequential_visit(chunk_points, max_pairs):
    rng = np.random.default_rng(chunk_points + max_pairs)
    # a dense blob (about 60 neighbours a point), a sparse one (about 1) and exact duplicates;
    # the last case lists too many close pairs at once, so the chunks are cut down
    points = np.vstack([
        rng.uniform(0, 2.0, size=(16_000, 3)),
        rng.uniform(3, 10, size=(12_000, 3)),
        np.repeat(rng.uniform(12, 13, size=(200, 3)), 5, axis=0),
    ])
    order = rng.permutation(len(points))
    expected = sequential_greedy(points, 0.2, order)
    assert np.array_equal(thin_points(points, 0.2, order, chunk_points=chunk_points, max_pairs=max_pairs), expected)


def test_result_is_a_maximal_spaced_subset():
    rng = np.random.default_rng(5)
    points = rng.normal(0, 1.0, size=(20_000, 3))
    kept = thin_points(points, 0.2, random_order(len(points), 7), chunk_points=4_000)
    assert len(cKDTree(points[kept]).query_pairs(0.2)) == 0  # no two kept points within 0.2
    distance, _ = cKDTree(points[kept]).query(points[~kept])
    assert distance.max() <= 0.2  # and every removed point had a kept one within 0.2


def test_seed_fixes_the_order():
    assert np.array_equal(random_order(1000, 3), random_order(1000, 3))
    assert np.array_equal(random_order(1000, (0, 4)), random_order(1000, (0, 4)))
    assert not np.array_equal(random_order(1000, 3), random_order(1000, 4))
    assert sorted(random_order(1000, 3).tolist()) == list(range(1000))


def test_empty_and_single():
    assert thin_points(np.zeros((0, 3)), 0.2, np.zeros(0, dtype=np.int64)).shape == (0,)
    assert thin_points(np.zeros((1, 3)), 0.2, np.zeros(1, dtype=np.int64)).tolist() == [True]
