"""Weights for real photos: photographic textures, calibration and the fusion threshold it
sets, self-supervised losses on real posed photos, and adaptation to a scene."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli_helpers import assert_one_line_error, run_cli
from etmvs_cli.cli import app
from etmvs_cli.depth import DepthOptions, run_depth
from etmvs_cli.errors import InputError
from etmvs_cli.fusion import FusionOptions, fuse_cloud
from etmvs_cli.model import ETMVSNet, load_checkpoint, save_checkpoint
from etmvs_cli.preview import contact_sheet
from etmvs_cli.scene import Scene
from etmvs_cli.training.adapt import (
    ADAPT_ANCHOR,
    ADAPT_ANCHOR_SCENES,
    ADAPT_ANCHOR_VIEWS,
    ADAPT_RUN,
    adapt_size,
)
from etmvs_cli.training.calibration import CalibrationTable, choose_threshold
from etmvs_cli.training.datasets import MVSNetLayout, MVSTrainingDataset, SampleOptions
from etmvs_cli.training.self_supervised import (
    PairedViews,
    PosedLayout,
    depth_consistency_loss,
    join_pair_batch,
    photometric_loss,
    self_supervised_loss,
    smoothness_loss,
)
from etmvs_cli.training.synth import SynthOptions, generate
from etmvs_cli.training.synth.photos import SCIKIT_IMAGE_PHOTOS, find_photos, photo_texture
from etmvs_cli.training.synth.textures import TextureStyle, draw_texture, make_texture
from etmvs_cli.training.trainer import TrainConfig, train
from etmvs_cli.weights import default_weights
from etmvs_cli.io.mvsnet import read_pfm
from etmvs_cli.weights.record import WEIGHTS_RECORD, checkpoint_fusion_rule, checkpoint_hypotheses, weights_record, workspace_fusion_conf, write_weights_record


# --- photographic textures ---------------------------------------------------------------------
def test_photo_textures_are_crops_of_the_photos(dino_dir):
    photos = find_photos([str(dino_dir)])
    assert len(photos) == 16 and all(p.endswith(".png") for p in photos)
    first = photo_texture(np.random.default_rng(3), photos, 64)
    again = photo_texture(np.random.default_rng(3), photos, 64)
    other = photo_texture(np.random.default_rng(4), photos, 64)
    assert first.shape == (64, 64, 3) and first.dtype == np.float32
    assert 0.02 <= first.min() and first.max() <= 0.98
    np.testing.assert_array_equal(first, again)
    assert np.abs(first - other).mean() > 0.01
    weak = photo_texture(np.random.default_rng(3), photos, 64, weak=True)
    assert weak.std(axis=(0, 1)).mean() < first.std(axis=(0, 1)).mean()


def test_without_photos_the_procedural_textures_keep_their_bytes():
    style = TextureStyle(size=32)
    np.testing.assert_array_equal(draw_texture(np.random.default_rng(5), style),
                                  make_texture(np.random.default_rng(5), 32, weak_share=style.weak_share))


def test_scikit_image_source_names_only_licensed_photos_and_no_stereo_pair():
    pytest.importorskip("skimage")
    photos = find_photos(["scikit-image"])
    names = {Path(p).name for p in photos}
    assert names and names <= set(SCIKIT_IMAGE_PHOTOS)
    assert not any("motorcycle" in n for n in names)  # the stereo pair with ground-truth disparity


def test_synth_with_a_texture_dir_renders_and_records_it(dino_dir, tmp_path):
    out = tmp_path / "photo"
    generate(out, SynthOptions(scenes=1, views=2, height=64, width=64, supersample=1, seed=2,
                               texture_sources=(str(dino_dir),), photo_share=1.0))
    assert json.loads((out / "synth.json").read_text())["texture_sources"] == [str(dino_dir)]
    assert cv2.imread(str(out / "scene_00000" / "images" / "00000001.jpg")).shape == (64, 64, 3)


def test_synth_refuses_a_texture_dir_without_images(tmp_path):
    (tmp_path / "empty").mkdir()
    result = CliRunner().invoke(app, ["synth", str(tmp_path / "out"), "--texture-dir", str(tmp_path / "empty")])
    assert_one_line_error(result, "empty")
    assert not (tmp_path / "out").exists()


# --- calibration and the fusion threshold ------------------------------------------------------
def test_calibration_table_counts_pixels_per_confidence_bin():
    confidence = torch.tensor([[0.05, 0.15, 0.15, 0.95]])
    truth = torch.tensor([[10.0, 10.0, 10.0, 10.0]])
    depth = torch.tensor([[10.5, 10.05, 10.2, 9.95]])  # errors 5 %, 0.5 %, 2 %, 0.5 %
    table = CalibrationTable()
    table.add(confidence, depth, truth, torch.ones_like(truth, dtype=torch.bool))
    assert table.pixels.tolist() == [1, 2, 0, 0, 0, 0, 0, 0, 0, 1]
    assert table.within.tolist() == [0, 1, 0, 0, 0, 0, 0, 0, 0, 1]
    assert table.kept_above(0.1) == (0.75, 2 / 3)


def test_threshold_keeps_the_most_pixels_no_less_often_right_than_the_preset():
    table = CalibrationTable()
    table.pixels[:] = [0, 0, 1000, 1000, 1000, 1000, 1000, 1000, 1000, 1000]
    table.within[:] = [0, 0, 100, 200, 300, 600, 700, 800, 900, 950]  # accuracy rises with confidence
    assert choose_threshold(table) == pytest.approx(0.5)  # the preset's bin: nothing lower is as precise
    table.within[:] = [0, 0, 800, 900, 600, 300, 600, 800, 900, 950]  # low bins as often right
    assert choose_threshold(table) == pytest.approx(0.2)  # the first bin with pixels
    table.pixels[2], table.within[2] = 50, 40  # a bin too small to judge is not a candidate
    assert choose_threshold(table) == pytest.approx(0.3)


def _checkpoint(path: Path, card: dict | None) -> Path:
    torch.manual_seed(0)
    save_checkpoint(path, ETMVSNet(), **({"etmvs": card} if card is not None else {}))
    return path


def test_fusion_takes_the_threshold_the_weights_recommend(fixtures_dir, tmp_path):
    workspace = tmp_path / "ws"
    shutil.copytree(fixtures_dir / "fusion_dino", workspace)
    views = [0, 1]
    preset = fuse_cloud(workspace, FusionOptions(device="cpu", normals="none", views=views))
    write_weights_record(workspace, weights_record(_checkpoint(tmp_path / "ours.ckpt", {"name": "ours", "fusion_conf": 0.2})))
    assert json.loads((workspace / WEIGHTS_RECORD).read_text())["fusion_conf"] == 0.2
    ours = fuse_cloud(workspace, FusionOptions(device="cpu", normals="none", views=views))
    given = fuse_cloud(workspace, FusionOptions(device="cpu", normals="none", views=views, conf=0.55))
    assert ours.num_points > preset.num_points
    assert given.num_points == preset.num_points  # --conf still wins
    assert FusionOptions(method="pcd").for_workspace(workspace).confidence_threshold() == 0.9
    write_weights_record(workspace, weights_record(_checkpoint(tmp_path / "authors.ckpt", None)))
    assert workspace_fusion_conf(workspace) is None  # weights without a card keep the DTU preset


# --- the hypotheses a card recommends ------------------------------------------------------------
def _dino_weights_with_card(fixtures_dir, path: Path, card: dict | None) -> Path:
    """The authors' dino test weights, saved with ``card`` (None: the authors' format alone)."""
    model = load_checkpoint(fixtures_dir / "model_dino_trained" / "model.ckpt")
    save_checkpoint(path, model, **({"etmvs": card} if card is not None else {}))
    return path


def test_depth_runs_the_hypotheses_the_weights_card_recommends(fixtures_dir, tmp_path):
    recommends = _dino_weights_with_card(fixtures_dir, tmp_path / "ours.ckpt", {
        "name": "ours", "hypotheses": {"ndepths": [16, 8, 4, 4], "depth_ratios": [0.5, 0.5, 0.5, 0.5]}})
    authors = _dino_weights_with_card(fixtures_dir, tmp_path / "authors.ckpt", None)
    scene = fixtures_dir / "scene_dino"

    def depth_of(weights: Path, name: str, *extra: str) -> tuple[np.ndarray, dict]:
        out = tmp_path / name
        result = run_cli("depth", scene, "--out", out, "--weights", weights, "--num-views", "3",
                         "--max-width", "160", "--max-height", "128", "--views", "0", *extra)
        assert result.exit_code == 0, result.output
        return read_pfm(out / "depth_est" / "00000000.pfm"), json.loads((out / WEIGHTS_RECORD).read_text())

    card_depth, card_record = depth_of(recommends, "card")
    authors_depth, authors_record = depth_of(authors, "authors")
    given_depth, given_record = depth_of(recommends, "given", "--ndepths", "8,8,4,4")
    assert card_record["hypotheses"] == {"ndepths": [16, 8, 4, 4], "depth_ratios": [0.5, 0.5, 0.5, 0.5]}
    assert authors_record["hypotheses"] == given_record["hypotheses"] == {
        "ndepths": [8, 8, 4, 4], "depth_ratios": [0.5, 0.5, 0.5, 0.5]}
    np.testing.assert_array_equal(given_depth, authors_depth)  # --ndepths wins over the card
    assert not np.array_equal(card_depth, authors_depth)


@pytest.mark.parametrize("entry", [{"ndepths": [16, 8]}, {"ndepths": [16, 8, 4, 4], "depth_ratios": [0.5, 0.5, 0.5, 0]},
                                   "16,8,4,4"])
def test_depth_refuses_a_card_with_malformed_hypotheses(fixtures_dir, tmp_path, entry):
    weights = _dino_weights_with_card(fixtures_dir, tmp_path / "odd.ckpt", {"name": "odd", "hypotheses": entry})
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", tmp_path / "out", "--weights", weights,
                     "--views", "0")
    assert_one_line_error(result, "odd.ckpt", "hypotheses")
    assert not (tmp_path / "out" / "depth_est").exists()


# --- self-supervised losses on real photos -----------------------------------------------------
@pytest.fixture(scope="module")
def rendered_views(tmp_path_factory):
    """Two samples of a rendered scene with exact depth (the second's reference is the first's
    best source), as the training loader builds them."""
    root = tmp_path_factory.mktemp("exact")
    generate(root, SynthOptions(scenes=1, views=4, height=64, width=96, supersample=1, seed=21, lighting_jitter=0.0))
    dataset = MVSTrainingDataset(MVSNetLayout(root), SampleOptions(num_views=3, robust=False, colour_jitter=0.0))
    first = dataset[0]
    partner = next(i for i, spec in enumerate(dataset.specs) if spec.ref == int(first["view_ids"][1]))
    return first, dataset[partner]


def _exact(sample: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Images (1, V, 3, H, W), projections (1, V, 2, 4, 4) and the true depth (1, H, W), with
    pixels without depth set to the mean depth."""
    depth, mask = sample["depth"][3], sample["mask"][3] > 0.5
    depth = torch.where(mask, depth, depth[mask].mean())
    return sample["images"][None], sample["proj_matrices"][3][None], depth[None]


