"""Training: loaders of the three layouts, the loss, the schedule, the trainer (steps, NaN guard,
resume, fine-tuning, DDP with gloo) and the ``etmvs train`` command."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from etmvs_cli.cli import app
from etmvs_cli.errors import CheckpointError, InputError, TrainingError
from etmvs_cli.io.mvsnet import CamFile, read_cam, read_pfm, write_cam, write_pfm
from etmvs_cli.model import ETMVSNet, save_checkpoint
from etmvs_cli.model.etmvsnet import StageOutput
from etmvs_cli.training.datasets import (
    BlendedMVSLayout,
    DTULayout,
    MVSNetLayout,
    MVSTrainingDataset,
    SampleOptions,
    detect_layout,
)
from etmvs_cli.training.loss import cascade_loss, stage_cross_entropy
from etmvs_cli.training.sampler import EpochSampler
from etmvs_cli.training.schedule import learning_rate
from etmvs_cli.training.synth import SynthOptions, generate
from etmvs_cli.training.trainer import TrainConfig, resume, train

SIZE = dict(height=64, width=64)
FIXED = SampleOptions(num_views=3, robust=False, colour_jitter=0.0, **SIZE)


@pytest.fixture(scope="module")
def synth_mvsnet(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth_mvsnet")
    generate(root, SynthOptions(scenes=2, views=5, height=64, width=96, supersample=1, seed=11, lighting_jitter=0.0))
    return root


@pytest.fixture(scope="module")
def synth_dtu(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth_dtu")
    generate(root, SynthOptions(scenes=1, views=5, height=64, width=64, supersample=1, seed=12, layout="dtu"))
    return root


def _config(data: Path, out: Path, **overrides) -> TrainConfig:
    values = dict(data=str(data), out=str(out), views=3, batch_size=2, warmup_steps=0, workers=0, device="cpu",
                  log_every=2, **SIZE)
    values.update(overrides)
    return TrainConfig(**values)


# --- loaders --------------------------------------------------------------------------------
def _photometric_error(sample: dict, depth_factor: float = 1.0) -> float:
    """Median colour difference between the reference and source 1 warped by the sample's depth."""
    images = sample["images"].numpy()
    proj = sample["proj_matrices"][3].numpy()
    depth = sample["depth"][3].numpy() * depth_factor
    mask = sample["mask"][3].numpy() > 0.5
    height, width = depth.shape
    ys, xs = np.nonzero(mask)
    k0, e0 = proj[0, 1, :3, :3].astype(np.float64), proj[0, 0].astype(np.float64)
    k1, e1 = proj[1, 1, :3, :3].astype(np.float64), proj[1, 0].astype(np.float64)
    cam0 = np.linalg.solve(k0, np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)) * depth[ys, xs]
    world = np.linalg.solve(e0, np.vstack([cam0, np.ones(len(xs))]))
    cam1 = (e1 @ world)[:3]
    pix = k1 @ cam1
    u, v = pix[0] / pix[2], pix[1] / pix[2]
    inside = (cam1[2] > 0) & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    src = images[1].transpose(1, 2, 0)
    warped = cv2.remap(src, u[inside].astype(np.float32)[None], v[inside].astype(np.float32)[None], cv2.INTER_LINEAR)[0]
    ref = images[0].transpose(1, 2, 0)[ys[inside], xs[inside]]
    assert inside.sum() > 200
    return float(np.median(np.abs(warped - ref).mean(axis=1)))


def _check_sample_geometry(sample: dict) -> None:
    assert sample["images"].shape == (3, 3, 64, 64)
    assert [tuple(d.shape) for d in sample["depth"]] == [(8, 8), (16, 16), (32, 32), (64, 64)]
    for stage in range(4):
        np.testing.assert_allclose(sample["proj_matrices"][stage][:, 1, :2, :3].numpy(),
                                   sample["proj_matrices"][3][:, 1, :2, :3].numpy() / 2 ** (3 - stage), rtol=1e-6)
    depth = sample["depth"][3][sample["mask"][3] > 0]
    assert float(sample["depth_min"]) <= float(depth.min()) and float(depth.max()) <= float(sample["depth_max"])
    right, wrong = _photometric_error(sample), _photometric_error(sample, 1.15)
    assert right < 0.5 * wrong, (right, wrong)


