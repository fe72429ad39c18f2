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


def _run_entry_point(code: str, tmp_path: Path):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300)


def test_entry_point_runs_exit_handlers_and_writes_whole_files(fixtures_dir, checkpoint, tmp_path):
    """``etmvs`` as installed (``etmvs_cli.cli:main``), which leaves without the interpreter's
    teardown after a successful command: the exit handlers still run, the streams are flushed,
    the status is 0, and the outputs are whole (same depth map as the in-process command)."""
    out = tmp_path / "out"
    marker = tmp_path / "exit_handler_ran"
    code = (
        "import atexit, pathlib, sys\n"
        f"atexit.register(lambda: pathlib.Path({str(marker)!r}).write_text('yes'))\n"
        f"sys.argv = ['etmvs', 'depth', {str(fixtures_dir / 'scene_dino')!r}, '--out', {str(out)!r}, "
        f"'--weights', {str(checkpoint)!r}, '--num-views', '3', '--max-width', '320', '--max-height', '256', "
        "'--views', '0']\n"
        "from etmvs_cli.cli import main\n"
        "main()\n"
        "print('not reached: main() ends the process')\n")
    result = _run_entry_point(code, tmp_path)
    assert result.returncode == 0, result.stderr
    assert marker.read_text() == "yes"
    assert "1 view(s) written" in result.stderr and "not reached" not in result.stdout
    in_process = tmp_path / "in_process"
    assert run_cli("depth", fixtures_dir / "scene_dino", "--out", in_process, "--weights", checkpoint,
                   "--num-views", "3", "--max-width", "320", "--max-height", "256", "--views", "0").exit_code == 0
    for sub in ("depth_est/00000000.pfm", "confidence/00000000.pfm"):
        assert np.array_equal(read_pfm(out / sub), read_pfm(in_process / sub))
    assert (out / "preview" / "00000000.png").read_bytes() == (in_process / "preview" / "00000000.png").read_bytes()


def test_entry_point_keeps_the_error_status(tmp_path):
    """A failing command leaves the ordinary way: status 1 and its one-line error."""
    code = ("import sys\nsys.argv = ['etmvs', 'depth', 'nowhere', '--out', 'out']\n"
            "from etmvs_cli.cli import main\nmain()\n")
    result = _run_entry_point(code, tmp_path)
    assert result.returncode == 1
    assert "nowhere" in result.stderr + result.stdout