def test_photometric_loss_is_lowest_at_the_true_depth(rendered_views):
    images, proj, depth = _exact(rendered_views[0])
    right = float(photometric_loss(images, proj, depth))
    assert right < 0.9 * float(photometric_loss(images, proj, depth * 1.15))
    assert right < 0.9 * float(photometric_loss(images, proj, depth / 1.15))


def test_depth_consistency_of_two_views_is_lowest_at_the_true_depth(rendered_views):
    _, proj_a, depth_a = _exact(rendered_views[0])
    _, proj_b, depth_b = _exact(rendered_views[1])
    agree = float(depth_consistency_loss(depth_a, proj_a[:, 0], depth_b, proj_b[:, 0]))
    assert agree < 0.6 * float(depth_consistency_loss(depth_a * 1.15, proj_a[:, 0], depth_b, proj_b[:, 0]))


def test_smoothness_is_zero_for_a_constant_depth_and_ignores_its_scale():
    image = torch.rand(1, 3, 16, 16)
    assert float(smoothness_loss(torch.full((1, 16, 16), 5.0), image)) == 0.0
    ramp = torch.linspace(1, 2, 16).repeat(16, 1)[None]
    assert float(smoothness_loss(ramp, image)) == pytest.approx(float(smoothness_loss(ramp * 100, image)), rel=1e-5)