def test_mvsnet_layout_gives_geometrically_consistent_samples(synth_mvsnet):
    layout = MVSNetLayout(synth_mvsnet)
    assert detect_layout(synth_mvsnet) == "mvsnet"
    assert len(layout.specs()) == 2 * 5
    dataset = MVSTrainingDataset(layout, FIXED)
    sample = dataset[3]
    _check_sample_geometry(sample)
    cam = layout.camera(layout.specs()[3], layout.specs()[3].ref)
    assert float(sample["depth_min"]) == pytest.approx(cam.depth_min, rel=1e-6)
    assert len(sample["epipolar_labels"]) == 2 and sample["epipolar_labels"][0][0].shape == (8, 8)


def test_dtu_layout_from_synth_gives_geometrically_consistent_samples(synth_dtu):
    layout = DTULayout(synth_dtu)
    assert detect_layout(synth_dtu) == "dtu"
    assert len(layout.specs()) == 5 * 7  # every view under every light
    sample = MVSTrainingDataset(layout, FIXED)[7 * 0 + 2]
    _check_sample_geometry(sample)
    cam = read_cam(synth_dtu / "Cameras" / "train" / "00000002_cam.txt")
    assert float(sample["depth_max"]) == pytest.approx(cam.depth_min + 192 * 1.06 * cam.depth_interval, rel=1e-6)


def _blendedmvs_copy(mvsnet_scene: Path, root: Path) -> Path:
    """A hand-made BlendedMVS folder from a synthetic MVSNet scene (4-value cam lines)."""
    scene = root / "5a3ca9cb270f0e3f14d0eddb"
    (scene / "blended_images").mkdir(parents=True)
    (scene / "rendered_depth_maps").mkdir()
    (scene / "cams").mkdir()
    shutil.copy(mvsnet_scene / "pair.txt", scene / "cams" / "pair.txt")
    for view in range(5):
        shutil.copy(mvsnet_scene / "images" / f"{view:08d}.jpg", scene / "blended_images" / f"{view:08d}.jpg")
        depth = read_pfm(mvsnet_scene / "depth_gt" / f"{view:08d}.pfm")
        write_pfm(scene / "rendered_depth_maps" / f"{view:08d}.pfm", depth)
        cam = read_cam(mvsnet_scene / "cams" / f"{view:08d}_cam.txt")
        valid = depth[depth > 0]
        near, far = float(np.percentile(valid, 10)), float(valid.max()) * 1.01  # the nearest 10% fall outside
        write_cam(scene / "cams" / f"{view:08d}_cam.txt",
                  CamFile(cam.extrinsic, cam.intrinsic, near, (far - near) / 128, 128, far))
    (root / "training_list.txt").write_text(scene.name + "\n")
    return root


def test_blendedmvs_layout_rescales_to_depth_min_100(synth_mvsnet, tmp_path):
    root = _blendedmvs_copy(synth_mvsnet / "scene_00000", tmp_path)
    assert detect_layout(root) == "blendedmvs"
    layout = BlendedMVSLayout(root, root / "training_list.txt")
    spec = layout.specs()[1]
    sample = MVSTrainingDataset(layout, FIXED).build(spec, np.random.default_rng(0))
    cam = read_cam(root / spec.scene / "cams" / f"{spec.ref:08d}_cam.txt")
    scale = 100.0 / cam.depth_min
    assert float(sample["depth_min"]) == pytest.approx(100.0, rel=1e-6)
    assert float(sample["depth_max"]) == pytest.approx(cam.depth_max * scale, rel=1e-6)
    np.testing.assert_allclose(sample["proj_matrices"][0][0, 0, :3, 3].numpy(), cam.extrinsic[:3, 3] * scale, rtol=1e-5)
    raw = read_pfm(root / spec.scene / "rendered_depth_maps" / f"{spec.ref:08d}.pfm")
    inside = (raw >= cam.depth_min) & (raw <= cam.depth_max)
    # the 64 x 96 maps are centre-cropped to 64 x 64: columns 16..79
    np.testing.assert_array_equal(sample["mask"][3].numpy() > 0, inside[:, 16:80])
    np.testing.assert_allclose(sample["depth"][3].numpy()[inside[:, 16:80]], raw[:, 16:80][inside[:, 16:80]] * scale,
                               rtol=1e-5)
    _check_sample_geometry(sample)


