"""Row-chunked work on threads (etmvs_cli.evaluation.rows) gives bit for bit the serial results."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from tnt_scene import similarity

from etmvs_cli.evaluation.neighbours import (
    build_tree,
    nearest_neighbours,
    spatial_order,
)
from etmvs_cli.evaluation.rows import MAX_CHUNK_ROWS, row_slices, select_rows, take_rows
from etmvs_cli.evaluation.tnt import transform_points
from etmvs_cli.evaluation.tnt_data import CropVolume

ROWS = 5 * MAX_CHUNK_ROWS + 123  # several chunks per thread, the last one short


@pytest.mark.parametrize("rows", [0, 1, 8191, 8192 * 3 + 5, ROWS])
@pytest.mark.parametrize("workers", [1, 2, 3])
def test_row_slices_cover_the_rows_in_bounded_chunks(rows, workers):
    slices = row_slices(rows, workers, chunks_per_worker=4, min_rows=1000)
    starts = [s.start for s in slices]
    assert starts == [0] * bool(rows) + [s.stop for s in slices[:-1]]
    assert (slices[-1].stop if slices else 0) == rows
    assert all(0 < s.stop - s.start <= MAX_CHUNK_ROWS for s in slices)
    if rows >= 4 * workers * 1000:
        assert len(slices) >= 4 * workers


def test_chunked_transform_is_open3ds():
    import open3d as o3d

    points = np.random.default_rng(0).normal(size=(ROWS, 3)) * 10
    matrix = similarity(2.5, [-0.4, 0.1, 0.9], [-3.0, 0.5, 1.0])
    expected = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).transform(matrix).points)
    for workers in (1, 2):
        np.testing.assert_array_equal(transform_points(points, matrix, workers), expected)


def test_chunked_gather_and_crop_are_numpys():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.5, 1.5, (ROWS, 3))
    rows = rng.integers(0, ROWS, ROWS // 2)
    volume = CropVolume(2, -0.2, 0.3, np.array([[0, 0], [1, 0], [1.3, 0.5], [1, 1], [0.5, 0.6], [0, 1]], float))
    for workers in (1, 2):
        np.testing.assert_array_equal(take_rows(points, rows, workers), points[rows])
        np.testing.assert_array_equal(select_rows(points, volume.contains, workers), points[volume.contains(points)])


def test_chunked_queries_are_scipys_with_a_stale_order():
    """Queries far from every target bunched at one end (as spatial order puts outliers), some beyond
    the bound; the order made before the queries moved still gives scipy's own answers."""
    rng = np.random.default_rng(2)
    targets = rng.uniform(0, 1, (50_000, 3))
    queries = np.concatenate([rng.uniform(0, 1, (ROWS - 2_000, 3)), rng.uniform(3, 5, (2_000, 3))])
    stale = spatial_order(queries, 0.05)
    queries = transform_points(queries, similarity(1.01, [0.02, -0.01, 0.03], [0.01, 0.0, -0.02]))
    tree = build_tree(targets, leafsize=32)
    expected = cKDTree(targets).query(queries, k=1, distance_upper_bound=4.5)
    assert 0 < np.isinf(expected[0]).sum() < 2_000
    for order in (None, stale):
        distances, indices = nearest_neighbours(queries, tree, 4.5, workers=2, order_cell=0.05, order=order)
        np.testing.assert_array_equal(distances, expected[0])
        np.testing.assert_array_equal(indices, expected[1])
