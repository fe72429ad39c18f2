"""TUM RGB-D fr1/plant as an MVSNet scene with depth: the poses, the undistortion and the
depth convention checked against each other by reprojecting one frame's depth into another."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from etmvs_cli.errors import InputError
from etmvs_cli.io.mvsnet import read_cam, read_pair, write_cam
from etmvs_cli.io.tum_rgbd import quaternion_matrix, read_sequence, write_sequence_scene
from etmvs_cli.scene import Scene

SEQUENCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr1_plant"
needs_sequence = pytest.mark.skipif(not (SEQUENCE / "assoc.txt").is_file(), reason=f"{SEQUENCE} is absent")


def test_quaternion_matrix_is_a_rotation():
    rotation = quaternion_matrix(0.1, -0.4, 0.3, 0.8)
    assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(rotation), 1.0)
    # a quarter turn about z takes x to y
    assert np.allclose(quaternion_matrix(0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)) @ [1, 0, 0], [0, 1, 0])


def agreement(scene_dir: Path, ref: int, src: int) -> tuple[float, int]:
    """Share of ``ref``'s depth pixels that, lifted and projected into ``src``, land on a reading
    of ``src`` within 3 % of their depth there (and how many landed on a reading)."""
    ref_cam, src_cam = (read_cam(scene_dir / "cams" / f"{v:08d}_cam.txt", dtype=np.float64) for v in (ref, src))
    ref_depth = np.load(scene_dir / "depth_gt" / f"{ref:08d}.npy")
    src_depth = np.load(scene_dir / "depth_gt" / f"{src:08d}.npy")
    rows, cols = np.nonzero(ref_depth)
    z = ref_depth[rows, cols].astype(np.float64)
    rays = np.linalg.inv(ref_cam.intrinsic) @ np.stack([cols, rows, np.ones_like(z)])
    world = np.linalg.inv(ref_cam.extrinsic) @ np.vstack([rays * z, np.ones_like(z)])
    seen = src_cam.extrinsic @ world
    u = np.round(src_cam.intrinsic[0, 0] * seen[0] / seen[2] + src_cam.intrinsic[0, 2]).astype(int)
    v = np.round(src_cam.intrinsic[1, 1] * seen[1] / seen[2] + src_cam.intrinsic[1, 2]).astype(int)
    height, width = src_depth.shape
    inside = (seen[2] > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    reading = src_depth[v[inside], u[inside]]
    landed = reading > 0
    close = np.abs(reading[landed] - seen[2][inside][landed]) <= 0.03 * seen[2][inside][landed]
    return float(close.mean()), int(landed.sum())


@needs_sequence
def test_plant_scene_is_consistent(tmp_path):
    scene_dir = write_sequence_scene(SEQUENCE, tmp_path / "plant")
    scene = Scene(scene_dir)
    assert scene.view_ids == list(range(19))
    entries = {entry.ref: entry for entry in read_pair(scene_dir / "pair.txt")}
    assert all(len(entries[view].sources) == 10 for view in scene.view_ids)
    # neighbours in time see most of the same surface: the best source of view 9 is 2-3 frames away
    assert 1 <= abs(entries[9].sources[0] - 9) <= 4
    # the next frame's readings agree with this one's lifted into it (Kinect noise, occlusions
    # and moving borders keep it from 100 %: 0.91-0.94 next door on this sequence)
    share, landed = agreement(scene_dir, 9, 10)
    assert landed > 100_000 and share > 0.85, (share, landed)
    # a wrong convention (the poses used as world-to-camera) breaks that agreement
    wrong = tmp_path / "wrong"
    shutil.copytree(scene_dir, wrong)
    for view in (9, 10):
        path = wrong / "cams" / f"{view:08d}_cam.txt"
        cam = read_cam(path, dtype=np.float64)
        write_cam(path, replace(cam, extrinsic=np.linalg.inv(cam.extrinsic)))
    assert agreement(wrong, 9, 10)[0] < share - 0.3


@needs_sequence
def test_bad_sequences(tmp_path):
    folder = tmp_path / "seq"
    shutil.copytree(SEQUENCE, folder)
    (folder / "groundtruth.txt").write_text("# only a comment\n")
    with pytest.raises(InputError, match="groundtruth.txt: no pose"):
        read_sequence(folder)
    lines = (SEQUENCE / "groundtruth.txt").read_text().splitlines()
    (folder / "groundtruth.txt").write_text("\n".join(lines[5:]) + "\n")  # the first frames lose their pose
    with pytest.raises(InputError, match="assoc.txt: line 1: no ground-truth pose"):
        read_sequence(folder)
    (folder / "groundtruth.txt").unlink()
    with pytest.raises(InputError, match="groundtruth.txt: missing"):
        read_sequence(folder)


@needs_sequence
def test_import_a_tum_sequence(tmp_path):
    """``etmvs import SEQUENCE --workspace WS`` detects the layout and gives a scene whose
    cameras are the converted ones, with the readings kept for etmvs eval-depth."""
    from cli_helpers import run_cli
    from etmvs_cli.poses.known import detect_format

    assert detect_format(SEQUENCE) == "tum"
    workspace = tmp_path / "ws"
    result = run_cli("import", SEQUENCE, "--workspace", workspace)
    assert result.exit_code == 0, result.output
    converted = workspace / "import" / "tum"
    assert len(list((converted / "depth_gt").glob("*.npy"))) == 19
    scene = Scene(workspace / "scene")
    assert scene.view_ids == list(range(19))
    for view in (0, 9, 18):
        ours = read_cam(workspace / "scene" / "cams" / f"{view:08d}_cam.txt", dtype=np.float64)
        expected = read_cam(converted / "cams" / f"{view:08d}_cam.txt", dtype=np.float64)
        np.testing.assert_allclose(ours.extrinsic, expected.extrinsic, atol=1e-6)
        np.testing.assert_allclose(ours.intrinsic, expected.intrinsic, atol=1e-4)