def _small_posed_scene(fixtures_dir: Path, root: Path, views: int = 4) -> Path:
    """The first ``views`` views of the real dino scene (images, cams, a ring pair.txt)."""
    source = fixtures_dir / "scene_dino"
    (root / "images").mkdir(parents=True)
    (root / "cams").mkdir()
    for view in range(views):
        shutil.copy(source / "images" / f"{view:08d}.jpg", root / "images")
        shutil.copy(source / "cams" / f"{view:08d}_cam.txt", root / "cams")
    lines = [str(views)]
    for view in range(views):
        others = [(view + k) % views for k in (1, -1, 2) if (view + k) % views != view][: views - 1]
        lines += [str(view), f"{len(others)} " + " ".join(f"{o} 1.0" for o in others)]
    (root / "pair.txt").write_text("\n".join(lines) + "\n")
    return root


def test_paired_views_give_gradients_through_the_expected_depth(fixtures_dir, tmp_path):
    scene = _small_posed_scene(fixtures_dir, tmp_path / "scene")
    pairs = PairedViews(PosedLayout([scene]), SampleOptions(num_views=3, height=64, width=64))
    batch = join_pair_batch(torch.utils.data.default_collate([pairs[0]]))
    assert batch["images"].shape == (2, 3, 3, 64, 64)
    assert batch["view_ids"][1, 0] == batch["view_ids"][0, 1]  # b's reference is a's best source
    torch.manual_seed(0)
    model = ETMVSNet()
    outputs = model(batch["images"], batch["proj_matrices"], batch["depth_min"], batch["depth_max"],
                    epipolar_labels=batch["epipolar_labels"])
    total, terms = self_supervised_loss(outputs, batch["images"], batch["proj_matrices"], pairs=1)
    total.backward()
    assert all(torch.isfinite(v) and v > 0 for v in terms.values())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())


