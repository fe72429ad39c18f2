"""View selection, depth ranges and pose alignment on hand-made geometry with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from etmvs_cli.geometry.alignment import Similarity, pose_errors, similarity_from_poses, umeyama
from etmvs_cli.geometry.view_selection import (
    angle_weight,
    depth_range_from_box,
    depth_range_from_depths,
    frustum_samples,
    pair_scores,
    select_sources,
)


def gaussian(theta: float) -> float:
    """MVSNet's weight, written out from the paper: theta0 5, sigma 1 below, 10 above."""
    sigma = 1.0 if theta <= 5.0 else 10.0
    return math.exp(-((theta - 5.0) ** 2) / (2 * sigma**2))


def ring_centers(angles_deg: list[float], radius: float = 2.0) -> np.ndarray:
    """Camera centres on a circle around the origin in the x-z plane."""
    a = np.radians(angles_deg)
    return np.stack([radius * np.sin(a), np.zeros_like(a), radius * np.cos(a)], axis=1)


def rotation_about_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def test_angle_weight_is_the_piecewise_gaussian():
    for theta in (0.0, 2.0, 4.0, 5.0, 6.0, 15.0, 40.0):
        assert angle_weight(np.array([theta]))[0] == pytest.approx(gaussian(theta), rel=1e-12)
    assert angle_weight(np.array([5.0]))[0] == 1.0
    # the asymmetry: 2 degrees short of 5 costs far more than 2 degrees beyond
    assert angle_weight(np.array([3.0]))[0] < 0.2 < 0.97 < angle_weight(np.array([7.0]))[0]


def test_pair_scores_sum_the_weights_of_shared_points():
    # One point at the origin seen by all four cameras: the angle between cameras i and j at
    # that point is the difference of their angles on the ring.
    angles = [0.0, 5.0, 15.0, 3.0]
    centers = ring_centers(angles)
    points = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    # the second point (also at the origin) is seen by views 0 and 2 only
    observations = [np.array([0, 1]), np.array([0]), np.array([0, 1]), np.array([0])]
    scores = pair_scores(centers, points, observations)
    expected = np.zeros((4, 4))
    for i in range(4):
        for j in range(4):
            if i != j:
                expected[i, j] = gaussian(abs(angles[i] - angles[j]))
    expected[0, 2] += gaussian(15.0)
    expected[2, 0] += gaussian(15.0)
    np.testing.assert_allclose(scores, expected, rtol=1e-9, atol=1e-12)
    assert np.allclose(scores, scores.T)


def test_select_sources_ranks_by_score_and_keeps_the_best():
    angles = [0.0, 5.0, 15.0, 3.0]
    centers = ring_centers(angles)
    scores = pair_scores(centers, np.zeros((1, 3)), [np.array([0])] * 4)
    entries = select_sources(scores, num_sources=2)
    # view 0 sees the others at 5, 15, 3 deg (weights 1.0, 0.61, 0.14); view 1 at 5, 10, 2;
    # view 2 at 15, 10, 12; view 3 at 3, 2, 12
    assert [e.sources for e in entries] == [[1, 2], [0, 2], [1, 3], [2, 0]]
    assert entries[0].scores == pytest.approx([gaussian(5.0), gaussian(15.0)])


def test_a_view_sharing_nothing_gets_no_source():
    centers = ring_centers([0.0, 10.0, 20.0])
    scores = pair_scores(centers, np.zeros((2, 3)), [np.array([0]), np.array([0]), np.array([1])])
    entries = select_sources(scores, num_sources=10)
    assert entries[2].sources == []
    assert entries[0].sources == [1]


def test_depth_range_from_depths_known_values():
    depths = np.linspace(1.0, 2.0, 101)
    lo, hi = 1.01, 1.99  # numpy's linear percentiles of this grid
    d_min, d_max = depth_range_from_depths(depths, percentiles=(1, 99), margin=0.5)
    assert d_min == pytest.approx(lo - 0.5 * (hi - lo))
    assert d_max == pytest.approx(hi + 0.5 * (hi - lo))
    # a flat scene still gets a range of 10% of its depth, and the near end never below half
    d_min, d_max = depth_range_from_depths(np.full(50, 4.0))
    assert (d_min, d_max) == pytest.approx((3.8, 4.2))
    d_min, _ = depth_range_from_depths(np.array([1.0, 1.0, 10.0, 10.0]), percentiles=(0, 100))
    assert d_min == pytest.approx(0.5)
    with pytest.raises(ValueError):
        depth_range_from_depths(np.array([-1.0, 0.0]))