def test_robust_training_draws_sources_scale_and_jitter_from_the_sample_seed(synth_mvsnet):
    dataset = MVSTrainingDataset(MVSNetLayout(synth_mvsnet), SampleOptions(num_views=3, seed=5, **SIZE))
    a, b, c = dataset[(0, 4)], dataset[(0, 4)], dataset[(1, 4)]
    assert torch.equal(a["images"], b["images"]) and torch.equal(a["depth"][3], b["depth"][3])
    assert not torch.equal(a["images"], c["images"])
    plain = MVSTrainingDataset(MVSNetLayout(synth_mvsnet), FIXED)[4]
    ratio = float(a["depth_min"] / plain["depth_min"])
    assert 0.8 <= ratio <= 1.25
    mask = (a["mask"][3] > 0) & (plain["mask"][3] > 0)
    np.testing.assert_allclose(a["depth"][3][mask].numpy(), plain["depth"][3][mask].numpy() * ratio, rtol=1e-5)


def test_native_crop_cuts_a_random_window_at_the_stored_resolution(synth_mvsnet, tmp_path):
    layout = MVSNetLayout(synth_mvsnet)
    spec = layout.specs()[4]
    stored = layout.image(spec, spec.ref)  # 64 x 96: the 64 x 64 window has 32 columns of room
    focal = layout.camera(spec, spec.ref).intrinsic[0, 0]
    dataset = MVSTrainingDataset(layout, SampleOptions(num_views=3, seed=5, crop="native", colour_jitter=0.0, **SIZE))
    lefts = set()
    for epoch in range(6):
        sample = dataset[(epoch, 4)]
        ref = sample["images"][0].numpy().transpose(1, 2, 0)
        intrinsic = sample["proj_matrices"][3][0, 1, :3, :3].numpy()
        left = round(layout.camera(spec, spec.ref).intrinsic[0, 2] - intrinsic[0, 2])
        np.testing.assert_allclose(ref, stored[:, left:left + 64], atol=1e-6)
        assert intrinsic[0, 0] == pytest.approx(focal)
        _check_sample_geometry(sample)
        lefts.add(left)
    assert len(lefts) >= 3 and all(0 <= left <= 32 for left in lefts)
    centred = MVSTrainingDataset(layout, SampleOptions(num_views=3, robust=False, colour_jitter=0.0, crop="native",
                                                       **SIZE))[4]
    assert torch.equal(centred["images"], MVSTrainingDataset(layout, FIXED)[4]["images"])

    large = tmp_path / "large"
    generate(large, SynthOptions(scenes=1, views=3, height=128, width=192, supersample=1, seed=13, lighting_jitter=0.0))
    layout = MVSNetLayout(large)
    spec = layout.specs()[0]
    scaled, native = (MVSTrainingDataset(layout, SampleOptions(num_views=3, robust=False, colour_jitter=0.0, crop=crop,
                                                               **SIZE))[0] for crop in ("scaled", "native"))
    stored_focal = layout.camera(spec, spec.ref).intrinsic[0, 0]
    assert float(native["proj_matrices"][3][0, 1, 0, 0]) == pytest.approx(stored_focal)
    assert float(scaled["proj_matrices"][3][0, 1, 0, 0]) == pytest.approx(stored_focal / 2)
    np.testing.assert_allclose(native["images"][0].numpy().transpose(1, 2, 0), layout.image(spec, spec.ref)[32:96, 64:128],
                               atol=1e-6)
    truth = layout.reference_depth(spec, layout.camera(spec, spec.ref))
    np.testing.assert_allclose(native["depth"][3].numpy(), np.where(truth.mask, truth.depth, 0)[32:96, 64:128], rtol=1e-6)
    with pytest.raises(InputError, match="--crop"):
        SampleOptions(crop="random")


