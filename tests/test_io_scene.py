"""MVSNet file formats, the scene loader and the per-stage cameras against the reference input."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from etmvs_cli.errors import InputError
from etmvs_cli.geometry.cameras import depth_range, resized_shape
from etmvs_cli.io.mvsnet import CamFile, PairEntry, read_cam, read_pair, read_pfm, write_cam, write_pair, write_pfm
from etmvs_cli.io.ply import read_ply, write_ply
from etmvs_cli.scene import Scene


def test_pfm_round_trip_keeps_orientation_and_bits(tmp_path):
    depth = np.arange(12, dtype=np.float32).reshape(3, 4) / 7
    write_pfm(tmp_path / "d.pfm", depth)
    assert (tmp_path / "d.pfm").read_bytes().startswith(b"Pf\n4 3\n-1\n")
    back = read_pfm(tmp_path / "d.pfm")
    assert back.dtype == np.float32 and np.array_equal(back, depth)
    # The file stores the bottom row first.
    raw = np.frombuffer((tmp_path / "d.pfm").read_bytes()[len(b"Pf\n4 3\n-1\n"):], "<f4")
    assert np.array_equal(raw[:4], depth[-1])


def test_truncated_pfm_names_the_file(tmp_path):
    write_pfm(tmp_path / "d.pfm", np.ones((8, 8), np.float32))
    data = (tmp_path / "d.pfm").read_bytes()
    (tmp_path / "d.pfm").write_bytes(data[:-10])
    with pytest.raises(InputError, match="d.pfm.*truncated"):
        read_pfm(tmp_path / "d.pfm")


def test_cam_round_trip_and_malformed(tmp_path):
    cam = CamFile(np.eye(4, dtype=np.float32), np.diag([500.0, 400.0, 1.0]).astype(np.float32), 425.0, 2.5, 192, 905.0)
    write_cam(tmp_path / "c.txt", cam)
    back = read_cam(tmp_path / "c.txt")
    assert np.array_equal(back.extrinsic, cam.extrinsic) and np.array_equal(back.intrinsic, cam.intrinsic)
    assert (back.depth_min, back.depth_interval, back.num_depth, back.depth_max) == (425.0, 2.5, 192, 905.0)
    (tmp_path / "bad.txt").write_text("extrinsic\n1 0 0\n")
    with pytest.raises(InputError, match="bad.txt"):
        read_cam(tmp_path / "bad.txt")


def test_pair_round_trip_and_truncated(tmp_path):
    entries = [PairEntry(0, [1, 2], [3.5, 1.25]), PairEntry(1, [0], [3.5]), PairEntry(2, [0], [1.25])]
    write_pair(tmp_path / "pair.txt", entries)
    assert read_pair(tmp_path / "pair.txt") == entries
    (tmp_path / "bad.txt").write_text("3\n0\n2 1 3.5\n")
    with pytest.raises(InputError, match="bad.txt"):
        read_pair(tmp_path / "bad.txt")


def test_ply_round_trip(tmp_path):
    points = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32)
    colors = np.arange(30, dtype=np.uint8).reshape(10, 3)
    write_ply(tmp_path / "c.ply", points, colors, normals=points)
    back = read_ply(tmp_path / "c.ply")
    assert np.array_equal(back["points"], points.astype(np.float64))
    assert np.array_equal(back["colors"], colors) and "normals" in back


@pytest.mark.parametrize(
    ("size", "limits", "expected"),
    [((480, 640), (448, 576), (384, 576)), ((1200, 1600), (864, 1152), (832, 1152)), ((100, 130), (864, 1152), (64, 128))],
)
def test_resized_shape(size, limits, expected):
    assert resized_shape(*size, *limits) == expected


def test_scene_input_equals_the_reference_network_input(fixtures_dir):
    """Images, per-stage projections and depth range of reference view 0 as the reference built them."""
    io = np.load(fixtures_dir / "model_dino_trained" / "io.npz")
    views = Scene(fixtures_dir / "scene_dino").load_views(0, num_views=5, max_width=576, max_height=448)
    assert views.view_ids == [0, 15, 1, 14, 2]
    assert np.array_equal(views.images, io["imgs"])
    for stage in range(4):
        assert np.array_equal(views.proj_matrices[stage], io[f"proj_matrices_stage{stage + 1}"])
    assert np.float32(views.depth_min) == io["depth_values"][0]
    assert np.float32(views.depth_max) == io["depth_values"][-1]
    assert depth_range(views.cam) == (views.depth_min, views.depth_max)


def test_scene_errors_name_the_file(fixtures_dir, tmp_path):
    with pytest.raises(InputError, match="no such scene"):
        Scene(tmp_path / "nowhere")
    scene = tmp_path / "scene"
    shutil.copytree(fixtures_dir / "scene_dino", scene)
    (scene / "cams" / "00000003_cam.txt").unlink()
    with pytest.raises(InputError, match="pair.txt.*view 3"):
        Scene(scene)
