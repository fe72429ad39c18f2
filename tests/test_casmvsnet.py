"""CasMVSNet against the authors' own code (``../shared/baseline/CasMVSNet``, run by
``cas_depth_once.py`` on seeded random weights in their checkpoint layout), and CasMVSNet+ET."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from cli_helpers import assert_one_line_error, run_cli
from conftest import SHARED
from etmvs_cli.depth import DepthOptions, load_model, predict
from etmvs_cli.errors import CheckpointError
from etmvs_cli.geometry.cameras import CASMVSNET_LAYOUT
from etmvs_cli.io.mvsnet import read_pfm
from etmvs_cli.model import CasMVSNet, load_checkpoint, save_checkpoint
from etmvs_cli.model.checkpoint import detect_architecture
from etmvs_cli.model.etmvsnet import compute_epipolar_labels
from etmvs_cli.scene import Scene

BASELINE = SHARED / "baseline" / "cas_depth_once.py"
#: (seed, reference view, views, max height, max width): several weights, views and sizes
CASES = [(0, 0, 5, 480, 640), (1, 5, 3, 240, 320), (2, 11, 5, 480, 640)]


def theirs(fixtures_dir, out, seed, view, num_views, max_height, max_width):
    """Run the authors' CasMVSNet once; their checkpoint, depth and confidence."""
    if not BASELINE.is_file():
        pytest.skip("../shared/baseline/cas_depth_once.py is absent")
    command = [sys.executable, str(BASELINE), str(fixtures_dir), "scene_dino", str(view), str(num_views),
               str(max_height), str(max_width), str(seed), str(out)]
    subprocess.run(command, check=True, capture_output=True, timeout=300)
    return out / "casmvsnet_random.ckpt", np.load(out / "depth.npy"), np.load(out / "confidence.npy")


@pytest.fixture(scope="module")
def reference_runs(fixtures_dir, tmp_path_factory):
    return {case: theirs(fixtures_dir, tmp_path_factory.mktemp("cas"), *case) for case in CASES}


def assert_matches(depth, confidence, expected_depth, expected_confidence):
    """FIXTURES.md's agreement: depth within 1e-4 relative and confidence within 1e-3, on 99.5 % of pixels."""
    assert depth.shape == expected_depth.shape
    assert (np.abs(depth - expected_depth) <= 1e-4 * np.abs(expected_depth)).mean() >= 0.995
    assert (np.abs(confidence - expected_confidence) <= 1e-3).mean() >= 0.995


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES)
def test_casmvsnet_computes_what_the_authors_code_computes(reference_runs, fixtures_dir, case):
    checkpoint, expected_depth, expected_confidence = reference_runs[case]
    _, view, num_views, max_height, max_width = case
    assert expected_depth.std() > 1e-3 * expected_depth.mean()  # the depth follows the images
    scene = Scene(fixtures_dir / "scene_dino")
    views = scene.load_views(view, num_views, max_width, max_height, 192, 1.06, CASMVSNET_LAYOUT)
    # as loaded (batch norm apart) and as etmvs depth runs it (batch norm folded, --arch auto)
    plain = load_checkpoint(checkpoint, model=CasMVSNet())
    folded = load_model(DepthOptions(weights=checkpoint), torch.device("cpu"))
    for model in (plain, folded):
        depth, confidence = predict(model, views, torch.device("cpu"))
        assert_matches(depth, confidence, expected_depth, expected_confidence)


@pytest.mark.slow
def test_etmvs_depth_runs_a_casmvsnet_checkpoint(reference_runs, fixtures_dir, tmp_path):
    case = CASES[1]
    checkpoint, expected_depth, expected_confidence = reference_runs[case]
    _, view, num_views, max_height, max_width = case
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", tmp_path / "out", "--weights", checkpoint,
                     "--views", view, "--num-views", num_views, "--max-width", max_width, "--max-height", max_height,
                     "--device", "cpu")
    assert result.exit_code == 0, result.output
    depth = read_pfm(tmp_path / "out" / "depth_est" / f"{view:08d}.pfm")
    confidence = read_pfm(tmp_path / "out" / "confidence" / f"{view:08d}.pfm")
    assert_matches(depth, confidence, expected_depth, expected_confidence)
    record = (tmp_path / "out" / "weights.json").read_text()
    assert '"architecture": "casmvsnet"' in record and "48" in record
    # fusion takes CasMVSNet's own threshold for its four-plane confidence
    from etmvs_cli.fusion import FusionOptions

    assert FusionOptions().for_workspace(tmp_path / "out").conf == 0.9
    assert FusionOptions(conf=0.3).for_workspace(tmp_path / "out").conf == 0.3


