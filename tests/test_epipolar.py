"""Epipolar pair search and relative pose against the reference fixtures and hand-worked cases."""

from __future__ import annotations

import numpy as np
import pytest

from etmvs_cli import search_epipolar_pairs
from etmvs_cli.geometry.epipolar import relative_pose
from etmvs_cli.io.mvsnet import read_cam


@pytest.fixture(scope="module")
def epipolar_cases(fixtures_dir):
    return dict(np.load(fixtures_dir / "epipolar_dino.npz"))


def _case(cases, i):
    height, width = (int(v) for v in cases[f"c{i}_hw"])
    return cases[f"c{i}_rot"], cases[f"c{i}_trans"], height, width


def test_all_fixture_cases_match_exactly(epipolar_cases):
    n_cases = int(epipolar_cases["n_cases"])
    assert n_cases == 163
    mismatched = []
    for i in range(n_cases):
        rot, trans, height, width = _case(epipolar_cases, i)
        ref_labels, src_labels = search_epipolar_pairs(rot, trans, height, width)
        assert ref_labels.dtype == np.int32 and src_labels.dtype == np.int32
        assert ref_labels.shape == src_labels.shape == (height, width)
        if not (
            np.array_equal(ref_labels, epipolar_cases[f"c{i}_ref_flag"])
            and np.array_equal(src_labels, epipolar_cases[f"c{i}_src_flag"])
        ):
            mismatched.append(i)
    assert mismatched == []


def test_float32_and_list_inputs_are_cast_to_float64(epipolar_cases):
    rot, trans, height, width = _case(epipolar_cases, 2)
    rot32, trans32 = rot.astype(np.float32), trans.astype(np.float32)
    expected = search_epipolar_pairs(rot32.astype(np.float64), trans32.astype(np.float64), height, width)
    for got in (
        search_epipolar_pairs(rot32, trans32, height, width),
        search_epipolar_pairs(rot32.tolist(), trans32.tolist(), height, width),
    ):
        np.testing.assert_array_equal(got[0], expected[0])
        np.testing.assert_array_equal(got[1], expected[1])


def test_pure_x_translation_collapses_to_one_line():
    # t = (1, 0, 0), R = I: the numerator of k is a1*0 - 1*0 = 0, so k = 0 for every pixel, and
    # b = 0/(0 + 1e-10) - 0 * 1/(0 + 1e-10) = 0 (the epipole is at infinity, the rule's intercept
    # degenerates): one line y = 0 holds every reference pixel, and covers only source row 0.
    ref_labels, src_labels = search_epipolar_pairs(np.eye(3), [1.0, 0.0, 0.0], 4, 5)
    np.testing.assert_array_equal(ref_labels, np.ones((4, 5), np.int32))
    expected_src = np.zeros((4, 5), np.int32)
    expected_src[0] = 1
    np.testing.assert_array_equal(src_labels, expected_src)


def test_lines_through_origin_hand_worked():
    # t = (0, 0, 1), a = R (x, y, 1) = (1, y + 0.5, 1): k = (y + 0.5) / (1 + 1e-10), just below
    # y + 0.5, so floor quantisation gives k = y + 0.4 (max |k| = 3.5 < 5, no switch) and b = 0.
    # Reference row y is line y + 1. Source: column 0 lies on every line at y = 0 only (the last,
    # label 4, wins); at x = 1 line L passes y = L - 0.6, covering rows L - 1 and L, so row y gets
    # max(y, y + 1); at x = 2 it passes 2L - 1.2: line 1 covers rows 0, 1 and line 2 rows 2, 3.
    rot = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    ref_labels, src_labels = search_epipolar_pairs(rot, [0.0, 0.0, 1.0], 4, 3)
    np.testing.assert_array_equal(ref_labels, np.repeat(np.arange(1, 5)[:, None], 3, axis=1))
    expected_src = np.array([[4, 1, 1], [0, 2, 1], [0, 3, 2], [0, 4, 2]], np.int32)
    np.testing.assert_array_equal(src_labels, expected_src)


