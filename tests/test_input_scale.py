"""Photos enlarged (or shrunk) before the network: the size rule, the weights' card entry, and
``etmvs depth --input-scale`` on real files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cli_helpers import assert_one_line_error, run_cli
from etmvs_cli.errors import CheckpointError
from etmvs_cli.geometry.cameras import InputScale, resized_shape
from etmvs_cli.io.mvsnet import read_cam, read_pfm
from etmvs_cli.weights.record import checkpoint_input_scale, weights_record


def test_enlarged_then_fitted_and_cut_to_the_multiple():
    assert resized_shape(370, 463, 864, 1152, 64) == (320, 448)
    assert resized_shape(370, 463, 864, 1152, 64, enlarge=2.0) == (704, 896)
    assert resized_shape(448, 640, 864, 1152, 64, enlarge=2.0) == (768, 1152)  # the width caps it at 1.8x
    assert resized_shape(480, 640, 864, 1152, 64, enlarge=0.5) == (192, 320)


def test_the_long_side_rule():
    rule = InputScale(2.0, long_side=1024)
    assert rule.enlargement(370, 463) == 2.0  # 1024 / 463 = 2.2, at most 2
    assert rule.enlargement(480, 640) == pytest.approx(1.6)
    assert rule.enlargement(1512, 2016) == 1.0  # never shrinks
    assert InputScale(1.5).enlargement(1512, 2016) == 1.5
    two_views_only = InputScale(2.0, long_side=1024, max_views=2)
    assert two_views_only.enlargement(370, 463, views=2) == 2.0
    assert two_views_only.enlargement(370, 463, views=5) == 1.0


def test_the_cards_entry(tmp_path):
    assert checkpoint_input_scale({}) is None
    assert checkpoint_input_scale({"input_scale": {"long_side": 1024, "at_most": 2}}) == InputScale(2.0, 1024)
    assert checkpoint_input_scale({"input_scale": {"long_side": 1024, "at_most": 2, "max_views": 2}}) == InputScale(
        2.0, 1024, 2)
    for bad in ({"long_side": "big", "at_most": 2}, {"at_most": 2}, {"long_side": 1024, "at_most": 9},
                {"long_side": 1024, "at_most": 2, "max_views": 1}):
        with pytest.raises(CheckpointError, match="input_scale"):
            checkpoint_input_scale({"input_scale": bad}, "w.ckpt")
    path = tmp_path / "w.ckpt"
    torch.save({"model": {}, "etmvs": {"name": "x", "input_scale": {"long_side": 900, "at_most": 1.5}}}, path)
    assert weights_record(path)["input_scale"] == {"factor": 1.5, "long_side": 900, "max_views": None}
    assert weights_record(path, input_scale=InputScale(0.5))["input_scale"] == {"factor": 0.5, "long_side": None,
                                                                                 "max_views": None}


def test_depth_at_half_the_photos_size(fixtures_dir, tmp_path):
    """The dino's 640 x 480 photos at --input-scale 0.5: maps of 320 x 192 (cut to multiples of
    64) with cameras for them, and the scale in weights.json."""
    out = tmp_path / "out"
    checkpoint = fixtures_dir / "model_dino_trained" / "model.ckpt"
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", out, "--weights", checkpoint, "--num-views", "3",
                     "--views", "0", "--input-scale", "0.5")
    assert result.exit_code == 0, result.output
    assert read_pfm(out / "depth_est" / "00000000.pfm").shape == (192, 320)
    original = read_cam(fixtures_dir / "scene_dino" / "cams" / "00000000_cam.txt")
    scaled = read_cam(out / "cams" / "00000000_cam.txt")
    np.testing.assert_allclose(scaled.intrinsic[0], original.intrinsic[0] * 320 / 640, rtol=1e-6)
    np.testing.assert_allclose(scaled.intrinsic[1], original.intrinsic[1] * 192 / 480, rtol=1e-6)
    assert json.loads((out / "weights.json").read_text())["input_scale"] == {"factor": 0.5, "long_side": None,
                                                                             "max_views": None}


@pytest.mark.parametrize("value, fragment", [("9", "from 0.1 to 4"), ("big", "auto or a number")])
def test_bad_input_scale(fixtures_dir, tmp_path, value, fragment):
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", tmp_path / "out", "--input-scale", value)
    assert_one_line_error(result, "--input-scale", fragment)
    assert not (tmp_path / "out").exists()