def test_wrong_layouts_name_the_expected_file(synth_mvsnet, tmp_path):
    with pytest.raises(InputError, match=r"Cameras.pair\.txt"):
        DTULayout(synth_mvsnet)
    broken = tmp_path / "broken"
    shutil.copytree(synth_mvsnet / "scene_00001", broken)
    (broken / "depth_gt" / "00000002.pfm").unlink()
    with pytest.raises(InputError, match=r"depth_gt/00000002\.pfm"):
        MVSNetLayout(broken)
    with pytest.raises(InputError, match="not a training data set"):
        detect_layout(tmp_path / "broken" / "depth_gt")
    with pytest.raises(InputError, match="multiple of 64"):
        SampleOptions(height=80)


# --- loss, schedule, sampler ------------------------------------------------------------------
def test_cross_entropy_on_a_hand_made_case():
    hypotheses = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1, 1).expand(1, 4, 1, 3)
    probability = torch.tensor([[0.1, 0.6, 0.2, 0.1], [0.25, 0.25, 0.25, 0.25], [0.7, 0.1, 0.1, 0.1]]).T.reshape(1, 4, 1, 3)
    depth = torch.tensor([[[2.2, 3.9, 1.0]]])  # nearest hypotheses: 2 (index 1), 4 (index 3), 1 (index 0)
    mask = torch.tensor([[[1.0, 1.0, 0.0]]])  # the third pixel does not count
    expected = (-math.log(0.6 + 1e-6) - math.log(0.25 + 1e-6)) / 2
    assert float(stage_cross_entropy(probability, hypotheses, depth, mask)) == pytest.approx(expected, rel=1e-6)
    assert float(stage_cross_entropy(probability, hypotheses, depth, torch.zeros_like(mask))) == 0.0
    stage = StageOutput(depth=depth, confidence=depth, hypotheses=hypotheses, probability=probability)
    total, per_stage = cascade_loss([stage, stage], [depth, depth], [mask, mask])
    assert float(total) == pytest.approx(2 * expected, rel=1e-6) and len(per_stage) == 2


def test_learning_rate_warm_up_and_steps():
    assert learning_rate(1e-3, 0, 0.0) == pytest.approx(1e-3 / 3)
    assert learning_rate(1e-3, 250, 0.1) == pytest.approx(1e-3 * (1 / 3 + 2 / 3 * 0.5))
    assert learning_rate(1e-3, 500, 5.9) == pytest.approx(1e-3)
    assert learning_rate(1e-3, 9000, 6.0) == pytest.approx(5e-4)
    assert learning_rate(1e-3, 9000, 12.5) == pytest.approx(1e-3 / 16)


def test_epoch_sampler_splits_ranks_and_resumes():
    ranks = [EpochSampler(11, seed=3, rank=r, world=2) for r in range(2)]
    for s in ranks:
        s.set_epoch(4)
    keys = [list(s) for s in ranks]
    assert len(keys[0]) == len(keys[1]) == 5
    assert not set(keys[0]) & set(keys[1]) and all(e == 4 for e, _ in keys[0])
    ranks[0].set_epoch(4, start=2)
    assert list(ranks[0]) == keys[0][2:]
    other = EpochSampler(11, seed=3)
    other.set_epoch(5)
    first = EpochSampler(11, seed=3)
    first.set_epoch(4)
    assert [i for _, i in other] != [i for _, i in first]