def test_steep_lines_switch_to_x_of_y_form():
    # a = (x + 0.15, 1, 1), t = (0, 0, 1): k = 1 / (x + 0.15 + 1e-10) reaches 6.67 >= 5 at x = 0,
    # so the pair uses x = k' y + b' with k' = 1 / (k + 1e-10), just below x + 0.15, quantised to
    # x + 0.1, and b' = 0. The transpose of the previous case: reference column x is line x + 1;
    # in row 1 line L passes x = L - 0.9 (columns L - 1 and L), in row 2 x = 2L - 1.8.
    rot = np.array([[1.0, 0.0, 0.15], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    ref_labels, src_labels = search_epipolar_pairs(rot, [0.0, 0.0, 1.0], 3, 4)
    np.testing.assert_array_equal(ref_labels, np.repeat(np.arange(1, 5)[None, :], 3, axis=0))
    expected_src = np.array([[4, 0, 0, 0], [1, 2, 3, 4], [1, 1, 2, 2]], np.int32)
    np.testing.assert_array_equal(src_labels, expected_src)


@pytest.mark.parametrize("width, capped", [(500, False), (501, True)])
def test_more_than_500_distinct_intercepts_give_no_lines(width, capped):
    # One row, a = (1, 4x/W, 0), t = (1e4, 0, 1): k = 4x/W / (1 + 1e-10) < 4 and b = -1e4 k, so
    # neighbouring pixels' intercepts are 8e4/W > 10 apart: W distinct quantised intercepts.
    rot = np.array([[0.0, 0.0, 1.0], [4.0 / width, 0.0, 0.0], [0.0, 0.0, 0.0]])
    ref_labels, src_labels = search_epipolar_pairs(rot, [1e4, 0.0, 1.0], 1, width)
    if capped:
        assert not ref_labels.any() and not src_labels.any()
    else:
        assert sorted(ref_labels.ravel().tolist()) == list(range(1, width + 1))


def test_empty_grid():
    ref_labels, src_labels = search_epipolar_pairs(np.eye(3), [0.0, 0.0, 1.0], 0, 7)
    assert ref_labels.shape == src_labels.shape == (0, 7)
    assert ref_labels.dtype == np.int32


def test_model_fixture_flags_reproduced_from_its_cameras(fixtures_dir):
    io = np.load(fixtures_dir / "model_dino_trained" / "io.npz")
    projections = io["proj_matrices_stage1"]  # (V, 2, 4, 4), reference first
    flags = io["flag"]  # (V - 1, 2, h, w)
    height, width = flags.shape[2:]
    for source in range(1, projections.shape[0]):
        rot, trans = relative_pose(projections[0], projections[source])
        assert rot.dtype == np.float64 and rot.shape == (3, 3) and trans.shape == (3,)
        ref_labels, src_labels = search_epipolar_pairs(rot, trans, height, width)
        np.testing.assert_array_equal(ref_labels, flags[source - 1, 0])
        np.testing.assert_array_equal(src_labels, flags[source - 1, 1])


def _stage1_camera(cam, image_width, image_height, width, height):
    """(2, 4, 4) stage-1 camera of a view resized from image size to (width, height), float32."""
    intrinsic = cam.intrinsic.copy()
    intrinsic[0, :] *= width / image_width
    intrinsic[1, :] *= height / image_height
    intrinsic[:2, :] = intrinsic[:2, :] / 8
    camera = np.zeros((2, 4, 4), np.float32)
    camera[0] = cam.extrinsic
    camera[1, :3, :3] = intrinsic
    return camera


def test_relative_pose_reproduces_the_fixture_poses(fixtures_dir, epipolar_cases):
    """The real-pair cases at 108 x 144 are dino views resized to 1152 x 864; every one of them
    must be the relative pose of some ordered view pair of the scene, to float64 round-off.

    Bit for bit where the BLAS rounds as the reference's machine did (an AVX-512 build of
    OpenBLAS gives every one of the 48; others round the 4 x 4 inverse differently in the last
    bit). Forming P in float64 instead of float32 is off by far more than round-off for every
    pair, so the test tells the reference's precision from the other one on any machine."""
    cams_dir = fixtures_dir / "scene_dino" / "cams"
    cams = [read_cam(path) for path in sorted(cams_dir.glob("*_cam.txt"))]
    cameras = [_stage1_camera(cam, 640, 480, 1152, 864) for cam in cams]
    pairs = [(ref, src) for ref in range(len(cameras)) for src in range(len(cameras)) if ref != src]
    poses = np.stack([np.concatenate([m.ravel() for m in relative_pose(cameras[ref], cameras[src])])
                      for ref, src in pairs])
    real_cases = [i for i in range(144) if tuple(epipolar_cases[f"c{i}_hw"]) == (108, 144)]
    assert len(real_cases) == 48
    for i in real_cases:
        wanted = np.concatenate([epipolar_cases[f"c{i}_rot"].ravel(), epipolar_cases[f"c{i}_trans"]])
        error = np.abs(poses - wanted).max(axis=1) / np.abs(wanted).max()
        closest = int(error.argmin())
        assert error[closest] < 1e-14, (i, error[closest])
        ref, src = pairs[closest]
        p_ref, p_src = np.eye(4), np.eye(4)
        for full, camera in ((p_ref, cameras[ref]), (p_src, cameras[src])):
            camera = camera.astype(np.float64)
            full[:3, :4] = camera[1, :3, :3] @ camera[0, :3, :4]
        relative = p_src @ np.linalg.inv(p_ref)
        float64_pose = np.concatenate([relative[:3, :3].ravel(), relative[:3, 3]])
        assert np.abs(float64_pose - wanted).max() / np.abs(wanted).max() > 1e-11
