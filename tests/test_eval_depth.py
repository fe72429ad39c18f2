"""Depth-map metrics: the tensor function on hand-made arrays, and ``etmvs eval-depth``."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch

from cli_helpers import run_cli
from etmvs_cli.evaluation.depth_metrics import depth_error_metrics
from etmvs_cli.io.mvsnet import write_pfm


# errors 0.5, 6 and 3.6 on depths 100, 200, 300 (relative 0.005, 0.03, 0.012); gt 0 is no depth,
# the last pixel is masked out, the NaN prediction is left out
GT64 = np.array([[100.0, 200.0, 300.0], [0.0, 400.0, 500.0]])
PRED64 = np.array([[100.5, 206.0, 303.6], [5.0, 0.0, np.nan]])
GT, PRED = GT64.astype(np.float32), PRED64.astype(np.float32)
MASK = np.array([[True, True, True], [True, False, True]])
EXPECTED = {
    "abs_error": 10.1 / 3, "rel_error": 0.047 / 3, "within_1pct": 1 / 3, "within_2pct": 2 / 3,
    "within_2": 1 / 3, "within_4": 2 / 3, "within_8": 1.0, "valid_pixels": 3,
}


def test_metrics_on_hand_made_maps():
    metrics = depth_error_metrics(PRED, GT, MASK)
    assert metrics.keys() == EXPECTED.keys()
    for key, value in EXPECTED.items():
        assert metrics[key] == pytest.approx(value, rel=1e-5), key


def test_tensors_batches_and_float64():
    metrics = depth_error_metrics(torch.from_numpy(PRED)[None], torch.from_numpy(GT)[None], torch.from_numpy(MASK)[None])
    assert metrics == pytest.approx(depth_error_metrics(PRED, GT, MASK))
    exact = depth_error_metrics(PRED64, GT64, MASK)
    assert exact["abs_error"] == pytest.approx(10.1 / 3, rel=1e-12)


def test_thresholds_are_inclusive_and_renamable():
    metrics = depth_error_metrics(np.array([12.0, 11.0]), np.array([10.0, 10.0]), abs_thresholds=(1.0, 2.0))
    assert (metrics["within_1"], metrics["within_2"]) == (0.5, 1.0)


def test_no_valid_pixel_gives_nan():
    metrics = depth_error_metrics(np.ones((2, 2)), np.zeros((2, 2)))
    assert metrics["valid_pixels"] == 0 and math.isnan(metrics["abs_error"])


def test_shape_mismatch_is_refused():
    with pytest.raises(ValueError, match="shape"):
        depth_error_metrics(np.ones((2, 2)), np.ones((2, 3)))


# --------------------------------------------------------------------------- command line


@pytest.fixture
def depth_folders(tmp_path):
    """Two views: ground truth 16 x 12 in MVSNet's Depths layout with depth_visual masks;
    predictions 8 x 6 in 'etmvs depth' layout, 3 units off on the right half and 10 on the left
    half, which the masks leave out."""
    gt_dir, pred_dir = tmp_path / "Depths", tmp_path / "run" / "depth_est"
    gt_dir.mkdir()
    pred_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for view in (0, 1):
        gt = rng.uniform(400, 900, size=(12, 16)).astype(np.float32)
        write_pfm(gt_dir / f"depth_map_{view:04d}.pfm", gt)
        mask = np.zeros((12, 16), dtype=np.uint8)
        mask[:, 8:] = 255
        cv2.imwrite(str(gt_dir / f"depth_visual_{view:04d}.png"), mask)
        pred = gt[::2, ::2].copy()  # what nearest-neighbour resizing by 1/2 samples
        pred[:, 4:] += 3.0
        pred[:, :4] -= 10.0
        write_pfm(pred_dir / f"{view:08d}.pfm", pred)
    return pred_dir.parent, gt_dir


def test_cli_masked_and_unmasked(tmp_path, depth_folders):
    run_dir, gt_dir = depth_folders
    out = tmp_path / "depth.json"
    result = run_cli("eval-depth", run_dir, "--gt", gt_dir, "--mask", gt_dir, "--json", out)
    assert result.exit_code == 0, result.output
    content = json.loads(out.read_text())
    assert set(content["views"]) == {"0", "1"}
    mean = content["mean"]
    assert mean["abs_error"] == pytest.approx(3.0, abs=1e-4)
    assert (mean["within_2"], mean["within_4"], mean["within_8"]) == (0.0, 1.0, 1.0)
    assert mean["valid_pixels"] == 2 * 24
    unmasked = run_cli("eval-depth", run_dir, "--gt", gt_dir, "--json", out)
    assert unmasked.exit_code == 0, unmasked.output
    mean = json.loads(out.read_text())["mean"]
    assert mean["abs_error"] == pytest.approx(6.5, abs=1e-4)
    assert mean["within_4"] == 0.5 and mean["valid_pixels"] == 2 * 48


def test_cli_npy_ground_truth(tmp_path, depth_folders):
    run_dir, gt_dir = depth_folders
    npy_dir = tmp_path / "npy"
    npy_dir.mkdir()
    from etmvs_cli.io.mvsnet import read_pfm

    for view in (0, 1):
        np.save(npy_dir / f"{view}.npy", read_pfm(gt_dir / f"depth_map_{view:04d}.pfm"))
    out = tmp_path / "depth.json"
    result = run_cli("eval-depth", run_dir / "depth_est", "--gt", npy_dir, "--thresholds", "5,20", "--json", out)
    assert result.exit_code == 0, result.output
    mean = json.loads(out.read_text())["mean"]
    assert mean["abs_error"] == pytest.approx(6.5, abs=1e-4)
    assert (mean["within_5"], mean["within_20"]) == (0.5, 1.0)


def test_cli_missing_ground_truth_is_one_line(tmp_path, depth_folders):
    run_dir, gt_dir = depth_folders
    (gt_dir / "depth_map_0001.pfm").unlink()
    result = run_cli("eval-depth", run_dir, "--gt", gt_dir)
    assert result.exit_code != 0 and "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "view 1" in errors[0] and "Depths" in errors[0], result.output