def test_depth_range_from_box_is_the_corner_depths():
    extrinsic = np.eye(4)
    extrinsic[2, 3] = 5.0  # camera 5 units in front of the box, looking along +z
    d_min, d_max = depth_range_from_box(extrinsic, [-1, -1, -1], [1, 1, 1])
    assert (d_min, d_max) == pytest.approx((4.0, 6.0))
    behind = np.eye(4)
    behind[2, 3] = -5.0
    with pytest.raises(ValueError):
        depth_range_from_box(behind, [-1, -1, -1], [1, 1, 1])


def test_frustum_samples_score_overlapping_views_only():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])

    def camera(angle_deg: float, facing_away: bool = False) -> np.ndarray:
        # centre on the ring at radius 4, looking at the origin (or away from it)
        rot = rotation_about_y(-angle_deg + (180.0 if facing_away else 0.0)) @ rotation_about_y(180.0)
        center = ring_centers([angle_deg], radius=4.0)[0]
        extrinsic = np.eye(4)
        extrinsic[:3, :3] = rot
        extrinsic[:3, 3] = -rot @ center
        return extrinsic

    extrinsics = np.stack([camera(0.0), camera(10.0), camera(20.0, facing_away=True)])
    # sanity of the hand-made cameras: the origin is in front of the first two
    for e in extrinsics[:2]:
        assert (e[:3, :3] @ np.zeros(3) + e[:3, 3])[2] == pytest.approx(4.0)
    sizes = np.array([[100, 100]] * 3)
    ranges = np.array([[3.0, 5.0]] * 3)
    points, observations = frustum_samples(np.stack([K] * 3), extrinsics, sizes, ranges)
    scores = pair_scores(ring_centers([0.0, 10.0, 20.0], radius=4.0), points, observations)
    assert scores[0, 1] > 0
    assert scores[0, 2] == 0 and scores[1, 2] == 0


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(20, 3))
    truth = Similarity(2.5, random_rotation(rng), np.array([1.0, -2.0, 0.5]))
    found = umeyama(source, truth.apply(source))
    assert found.scale == pytest.approx(2.5)
    np.testing.assert_allclose(found.rotation, truth.rotation, atol=1e-10)
    np.testing.assert_allclose(found.translation, truth.translation, atol=1e-10)


def test_pose_errors_after_alignment():
    rng = np.random.default_rng(1)
    rotations = np.stack([random_rotation(rng) for _ in range(6)])
    translations = rng.normal(size=(6, 3))
    sim = Similarity(0.3, random_rotation(rng), np.array([3.0, 1.0, -1.0]))
    est = [sim.transform_pose(r, t) for r, t in zip(rotations, translations)]
    est_r, est_t = np.stack([r for r, _ in est]), np.stack([t for _, t in est])
    errors = pose_errors([f"v{i}" for i in range(6)], est_r, est_t, rotations, translations)
    assert errors.rotation_deg.max() < 1e-6
    assert errors.center_error.max() < 1e-9
    # turn one estimated camera by 2 degrees about its own optical axis, keeping its centre:
    # only that camera's rotation error moves
    a = math.radians(2.0)
    roll = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    centre = -est_r[2].T @ est_t[2]
    est_r[2] = roll @ est_r[2]
    est_t[2] = -est_r[2] @ centre
    errors = pose_errors([f"v{i}" for i in range(6)], est_r, est_t, rotations, translations)
    assert errors.rotation_deg[2] == pytest.approx(2.0, abs=1e-6)
    assert np.delete(errors.rotation_deg, 2).max() < 1e-6
    assert errors.center_error.max() < 1e-9


def test_similarity_from_two_shared_cameras_and_from_one_with_a_scale():
    rng = np.random.default_rng(2)
    rotations = np.stack([random_rotation(rng) for _ in range(2)])
    centers = rng.normal(size=(2, 3))
    truth = Similarity(1.7, random_rotation(rng), np.array([0.2, 0.3, -4.0]))
    moved_rot = rotations @ truth.rotation.T
    found = similarity_from_poses(rotations, centers, moved_rot, truth.apply(centers))
    assert found.scale == pytest.approx(1.7)
    np.testing.assert_allclose(found.rotation, truth.rotation, atol=1e-10)
    one = similarity_from_poses(rotations[:1], centers[:1], moved_rot[:1], truth.apply(centers[:1]), scale=1.7)
    np.testing.assert_allclose(one.apply(centers), truth.apply(centers), atol=1e-9)
    with pytest.raises(ValueError):
        similarity_from_poses(rotations[:1], centers[:1], moved_rot[:1], truth.apply(centers[:1]))
