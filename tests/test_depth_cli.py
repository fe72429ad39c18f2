"""``etmvs depth`` through the real command line: fixture agreement, resume, and bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import assert_one_line_error, run_cli
from etmvs_cli.io.mvsnet import read_cam, read_pfm


@pytest.fixture
def scene(fixtures_dir, tmp_path) -> Path:
    """A writable copy of the dino scene with 4 views, so a test can break it."""
    root = tmp_path / "scene"
    shutil.copytree(fixtures_dir / "scene_dino", root)
    return root


@pytest.fixture(scope="module")
def checkpoint(fixtures_dir) -> Path:
    return fixtures_dir / "model_dino_trained" / "model.ckpt"


def test_missing_scene(tmp_path, checkpoint):
    result = run_cli("depth", tmp_path / "nowhere", "--out", tmp_path / "out", "--weights", checkpoint)
    assert_one_line_error(result, "nowhere", "no such scene")


def test_num_views_zero(scene, tmp_path, checkpoint):
    result = run_cli("depth", scene, "--out", tmp_path / "out", "--weights", checkpoint, "--num-views", "0")
    assert_one_line_error(result, "--num-views")


def test_pair_names_a_missing_view(scene, tmp_path, checkpoint):
    (scene / "images" / "00000005.jpg").unlink()
    result = run_cli("depth", scene, "--out", tmp_path / "out", "--weights", checkpoint)
    assert_one_line_error(result, "pair.txt", "view 5")


def test_malformed_cam_file(scene, tmp_path, checkpoint):
    (scene / "cams" / "00000002_cam.txt").write_text("extrinsic\n1 0 zero 0\n")
    result = run_cli("depth", scene, "--out", tmp_path / "out", "--weights", checkpoint)
    assert_one_line_error(result, "00000002_cam.txt")


def test_unreadable_image(scene, tmp_path, checkpoint):
    (scene / "images" / "00000001.jpg").write_bytes(b"not a jpeg at all")
    result = run_cli("depth", scene, "--out", tmp_path / "out", "--weights", checkpoint, "--views", "0")
    assert_one_line_error(result, "00000001.jpg")
    assert not (tmp_path / "out" / "depth_est" / "00000000.pfm").exists()


def test_not_a_checkpoint(scene, tmp_path):
    bogus = tmp_path / "weights.ckpt"
    bogus.write_text("hello")
    result = run_cli("depth", scene, "--out", tmp_path / "out", "--weights", bogus, "--views", "0")
    assert_one_line_error(result, "weights.ckpt")


def test_view_not_in_pair_file(scene, tmp_path, checkpoint):
    result = run_cli("depth", scene, "--out", tmp_path / "out", "--weights", checkpoint, "--views", "42")
    assert_one_line_error(result, "42")


@pytest.mark.slow
def test_depth_command_matches_the_reference_and_resumes(fixtures_dir, checkpoint, tmp_path):
    """The issue's command on the dino fixture gives the reference's final depth and confidence."""
    out = tmp_path / "out"
    args = ["depth", fixtures_dir / "scene_dino", "--out", out, "--weights", checkpoint,
            "--num-views", "5", "--max-width", "576", "--max-height", "448", "--views", "0"]
    result = run_cli(*args)
    assert result.exit_code == 0, result.output
    io = np.load(fixtures_dir / "model_dino_trained" / "io.npz")
    depth = read_pfm(out / "depth_est" / "00000000.pfm")
    confidence = read_pfm(out / "confidence" / "00000000.pfm")
    expected_depth, expected_conf = io["stage4_depth"], io["stage4_photometric_confidence"]
    assert depth.shape == expected_depth.shape == confidence.shape
    depth_equal = np.abs(depth - expected_depth) <= 1e-4 * np.abs(expected_depth)
    assert depth_equal.mean() >= 0.995
    assert (np.abs(confidence - expected_conf) <= 1e-3).mean() >= 0.995
    cam = read_cam(out / "cams" / "00000000_cam.txt")
    assert np.allclose(cam.intrinsic, io["proj_matrices_stage4"][0, 1, :3, :3], rtol=1e-6)
    for sub in ("images/00000000.jpg", "preview/00000000.png", "pair.txt"):
        assert (out / sub).is_file()
    # A second run finds the view done and leaves its files alone.
    mtime = (out / "depth_est" / "00000000.pfm").stat().st_mtime_ns
    again = run_cli(*args)
    assert again.exit_code == 0 and "already done" in again.output
    assert (out / "depth_est" / "00000000.pfm").stat().st_mtime_ns == mtime
