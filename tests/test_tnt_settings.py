"""The Tanks and Temples settings of the authors' test scripts: ``etmvs fuse --preset`` and
``etmvs depth --confidence product``."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from cli_helpers import assert_one_line_error, run_cli
from conftest import SHARED
from etmvs_cli.fusion import FusionOptions
from etmvs_cli.fusion.dynamic import DynamicCheck
from etmvs_cli.fusion.fuse import PRESETS, fuse_cloud, preset_settings
from etmvs_cli.io.mvsnet import read_pfm
from etmvs_cli.io.ply import read_ply

AUTHORS = SHARED / "baseline" / "ETMVSNet"


def test_presets_hold_the_scripts_tables():
    assert set(PRESETS["tnt-intermediate"]) == {"Family", "Francis", "Horse", "Lighthouse", "M60", "Panther",
                                                "Playground", "Train"}
    assert set(PRESETS["tnt-advanced"]) == {"Auditorium", "Ballroom", "Courtroom", "Museum", "Palace", "Temple"}
    family = preset_settings("tnt-intermediate", "Family")
    assert family == {"method": "dynamic", "conf": 0.35, "first_level": 2, "pixel_step": 0.125,
                      "relative_step": 1 / 1500, "keep_reference_above": None, "follow_weights": False}
    assert preset_settings("dtu") == {"follow_weights": False}  # the authors' settings, whatever the weights say
    assert preset_settings("weights") == {}
    check = FusionOptions(**preset_settings("tnt-advanced", "Ballroom")).rule()
    assert check.thresholds()[9] == pytest.approx((2.5, 10 / 1300))


def test_linear_levels_and_first_level():
    """Levels i = 1..10 within i / 4 px and i / 1000; the witness test from level 3 on."""
    check = DynamicCheck(first_level=3, pixel_step=0.25, relative_step=1e-3, keep_reference_above=None)
    dist = torch.tensor([0.1, 0.3, 2.4, 2.5, 0.1, 0.1])
    rel = torch.tensor([1e-4, 1e-4, 1e-4, 1e-4, 4.5e-3, 1e-2])
    assert check.agreement_level(dist[None], rel[None])[0].tolist() == [0, 1, 9, 10, 4, 10]
    far = (torch.full((10,), 9.0), torch.full((10,), 1.0))
    for agreeing, passes in (([(0.1, 0.0)], False), ([(0.1, 0.0)] * 2, False), ([(0.1, 0.0)] * 3, True),
                             ([(0.6, 0.0)] * 3, True), ([(0.8, 0.0)] * 3, False), ([(0.8, 0.0)] * 4, True)):
        dist, rel = far[0].clone(), far[1].clone()
        for s, (d, r) in enumerate(agreeing):
            dist[s], rel[s] = d, r
        assert bool(check.check(dist[:, None], rel[:, None]).geometric[0]) is passes, agreeing


def test_unknown_preset_or_scene_is_one_line(fixtures_dir, tmp_path):
    workspace = fixtures_dir / "fusion_dino"
    out = run_cli("fuse", workspace, "--out", tmp_path / "c.ply", "--preset", "tnt-intermediate")
    assert_one_line_error(out, "--preset tnt-intermediate", "Family", "'fusion_dino'", "--scene")
    out = run_cli("fuse", workspace, "--out", tmp_path / "c.ply", "--preset", "eth3d")
    assert_one_line_error(out, "--preset must be one of", "tnt-advanced")
    assert not (tmp_path / "c.ply").exists()


@pytest.mark.slow
@pytest.mark.parametrize("script, scene", [("test_dypcd_tnt_inter.py", "Family"),
                                           ("test_dypcd_tnt_adv.py", "Ballroom")])
def test_preset_fuses_what_the_authors_script_fuses(fixtures_dir, tmp_path, script, scene):
    """The authors' filter_depth with its scene's settings, on the fixture workspace named after
    the scene, against ``etmvs fuse --preset ... --scene``: the same points."""
    if not (AUTHORS / script).is_file():
        pytest.skip(f"../shared/baseline/ETMVSNet/{script} is absent")
    pytest.importorskip("plyfile", reason="the authors' fusion writes with plyfile")
    pytest.importorskip("PIL", reason="the authors' fusion reads images with pillow")
    workspace = tmp_path / scene
    workspace.mkdir()
    for item in (fixtures_dir / "fusion_dino").iterdir():
        if item.name != "fused_reference.ply":
            (workspace / item.name).symlink_to(item)
    theirs_path = tmp_path / "theirs.ply"
    program = (
        "import os, sys, types, io, contextlib\n"
        "tv = types.ModuleType('torchvision'); tv.utils = types.ModuleType('torchvision.utils')\n"
        "sys.modules['torchvision'] = tv; sys.modules['torchvision.utils'] = tv.utils\n"
        f"sys.argv = ['x', '--interval_scale', '1.06']; sys.path.insert(0, {str(AUTHORS)!r}); os.chdir({str(AUTHORS)!r})\n"
        f"import {script[:-3]} as T\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        f"    T.filter_depth({str(workspace)!r}, {str(workspace)!r}, {str(workspace)!r}, {str(theirs_path)!r})\n"
    )
    done = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    theirs = read_ply(theirs_path)["points"]
    preset = "tnt-intermediate" if "inter" in script else "tnt-advanced"
    ours = fuse_cloud(workspace, FusionOptions(**preset_settings(preset, scene), device="cpu", normals="none"))
    points = ours.points.astype(np.float64)
    assert len(theirs) > 10_000
    assert abs(len(points) - len(theirs)) <= 0.002 * len(theirs)
    assert (cKDTree(theirs).query(points, distance_upper_bound=1e-5)[0] < 1e-5).mean() >= 0.999
    assert (cKDTree(points).query(theirs, distance_upper_bound=1e-5)[0] < 1e-5).mean() >= 0.999


@pytest.mark.slow
def test_depth_confidence_product_is_the_scripts_product(fixtures_dir, tmp_path):
    """``--confidence product`` writes the product of the four stages' confidences, as the T&T
    scripts save it; the reference is the authors' model's own stage outputs."""
    out = tmp_path / "out"
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", out, "--weights",
                     fixtures_dir / "model_dino_trained" / "model.ckpt", "--num-views", "5", "--max-width", "576",
                     "--max-height", "448", "--views", "0", "--confidence", "product")
    assert result.exit_code == 0, result.output
    io = np.load(fixtures_dir / "model_dino_trained" / "io.npz")
    expected = np.prod([io[f"stage{s}_photometric_confidence"] for s in range(1, 5)], axis=0)
    confidence = read_pfm(out / "confidence" / "00000000.pfm")
    assert confidence.shape == expected.shape
    assert (np.abs(confidence - expected) <= 1e-3).mean() >= 0.995
    assert (expected < io["stage4_photometric_confidence"] - 0.05).mean() > 0.05  # the product differs
    bad = run_cli("depth", fixtures_dir / "scene_dino", "--out", tmp_path / "o2", "--confidence", "mean")
    assert_one_line_error(bad, "--confidence must be one of", "product")
