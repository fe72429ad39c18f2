"""Middlebury 2005 stereo pairs as MVSNet scenes with depth: the cameras and depths must
reproduce the data set's disparities, checked on the real Art pair."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from conftest import SHARED
from etmvs_cli.errors import InputError
from etmvs_cli.io.middlebury_stereo import write_pair_scene
from etmvs_cli.io.mvsnet import read_cam, read_pair
from etmvs_cli.scene import Scene

PAIRS = SHARED / "data" / "middlebury2005"


@pytest.fixture(scope="module")
def art_scene(tmp_path_factory):
    if not (PAIRS / "Art").is_dir():
        pytest.skip("../shared/data/middlebury2005 is absent")
    return write_pair_scene(PAIRS / "Art", tmp_path_factory.mktemp("pairs") / "Art")


def test_the_scene_reproduces_the_ground_truth_disparity(art_scene):
    ref, src = (read_cam(art_scene / "cams" / f"{v:08d}_cam.txt") for v in (0, 1))
    depth = np.load(art_scene / "depth_gt" / "00000000.npy")
    stored = cv2.imread(str(PAIRS / "Art" / "disp1.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
    rows, cols = np.nonzero(depth > 0)
    assert len(rows) > 0.99 * depth.size
    z = depth[rows, cols].astype(np.float64)
    k_ref, k_src = ref.intrinsic.astype(np.float64), src.intrinsic.astype(np.float64)
    points = np.stack([(cols - k_ref[0, 2]) * z / k_ref[0, 0], (rows - k_ref[1, 2]) * z / k_ref[1, 1], z], axis=1)
    rotation, translation = src.extrinsic[:3, :3].astype(np.float64), src.extrinsic[:3, 3].astype(np.float64)
    in_source = points @ rotation.T + translation
    x_src = k_src[0, 0] * in_source[:, 0] / in_source[:, 2] + k_src[0, 2]
    y_src = k_src[1, 1] * in_source[:, 1] / in_source[:, 2] + k_src[1, 2]
    # view 1's pixel x is seen in view 5 at x - value / 3, on the same row
    np.testing.assert_allclose(x_src, cols - stored[rows, cols] / 3, atol=1e-3)
    np.testing.assert_allclose(y_src, rows, atol=1e-3)
    # and the photos agree there: warping view 5 by it leaves a fraction of the unwarped error
    view1, view5 = (cv2.imread(str(art_scene / "images" / f"{v:08d}.png")).astype(np.float32) for v in (0, 1))
    grid_x, grid_y = np.meshgrid(np.arange(depth.shape[1], dtype=np.float32), np.arange(depth.shape[0], dtype=np.float32))
    map_x = grid_x.copy()
    map_x[rows, cols] = x_src.astype(np.float32)
    warped = cv2.remap(view5, map_x, grid_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    error = np.abs(warped - view1).mean(axis=2)[rows, cols].mean()
    unwarped = np.abs(view5 - view1).mean(axis=2)[rows, cols].mean()
    assert error < 0.35 * unwarped


def test_view_5_depth_lands_where_its_disparity_says(art_scene):
    ref, src = (read_cam(art_scene / "cams" / f"{v:08d}_cam.txt") for v in (1, 0))
    depth = np.load(art_scene / "depth_gt" / "00000001.npy")
    stored = cv2.imread(str(PAIRS / "Art" / "disp5.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
    rows, cols = np.nonzero(depth > 0)
    z = depth[rows, cols].astype(np.float64)
    k_ref, k_src = ref.intrinsic.astype(np.float64), src.intrinsic.astype(np.float64)
    camera = np.stack([(cols - k_ref[0, 2]) * z / k_ref[0, 0], (rows - k_ref[1, 2]) * z / k_ref[1, 1], z], axis=1)
    world = (camera - ref.extrinsic[:3, 3].astype(np.float64)) @ ref.extrinsic[:3, :3].astype(np.float64)
    in_view1 = world @ src.extrinsic[:3, :3].astype(np.float64).T + src.extrinsic[:3, 3].astype(np.float64)
    x_view1 = k_src[0, 0] * in_view1[:, 0] / in_view1[:, 2] + k_src[0, 2]
    np.testing.assert_allclose(x_view1, cols + stored[rows, cols] / 3, atol=1e-3)


def test_the_scene_trains_as_an_mvsnet_scene_with_depth(art_scene):
    from etmvs_cli.training.datasets.core import MVSTrainingDataset, SampleOptions
    from etmvs_cli.training.datasets.mvsnet import MVSNetLayout

    dataset = MVSTrainingDataset(MVSNetLayout(art_scene.parent), SampleOptions(num_views=2, height=320, width=448,
                                                                               robust=False, colour_jitter=0.0))
    assert len(dataset) == 2
    sample = dataset[1]
    assert float((sample["mask"][-1] > 0.5).float().mean()) > 0.9


def test_the_scene_is_a_two_view_mvsnet_scene_around_its_depths(art_scene):
    scene = Scene(art_scene)
    assert scene.view_ids == [0, 1] and [e.sources for e in read_pair(art_scene / "pair.txt")] == [[1], [0]]
    depth = np.load(art_scene / "depth_gt" / "00000000.npy")
    known = depth[depth > 0]
    cam = read_cam(art_scene / "cams" / "00000000_cam.txt")
    assert cam.depth_min < np.percentile(known, 1) and cam.depth_max > np.percentile(known, 99)
    assert 1000 < known.mean() < 3000  # millimetres: the rig's 160 mm baseline and 3740 px focal


def test_a_broken_pair_folder_names_its_file(tmp_path):
    if not (PAIRS / "Art").is_dir():
        pytest.skip("../shared/data/middlebury2005 is absent")
    broken = tmp_path / "Art"
    shutil.copytree(PAIRS / "Art", broken)
    (broken / "dmin.txt").write_text("not a number\n")
    with pytest.raises(InputError, match="dmin.txt"):
        write_pair_scene(broken, tmp_path / "out")
    (broken / "disp1.png").unlink()
    with pytest.raises(InputError, match="disp1.png"):
        write_pair_scene(broken, tmp_path / "out2")