@pytest.mark.slow
def test_a_checkpoint_of_another_network_is_a_one_line_error(reference_runs, fixtures_dir, tmp_path):
    checkpoint = reference_runs[CASES[1]][0]
    scene = fixtures_dir / "scene_dino"
    result = run_cli("depth", scene, "--out", tmp_path / "a", "--weights", checkpoint, "--arch", "etmvsnet",
                     "--views", 0, "--device", "cpu")
    assert_one_line_error(result, "is for CasMVSNet, not ET-MVSNet", "--arch casmvsnet")
    result = run_cli("depth", scene, "--out", tmp_path / "b", "--weights",
                     fixtures_dir / "model_dino_trained" / "model.ckpt", "--arch", "casmvsnet", "--views", 0,
                     "--device", "cpu")
    assert_one_line_error(result, "is for ET-MVSNet, not CasMVSNet")
    result = run_cli("depth", scene, "--out", tmp_path / "c", "--weights", checkpoint, "--ndepths", "48,30,8",
                     "--views", 0, "--device", "cpu")
    assert_one_line_error(result, "--ndepths needs multiples of 8 for casmvsnet")
    assert not (tmp_path / "a").exists() or not any((tmp_path / "a").rglob("*.pfm"))


def test_casmvsnet_with_the_epipolar_transformer(tmp_path):
    """CasMVSNet+ET: the Epipolar Transformer at the 1/4 level changes the source features; its
    checkpoint says which network it is and loads back into it."""
    torch.manual_seed(0)
    plain, with_et = CasMVSNet(), CasMVSNet(epipolar_transformer=True)
    assert with_et.architecture == "casmvsnet+et"
    extra = set(with_et.state_dict()) - set(plain.state_dict())
    assert extra and all(name.startswith("features.epipolar_transformer.") for name in extra)
    save_checkpoint(tmp_path / "et.ckpt", with_et)
    stored = torch.load(tmp_path / "et.ckpt", weights_only=True)["model"]
    assert detect_architecture(stored) == "casmvsnet+et"
    assert any(name.startswith("feature.epipolar_encoder.") for name in stored)
    assert any(name.startswith("cost_regularization.0.conv0.") for name in stored)
    loaded = load_checkpoint(tmp_path / "et.ckpt", model=CasMVSNet(epipolar_transformer=True))
    with pytest.raises(CheckpointError, match="is for CasMVSNet\\+ET, not CasMVSNet"):
        load_checkpoint(tmp_path / "et.ckpt", model=CasMVSNet())
    # two views 0.1 apart, moved sideways, up and forward: slanted epipolar lines for the ET
    images = torch.rand(1, 2, 3, 64, 96)
    intrinsic = torch.tensor([[80.0, 0, 48], [0, 80.0, 32], [0, 0, 1]])
    stacks = torch.zeros(1, 2, 2, 4, 4)
    stacks[:, :, 0] = torch.eye(4)
    stacks[0, 1, 0, :3, 3] = torch.tensor([-0.1, -0.05, 0.02])
    stacks[:, :, 1, :3, :3] = intrinsic
    projections = []
    for scale in CASMVSNET_LAYOUT.stage_scales:
        stage = stacks.clone()
        stage[:, :, 1, :2] *= scale
        projections.append(stage)
    depth_range = (torch.tensor([1.0]), torch.tensor([3.0]))
    with torch.inference_mode():
        outputs = loaded(images, projections, *depth_range)
        labels = compute_epipolar_labels(projections[0], 16, 24)
        with_labels = loaded.features(images, labels)
        without = loaded.features(images, None)
    assert [tuple(o.depth.shape) for o in outputs] == [(1, 16, 24), (1, 32, 48), (1, 64, 96)]
    assert bool(((outputs[-1].depth >= 1.0) & (outputs[-1].depth <= 3.0)).all())
    for stage in range(3):  # the reference's features as they were, the source's changed
        assert torch.equal(with_labels[stage][0], without[stage][0])
        assert not torch.allclose(with_labels[stage][1], without[stage][1])
