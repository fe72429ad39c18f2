"""The fusion rule a set of weights recommends: scored against exact depth, chosen, carried by the
weights' card into fusion."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cli_helpers import assert_one_line_error, run_cli
from etmvs_cli.depth import write_view_outputs
from etmvs_cli.errors import InputError
from etmvs_cli.evaluation.depth_eval import read_depth_map
from etmvs_cli.fusion import FusionOptions, fuse_cloud, fuse_workspace
from etmvs_cli.fusion.calibration import RULE_GRID, RuleScore, choose_rule, score_rules
from etmvs_cli.fusion.fuse import DTU_DYNAMIC, preset_settings
from etmvs_cli.model import ETMVSNet, load_checkpoint, save_checkpoint
from etmvs_cli.scene import Scene
from etmvs_cli.training.synth import SynthOptions, generate
from etmvs_cli.weights.record import WEIGHTS_RECORD, weights_record, write_weights_record

LOOSE = {"first_level": 1, "pixel_step": 1.0, "relative_step": 1 / 250, "keep_reference_above": None}
CARD_RULE = {"first_level": 2, "pixel_step": 0.5, "relative_step": 0.002, "keep_reference_above": None}


@pytest.fixture(scope="module")
def rendered_scene(tmp_path_factory) -> Path:
    """A ray-cast scene of 5 views with exact depth (``depth_gt/``)."""
    root = tmp_path_factory.mktemp("calib")
    generate(root, SynthOptions(scenes=1, views=5, height=128, width=192, supersample=1, seed=4,
                                lighting_jitter=0.0))
    return root / "scene_00000"


def _workspace(scene_dir: Path, out: Path, scale: dict[int, float], noise: float = 0.003) -> Path:
    """A depth workspace whose maps are the true depth with ``noise`` relative noise per pixel,
    view v scaled by ``scale[v]`` (default 1), confidence 1."""
    scene, rng = Scene(scene_dir), np.random.default_rng(0)
    for view in scene.view_ids:
        views = scene.load_views(view, num_views=5, max_width=192, max_height=128)
        truth = read_depth_map(scene_dir / "depth_gt" / f"{view:08d}.pfm")
        depth = truth * (1 + rng.uniform(-noise, noise, truth.shape)) * scale.get(view, 1.0)
        write_view_outputs(out, views, depth.astype(np.float32), np.ones_like(truth, dtype=np.float32))
    shutil.copyfile(scene_dir / "pair.txt", out / "pair.txt")
    return out


def test_rules_are_scored_against_the_true_depth(rendered_scene, tmp_path):
    # view 0 is 1.5 % too far everywhere (wrong by the 1 % measure), the others right up to noise
    workspace = _workspace(rendered_scene, tmp_path / "ws", scale={0: 1.015})
    scores = score_rules([(workspace, rendered_scene / "depth_gt")], {"dtu": DTU_DYNAMIC, "loose": LOOSE})
    truths = [read_depth_map(p) for p in sorted((rendered_scene / "depth_gt").glob("*.pfm"))]
    assert scores["dtu"].valid == scores["loose"].valid == sum(int((t > 0).sum()) for t in truths)

    loose = fuse_cloud(workspace, FusionOptions(device="cpu", normals="none", follow_weights=False, **LOOSE))
    kept_per_view = {stats.view: stats.points for stats in loose.views}  # one point per kept pixel
    assert scores["loose"].kept == sum(kept_per_view.values())
    assert scores["loose"].right == scores["loose"].kept - kept_per_view[0]  # only view 0's kept are wrong
    assert kept_per_view[0] > 0 and scores["loose"].precision < 1.0
    # 0.3 % noise is far beyond the DTU levels' 0.002-0.1 %: they keep little
    assert scores["dtu"].kept < scores["loose"].kept / 4


def test_scoring_needs_the_truth_of_every_view(rendered_scene, tmp_path):
    workspace = _workspace(rendered_scene, tmp_path / "ws", scale={})
    partial = tmp_path / "gt"
    partial.mkdir()
    shutil.copyfile(rendered_scene / "depth_gt" / "00000000.pfm", partial / "00000000.pfm")
    with pytest.raises(InputError, match="no ground-truth depth map for view 1"):
        score_rules([(workspace, partial)], {"dtu": DTU_DYNAMIC})


def test_the_chosen_rule_keeps_the_most_pixels_no_less_often_right_than_the_dtu_levels():
    scores = {"dtu": RuleScore(valid=1000, kept=100, right=99),
              "looser": RuleScore(valid=1000, kept=600, right=540),  # more, but less often right
              "tighter": RuleScore(valid=1000, kept=300, right=298),
              "between": RuleScore(valid=1000, kept=400, right=396)}
    assert choose_rule(scores) == "between"
    scores["between"] = RuleScore(valid=1000, kept=400, right=395)
    assert choose_rule(scores) == "tighter"
    assert choose_rule({"dtu": scores["dtu"], "looser": scores["looser"]}) == "dtu"
    with pytest.raises(InputError, match="baseline"):
        choose_rule({"looser": scores["looser"]})
    assert RULE_GRID["dtu"] == DTU_DYNAMIC and len(RULE_GRID) == 37


def _checkpoint(path: Path, card: dict | None) -> Path:
    save_checkpoint(path, ETMVSNet(), **({"etmvs": card} if card is not None else {}))
    return path


def test_fusion_follows_the_rule_the_weights_recommend(fixtures_dir, tmp_path):
    workspace = tmp_path / "ws"
    shutil.copytree(fixtures_dir / "fusion_dino", workspace)
    common = {"device": "cpu", "normals": "none", "views": [0, 1]}
    dtu = fuse_cloud(workspace, FusionOptions(**common)).num_points  # no weights.json: the DTU preset
    tnt = preset_settings("tnt-advanced", "Ballroom")
    tnt_points = fuse_cloud(workspace, FusionOptions(**common, **tnt)).num_points
    card = {"name": "ours", "fusion_conf": 0.2, "fusion_rule": CARD_RULE}
    write_weights_record(workspace, weights_record(_checkpoint(tmp_path / "ours.ckpt", card)))
    assert json.loads((workspace / WEIGHTS_RECORD).read_text())["fusion_rule"] == CARD_RULE

    ours = fuse_cloud(workspace, FusionOptions(**common)).num_points
    explicit = fuse_cloud(workspace, FusionOptions(**common, conf=0.2, follow_weights=False, **CARD_RULE)).num_points
    dtu_levels = fuse_cloud(workspace, FusionOptions(**common, conf=0.2, follow_weights=False)).num_points
    assert ours == explicit != dtu_levels
    assert fuse_cloud(workspace, FusionOptions(**common, **preset_settings("dtu"))).num_points == dtu
    assert fuse_cloud(workspace, FusionOptions(**common, **tnt)).num_points == tnt_points  # presets keep theirs
    # a dynamic setting chosen by hand keeps the card's levels out, its threshold still applies
    hand = FusionOptions(**common, first_level=3).for_workspace(workspace)
    assert (hand.first_level, hand.conf, hand.from_weights) == (3, 0.2, ("conf",))

    result = fuse_workspace(workspace, tmp_path / "cloud.ply", FusionOptions(**common))
    stats = json.loads(result.stats_path.read_text())
    assert stats["from_weights"] == ["conf", "rule"] and stats["rule"]["first_level"] == 2


def test_etmvs_fuse_presets_against_the_weights_rule(fixtures_dir, tmp_path):
    workspace = tmp_path / "ws"
    shutil.copytree(fixtures_dir / "fusion_dino", workspace)
    card = {"name": "ours", "fusion_conf": 0.2, "fusion_rule": CARD_RULE}
    write_weights_record(workspace, weights_record(_checkpoint(tmp_path / "ours.ckpt", card)))
    points = {}
    for preset in ("weights", "dtu"):
        out = tmp_path / f"{preset}.ply"
        result = run_cli("fuse", workspace, "--out", out, "--preset", preset, "--views", "0,1", "--device", "cpu",
                         "--normals", "none")
        assert result.exit_code == 0, result.output
        stats = json.loads(out.with_name(f"{preset}.stats.json").read_text())
        points[preset] = stats["num_points"]
        assert stats["conf"] == {"weights": 0.2, "dtu": 0.55}[preset]
        assert stats["from_weights"] == {"weights": ["conf", "rule"], "dtu": []}[preset]
    assert points["weights"] != points["dtu"]


@pytest.mark.parametrize("entry", [
    {"first_level": 2, "pixel_step": 0.5},  # keys missing
    {"first_level": 0, "pixel_step": 0.5, "relative_step": 0.002, "keep_reference_above": None},
    {"first_level": 2, "pixel_step": "wide", "relative_step": 0.002, "keep_reference_above": None},
])
def test_depth_refuses_a_card_with_a_malformed_fusion_rule(fixtures_dir, tmp_path, entry):
    model = load_checkpoint(fixtures_dir / "model_dino_trained" / "model.ckpt")
    weights = tmp_path / "odd.ckpt"
    save_checkpoint(weights, model, etmvs={"name": "odd", "fusion_rule": entry})
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", tmp_path / "out", "--weights", weights,
                     "--views", "0")
    assert_one_line_error(result, "odd.ckpt", "fusion_rule")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())  # nothing written