@pytest.mark.slow
def test_self_supervised_training_and_adapting_on_real_photos(fixtures_dir, tmp_path):
    scene = _small_posed_scene(fixtures_dir, tmp_path / "scene")
    hypotheses = {"ndepths": [12, 8, 4, 4], "depth_ratios": [0.5, 0.5, 0.5, 0.5]}
    rule = {"first_level": 2, "pixel_step": 0.5, "relative_step": 0.002, "keep_reference_above": None}
    init = _checkpoint(tmp_path / "init.ckpt", {"name": "test weights", "fusion_conf": 0.3, "hypotheses": hypotheses,
                                                "fusion_rule": rule})
    result = train(TrainConfig(data=None, self_supervised=(str(scene),), out=str(tmp_path / "run"), init=str(init),
                               views=3, height=64, width=64, batch_size=1, warmup_steps=0, workers=0,
                               device="cpu", log_every=1, max_steps=2))
    assert result.steps == 2 and np.isfinite(result.last_loss) and result.last_loss > 0

    out = tmp_path / "depth"
    options = DepthOptions(weights=init, num_views=3, max_width=128, max_height=96, device="cpu", views=[0],
                           adapt_minutes=0.05)
    run_depth(scene, out, options)
    record = json.loads((out / "adapt.json").read_text())
    assert record["steps"] >= 1 and (out / "adapted.ckpt").is_file()
    # the anchor: synthetic scenes at the adaptation size, textured from the scene's own photos,
    # whose depth loss is the supervised part of every step
    assert record["anchor_scenes"] == ADAPT_ANCHOR_SCENES
    synth = json.loads((out / ADAPT_ANCHOR / "synth.json").read_text())
    assert sorted(synth["texture_sources"]) == sorted(str(p) for p in (scene / "images").iterdir())
    assert (synth["height"], synth["width"]) == adapt_size(Scene(scene))
    start, *windows = [json.loads(line) for line in (out / ADAPT_RUN / "log.jsonl").read_text().splitlines()]
    assert start["train_samples"] == ADAPT_ANCHOR_SCENES * ADAPT_ANCHOR_VIEWS
    assert all(w["loss"] > w["loss_stage1"] > 0 for w in windows if w["kind"] == "train")
    weights = json.loads((out / WEIGHTS_RECORD).read_text())
    assert weights["weights"] == str(out / "adapted.ckpt") and weights["fusion_conf"] == 0.3
    assert weights["hypotheses"] == hypotheses and weights["fusion_rule"] == rule  # the adapted copy keeps its card's recommendations
    stamp = (out / "adapted.ckpt").stat().st_mtime_ns
    run_depth(scene, out, DepthOptions(**{**options.__dict__, "views": [1]}))
    assert (out / "adapted.ckpt").stat().st_mtime_ns == stamp  # reused, not adapted again


def test_train_needs_data_or_self_supervised_scenes(tmp_path):
    with pytest.raises(InputError, match="self-supervised"):
        TrainConfig(data=None, out=str(tmp_path)).validate()
    result = run_cli("train", "--out", tmp_path / "run")
    assert_one_line_error(result, "--self-supervised")


def test_depth_refuses_a_negative_adapt(fixtures_dir, tmp_path):
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", tmp_path / "d", "--adapt", "-1")
    assert_one_line_error(result, "--adapt")
    assert Scene(fixtures_dir / "scene_dino").view_ids  # the scene itself is untouched


def test_contact_sheet_labels_read_on_a_bright_sky(tmp_path):
    sky = tmp_path / "00000007.png"
    cv2.imwrite(str(sky), np.full((120, 480, 3), 250, np.uint8))
    sheet = contact_sheet([sky], columns=1, tile_width=480)
    box = sheet[6:32, 4:120].astype(int)
    assert np.median(box) < 120  # a dark box behind the label
    assert box.max() > 200  # and the white text on it


def test_the_bundled_weights_load_in_the_authors_format_with_their_card():
    path = default_weights()
    assert path is not None and path.stat().st_size <= 5 * 1024 * 1024
    content = torch.load(path, map_location="cpu", weights_only=False)
    assert len(content["model"]) == 344 and "epoch" in content
    card = content["etmvs"]
    assert card["name"] == path.stem
    assert 0.0 < card["fusion_conf"] < 1.0
    assert checkpoint_hypotheses(card, path) is not None
    assert checkpoint_fusion_rule(card, path) is not None  # its levels, chosen on held-out scenes
    assert len(card["calibration"]["bins"]) == len(card["calibration"]["within_1pct"]) == 10
    model = load_checkpoint(path)
    assert sum(p.numel() for p in model.parameters()) == 1_091_516