# --- the trainer ---------------------------------------------------------------------------
def _etmvs_script() -> Path:
    script = Path(sys.executable).with_name("etmvs")
    assert script.is_file(), "the etmvs console script is not installed beside the interpreter"
    return script


def _records(run: Path, kind: str) -> list[dict]:
    return [r for r in map(json.loads, (run / "log.jsonl").read_text().splitlines()) if r["kind"] == kind]


@pytest.mark.slow
def test_a_few_steps_lower_the_loss_and_write_the_run(synth_mvsnet, tmp_path):
    run = tmp_path / "run"
    result = train(_config(synth_mvsnet, run, max_steps=24, log_every=6, val_data=str(synth_mvsnet), val_batches=1,
                           robust=False, epochs=10))
    records = _records(run, "train")
    # 10 samples, batches of 2: an epoch is 5 steps and closes a log window; max_steps closes the last
    assert [r["step"] for r in records] == [5, 10, 15, 20, 24]
    assert result.stopped == "max steps" and result.steps == 24
    assert result.last_loss < result.first_loss * 0.9
    assert records[-1]["loss"] < records[0]["loss"]
    for key in ("loss_stage1", "loss_stage4", "range_miss_stage2", "within_1pct", "abs_error", "lr"):
        assert key in records[-1]
    assert _records(run, "val") and (run / "curves.png").is_file()
    assert cv2.imread(str(run / "curves.png")) is not None
    saved = torch.load(run / "last.ckpt", weights_only=True)
    assert {"epoch", "model", "optimizer", "etmvs"} <= set(saved)
    assert len(saved["model"]) == 344 and "feature.conv0.0.conv.weight" in saved["model"]
    weights = run / "weights.ckpt"
    assert "optimizer" not in torch.load(weights, weights_only=True)
    assert weights.stat().st_size < 5 * 1024 * 1024


def test_nan_loss_stops_with_the_step_and_finite_weights(synth_mvsnet, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(TrainingError, match=r"at step \d+") as info:
        train(_config(synth_mvsnet, run, lr=1e30, log_every=1, max_steps=8))
    assert "nan_stop.ckpt" in str(info.value)
    saved = torch.load(run / "nan_stop.ckpt", weights_only=True)
    assert all(torch.isfinite(t).all() for t in saved["model"].values() if t.is_floating_point())
    assert _records(run, "stop")[0]["step"] >= 1


def test_resume_repeats_the_uninterrupted_run_exactly(synth_mvsnet, tmp_path):
    straight = train(_config(synth_mvsnet, tmp_path / "straight", max_steps=4))
    train(_config(synth_mvsnet, tmp_path / "split", max_steps=2))
    resumed = resume(tmp_path / "split", {"max_steps": 4})
    assert straight.steps == resumed.steps == 4
    a = torch.load(tmp_path / "straight" / "last.ckpt", weights_only=True)
    b = torch.load(tmp_path / "split" / "last.ckpt", weights_only=True)
    for name, value in a["model"].items():
        assert torch.equal(value, b["model"][name]), name
    assert [r["step"] for r in _records(tmp_path / "split", "start")] == [0, 2]
    with pytest.raises(InputError, match="--resume"):
        train(_config(synth_mvsnet, tmp_path / "split", max_steps=2))


def test_an_interrupted_run_saves_and_resumes_as_if_never_stopped(synth_mvsnet, tmp_path):
    def ctrl_c_at_step_2(info):
        if info.step == 2:
            raise KeyboardInterrupt

    straight = train(_config(synth_mvsnet, tmp_path / "straight", max_steps=4, log_every=1))
    stopped = train(_config(synth_mvsnet, tmp_path / "split", max_steps=4, log_every=1,
                            val_data=str(synth_mvsnet), val_batches=1), ctrl_c_at_step_2)
    assert (stopped.stopped, stopped.steps) == ("interrupted", 2)
    assert _records(tmp_path / "split", "stop") == [{"kind": "stop", "reason": "interrupted", "step": 2}]
    assert not _records(tmp_path / "split", "val")  # no validation delays the exit
    assert (tmp_path / "split" / "weights.ckpt").is_file()
    resumed = resume(tmp_path / "split")
    assert resumed.steps == straight.steps == 4
    a = torch.load(tmp_path / "straight" / "last.ckpt", weights_only=True)
    b = torch.load(tmp_path / "split" / "last.ckpt", weights_only=True)
    for name, value in a["model"].items():
        assert torch.equal(value, b["model"][name]), name


@pytest.mark.slow
def test_sigterm_stops_the_train_command_with_a_checkpoint(synth_mvsnet, tmp_path):
    script = _etmvs_script()
    run = tmp_path / "run"
    command = [str(script), "train", str(synth_mvsnet), "--out", str(run), "--image-size", "64x64", "--views", "3",
               "--batch-size", "1", "--max-steps", "100000", "--log-every", "1", "--workers", "0", "--device", "cpu"]
    process = subprocess.Popen(command, env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (run / "log.jsonl").is_file() or not _records(run, "train"):
            assert process.poll() is None and time.monotonic() < deadline, process.stdout.read()
            time.sleep(0.2)
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 130, output
    assert "interrupted" in output and "--resume" in output and "Traceback" not in output
    saved = torch.load(run / "last.ckpt", weights_only=True)
    assert saved["etmvs"]["step"] == _records(run, "stop")[0]["step"] >= 1


def test_fine_tuning_the_authors_checkpoint_lowers_the_loss(synth_mvsnet, fixtures_dir, tmp_path):
    from etmvs_cli.model import load_checkpoint
    from etmvs_cli.training.trainer import validate

    init = fixtures_dir / "model_dino_trained" / "model.ckpt"
    dataset = MVSTrainingDataset(MVSNetLayout(synth_mvsnet, None), FIXED)
    loader = torch.utils.data.DataLoader(dataset, batch_size=2)
    before = validate(load_checkpoint(init), loader, torch.device("cpu"), False, 3)
    run = tmp_path / "tune"
    train(_config(synth_mvsnet, run, init=str(init), max_steps=10, lr=2e-4, robust=False))
    after = validate(load_checkpoint(run / "weights.ckpt"), loader, torch.device("cpu"), False, 3)
    assert after["loss"] < before["loss"]


def test_an_init_checkpoint_that_does_not_fit_is_refused(synth_mvsnet, tmp_path):
    model = ETMVSNet()
    path = tmp_path / "odd.ckpt"
    save_checkpoint(path, model)
    content = torch.load(path, weights_only=True)
    content["model"]["feature.conv0.0.conv.weight"] = torch.zeros(4, 3, 3, 3)
    torch.save(content, path)
    with pytest.raises(CheckpointError, match=r"mis-shaped.*feature\.conv0\.0\.conv\.weight"):
        train(_config(synth_mvsnet, tmp_path / "run", init=str(path), max_steps=1))


@pytest.mark.parametrize("args, named", [(["--dataset", "dtu"], "Cameras/pair.txt"),
                                         (["--crop", "zoomed"], "zoomed"),
                                         (["--views", "1"], "views"),
                                         (["--ndepths", "16,8"], "--ndepths")])
def test_train_command_refuses_bad_settings_before_writing_a_run(synth_mvsnet, tmp_path, args, named):
    run = tmp_path / "r"
    result = CliRunner().invoke(app, ["train", str(synth_mvsnet), *args, "--out", str(run), "--device", "cpu"])
    assert result.exit_code == 1
    assert named in result.output and "Traceback" not in result.output
    assert not run.exists()


def test_training_runs_the_hypotheses_it_is_given(synth_mvsnet, tmp_path):
    authors = train(_config(synth_mvsnet, tmp_path / "authors", max_steps=1))
    more = train(_config(synth_mvsnet, tmp_path / "more", max_steps=1, ndepths=(16, 8, 4, 4)))
    recorded = json.loads((tmp_path / "more" / "config.json").read_text())
    assert recorded["ndepths"] == [16, 8, 4, 4]
    assert TrainConfig.from_json(recorded).ndepths == (16, 8, 4, 4)  # what --resume trains with
    assert math.isfinite(more.first_loss) and more.first_loss != pytest.approx(authors.first_loss)


@pytest.mark.slow
def test_two_process_gloo_ddp_run(synth_mvsnet, tmp_path):
    script = _etmvs_script()
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
               str(script), "train", str(synth_mvsnet), "--out", str(run), "--image-size", "64x64", "--views", "3",
               "--batch-size", "1", "--max-steps", "4", "--log-every", "2", "--workers", "0", "--device", "cpu",
               "--warmup-steps", "0"]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    start = _records(run, "start")[0]
    assert start["world_size"] == 2
    train_records = _records(run, "train")
    assert train_records[-1]["step"] == 4 and all(math.isfinite(r["loss"]) for r in train_records)
    saved = torch.load(run / "last.ckpt", weights_only=True)
    assert saved["etmvs"]["world_size"] == 2
    assert done.stderr.count("4 steps (") == 1  # only rank 0 reports


@pytest.mark.slow
def test_mixed_precision_steps_stay_finite(synth_mvsnet, tmp_path):
    result = train(_config(synth_mvsnet, tmp_path / "amp", amp=True, max_steps=2, log_every=1))
    assert math.isfinite(result.last_loss)


def test_train_command_runs_and_resumes(synth_mvsnet, tmp_path):
    run = tmp_path / "cli"
    common = ["--workers", "0", "--device", "cpu", "--log-every", "1"]
    first = CliRunner().invoke(app, ["train", str(synth_mvsnet), "--out", str(run), "--image-size", "64x64",
                                     "--views", "3", "--batch-size", "2", "--max-steps", "1", *common])
    assert first.exit_code == 0, first.output
    again = CliRunner().invoke(app, ["train", "--resume", str(run), "--max-steps", "2", "--log-every", "1"])
    assert again.exit_code == 0, again.output
    assert "2 steps" in again.output
    assert [r["step"] for r in _records(run, "train")] == [1, 2]
    # options not given again keep the run's own values
    assert [(r["device"], r["workers"]) for r in _records(run, "start")] == [("cpu", 0), ("cpu", 0)]
    assert json.loads((run / "config.json").read_text())["views"] == 3


def test_exported_weights_hold_the_model_and_the_card(tmp_path):
    from etmvs_cli.model import load_checkpoint
    from etmvs_cli.training.export import export_weights

    torch.manual_seed(1)
    model = ETMVSNet()
    source = tmp_path / "last.ckpt"
    save_checkpoint(source, model, epoch=3, optimizer={"state": {}, "param_groups": []}, etmvs={"config": {"data": "/x"}})
    dest = export_weights(source, tmp_path / "ship.ckpt", {"name": "test", "steps": 7})
    content = torch.load(dest, weights_only=True)
    assert set(content) == {"epoch", "model", "etmvs"} and content["etmvs"] == {"name": "test", "steps": 7}
    assert content["epoch"] == 3
    loaded = load_checkpoint(dest).state_dict()
    assert all(torch.equal(v, loaded[k]) for k, v in model.state_dict().items())
    broken = model.state_dict()
    broken["features.level0.0.conv.weight"] = torch.full_like(broken["features.level0.0.conv.weight"], float("nan"))
    model.load_state_dict(broken)
    save_checkpoint(source, model)
    with pytest.raises(CheckpointError, match=f"{source}: tensor .* non-finite"):
        export_weights(source, tmp_path / "bad.ckpt", {})


def test_averaged_weights_are_the_mean_of_the_sources(tmp_path):
    from etmvs_cli.model import load_checkpoint
    from etmvs_cli.training.export import average_weights

    sources, states = [], []
    for seed in (1, 2, 3):
        torch.manual_seed(seed)
        model = ETMVSNet()
        with torch.no_grad():  # batch-norm statistics and step counts differ between the sources too
            for buffer in model.buffers():
                if buffer.is_floating_point():
                    buffer.uniform_(0.5, 1.5)
                else:
                    buffer.fill_(100 * seed)
        states.append({k: v.clone() for k, v in model.state_dict().items()})
        sources.append(tmp_path / f"fine_tune_{seed}.ckpt")
        save_checkpoint(sources[-1], model, epoch=seed)
    dest = average_weights(sources, tmp_path / "soup.ckpt", {"name": "soup"})
    content = torch.load(dest, weights_only=True)
    assert content["epoch"] == 3 and content["etmvs"] == {"name": "soup"}
    averaged = load_checkpoint(dest).state_dict()
    floats = [k for k, v in averaged.items() if v.is_floating_point()]
    assert any("running_var" in k for k in floats) and any(k.endswith("weight") for k in floats)
    assert all(not torch.equal(states[0][k], states[1][k]) for k in floats if "running" in k or k.endswith("conv.weight"))
    for name in floats:
        expected = (states[0][name].double() + states[1][name].double() + states[2][name].double()) / 3
        torch.testing.assert_close(averaged[name], expected.float(), rtol=0, atol=1e-6)
    counts = [k for k, v in averaged.items() if not v.is_floating_point()]
    assert counts and all(int(averaged[k]) == 100 for k in counts)  # the first source's

    one = average_weights(sources[:1], tmp_path / "one.ckpt", {})
    assert all(torch.equal(v, states[0][k]) for k, v in load_checkpoint(one).state_dict().items())
    with pytest.raises(CheckpointError, match="no checkpoints to average"):
        average_weights([], tmp_path / "none.ckpt", {})
    missing = tmp_path / "missing.ckpt"
    with pytest.raises(CheckpointError, match=f"{missing}: no such checkpoint"):
        average_weights([sources[0], missing], tmp_path / "bad.ckpt", {})
    assert not (tmp_path / "bad.ckpt").exists()


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["casmvsnet", "casmvsnet+et"])
def test_casmvsnet_trains_with_its_authors_loss(synth_mvsnet, tmp_path, arch):
    """Three stages of depth targets, CasMVSNet's smooth L1 falling, and a checkpoint in its
    authors' layout that etmvs depth recognises."""
    from etmvs_cli.model.checkpoint import detect_architecture
    from etmvs_cli.training.loss import regression_loss
    from etmvs_cli.weights.record import Hypotheses

    authors = Hypotheses.authors(arch)
    config = _config(synth_mvsnet, tmp_path / "run", arch=arch, ndepths=authors.ndepths, depth_ratios=authors.depth_ratios,
                     max_steps=20, log_every=5, robust=False, epochs=10, val_data=str(synth_mvsnet), val_batches=1)
    result = train(config)
    assert result.last_loss < result.first_loss * 0.9
    records = _records(tmp_path / "run", "train")
    assert "loss_stage3" in records[-1] and "loss_stage4" not in records[-1]
    assert "range_miss_stage3" in records[-1]
    saved = torch.load(tmp_path / "run" / "weights.ckpt", weights_only=True)["model"]
    assert detect_architecture(saved) == arch and "cost_regularization.2.prob.weight" in saved
    # the loss is the authors': 0.5, 1 and 2 times each stage's smooth L1 over the valid pixels
    depth = [torch.full((1, 2, 2), 10.0), torch.full((1, 4, 4), 10.0), torch.full((1, 8, 8), 10.0)]
    outputs = [type("Out", (), {"depth": d + 0.5 * (s + 1)})() for s, d in enumerate(depth)]
    masks = [torch.ones_like(d) for d in depth]
    total, per_stage = regression_loss(outputs, depth, masks)
    expected = [0.5 * 0.5 ** 2, 1.0 - 0.5, 1.5 - 0.5]  # smooth L1: x^2/2 below 1, |x| - 1/2 above
    assert [float(v) for v in per_stage] == pytest.approx(expected)
    assert float(total) == pytest.approx(0.5 * expected[0] + expected[1] + 2 * expected[2])
