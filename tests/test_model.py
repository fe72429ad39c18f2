"""ET-MVSNet against the reference fixture, checkpoint handling, and training-mode gradients."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from etmvs_cli.errors import CheckpointError, InputError
from etmvs_cli.geometry.cameras import stage_projections
from etmvs_cli.model import ETMVSNet, StageOutput, load_checkpoint, save_checkpoint
from etmvs_cli.model.epipolar_transformer import EpipolarTransformer, LineLayout, sine_position_encoding

LAYOUT_FILE = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "state_dict_layout.txt"


# --------------------------------------------------------------------------- fixture forward

@pytest.fixture(scope="module")
def trained(fixtures_dir):
    folder = fixtures_dir / "model_dino_trained"
    return folder / "model.ckpt", dict(np.load(folder / "io.npz"))


@pytest.fixture(scope="module")
def fixture_inputs(trained):
    _, io = trained
    images = torch.from_numpy(io["imgs"])[None]
    proj = [torch.from_numpy(io[f"proj_matrices_stage{s}"])[None] for s in range(1, 5)]
    planes = torch.from_numpy(io["depth_values"])
    return images, proj, planes[:1], planes[-1:]


@pytest.fixture(scope="module")
def fixture_outputs(trained, fixture_inputs):
    """One forward pass of the fixture (labels computed by the model itself), in eval mode."""
    ckpt, _ = trained
    model = load_checkpoint(ckpt)
    with torch.inference_mode():
        return model(*fixture_inputs)


@pytest.mark.slow
def test_fixture_stage1_exact(trained, fixture_outputs):
    _, io = trained
    first = fixture_outputs[0]
    assert isinstance(first, StageOutput)
    np.testing.assert_array_equal(first.hypotheses[0].numpy(), io["stage1_hypo_depth"])
    np.testing.assert_array_equal(first.depth[0].numpy(), io["stage1_depth"])
    np.testing.assert_allclose(first.probability[0].numpy(), io["stage1_attn_weight"], rtol=0, atol=1e-4)


@pytest.fixture(scope="module")
def folded_outputs(trained, fixture_inputs):
    """The same forward pass by the network as ``etmvs depth`` runs it (batch norm folded)."""
    from etmvs_cli.model.inference import prepare_for_inference

    ckpt, _ = trained
    model = prepare_for_inference(load_checkpoint(ckpt))
    with torch.inference_mode():
        return model(*fixture_inputs)


@pytest.mark.slow
def test_fixture_every_stage_depth_and_confidence(trained, fixture_outputs):
    _assert_every_stage_matches(trained, fixture_outputs)


@pytest.mark.slow
def test_fixture_every_stage_with_batch_norm_folded(trained, folded_outputs):
    _assert_every_stage_matches(trained, folded_outputs)
    np.testing.assert_allclose(folded_outputs[0].probability[0].numpy(), trained[1]["stage1_attn_weight"],
                               rtol=0, atol=1e-4)


def _assert_every_stage_matches(trained, fixture_outputs):
    """FIXTURES.md's tolerances: every stage's depth within 1e-4 relative on 99.5% of pixels, ..."""
    _, io = trained
    height, width = io["imgs"].shape[-2:]
    for stage, out in enumerate(fixture_outputs, start=1):
        expected = io[f"stage{stage}_depth"]
        assert out.depth.shape == (1,) + expected.shape
        assert out.confidence.shape == (1, height, width)
        relative = np.abs(out.depth[0].numpy() - expected) / np.abs(expected)
        assert np.mean(relative < 1e-4) >= 0.995, f"stage {stage}"
    confidence = fixture_outputs[-1].confidence[0].numpy()
    assert np.mean(np.abs(confidence - io["stage4_photometric_confidence"]) < 1e-3) >= 0.995
    np.testing.assert_allclose(fixture_outputs[1].hypotheses[0].numpy(), io["stage2_hypo_depth"], rtol=1e-5)


def test_labels_computed_like_the_reference(trained, fixture_inputs):
    from etmvs_cli.model.etmvsnet import compute_epipolar_labels

    _, io = trained
    proj1 = fixture_inputs[1][0]
    labels = compute_epipolar_labels(proj1, io["flag"].shape[-2], io["flag"].shape[-1])
    assert len(labels) == io["flag"].shape[0]
    for view, (ref, src) in enumerate(labels):
        np.testing.assert_array_equal(ref[0].numpy(), io["flag"][view, 0])
        np.testing.assert_array_equal(src[0].numpy(), io["flag"][view, 1])


# --------------------------------------------------------------------------- epipolar transformer parts

def test_position_encoding_formula():
    pos = sine_position_encoding(64, 3, 5).double()
    y, x, j = 2, 4, 5  # 0-based pixel (row 2, column 4) -> 1-based 3 and 5
    dim = 10000 ** (2 * (j // 2) / 32)
    assert pos.shape == (64, 3, 5)
    assert pos[j, y, x] == pytest.approx(np.cos((y + 1) / dim), abs=1e-6)  # odd j: cos of the row
    assert pos[32 + j - 1, y, x] == pytest.approx(np.sin((x + 1) / dim), abs=1e-6)  # even j: sin of the column


def test_line_layout_matches_a_plain_loop():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 5, size=(6, 7))
    common = torch.tensor([1, 3, 4])
    values = torch.arange(2 * 42, dtype=torch.float32).reshape(2, 42)
    layout = LineLayout.build(torch.from_numpy(labels).reshape(-1), common)
    seq = layout.gather(values, 3)  # (L, N, C)
    mask = layout.padding_mask(3)
    flat = labels.reshape(-1)
    lengths = [int(np.sum(flat == v)) for v in (1, 3, 4)]
    assert seq.shape == (max(lengths), 3, 2)
    for line, v in enumerate((1, 3, 4)):
        pixels = np.flatnonzero(flat == v)  # row-major order
        np.testing.assert_array_equal(seq[: len(pixels), line, :].numpy(), values[:, pixels].T.numpy())
        assert not mask[line, : len(pixels)].any() and mask[line, len(pixels):].all()
        assert (seq[len(pixels):, line] == 0).all()
    back = layout.scatter(seq, 42)
    on_lines = np.isin(flat, [1, 3, 4])
    np.testing.assert_array_equal(back[:, on_lines].numpy(), values[:, on_lines].numpy())
    assert (back[:, ~on_lines] == 0).all()


def test_transformer_leaves_pairs_with_one_common_line_unchanged():
    torch.manual_seed(0)
    et = EpipolarTransformer(64).eval()
    ref, src = torch.randn(2, 64, 4, 6), torch.randn(2, 64, 4, 6)
    ref_labels = torch.zeros(2, 4, 6, dtype=torch.long)
    src_labels = torch.zeros(2, 4, 6, dtype=torch.long)
    ref_labels[:, 0], src_labels[:, 1] = 1, 1  # one common line only
    src_labels[1, 2] = 2                          # label 2 only in the source: not common
    ref_labels[0, 3], src_labels[0, 3] = 2, 2     # item 0 has two common lines
    with torch.no_grad():
        out = et(ref, src, ref_labels, src_labels)
    assert torch.equal(out[1], src[1])
    assert not torch.equal(out[0], src[0])


# --------------------------------------------------------------------------- checkpoints

def _layout() -> list[tuple[str, tuple[int, ...]]]:
    if not LAYOUT_FILE.is_file():
        pytest.skip("state_dict_layout.txt is absent")
    rows = []
    for line in LAYOUT_FILE.read_text().splitlines():
        name, shape, _ = line.split("\t")
        rows.append((name, tuple(int(n) for n in shape.strip("()").split(",") if n.strip())))
    return rows


@pytest.fixture(scope="module")
def reference_state(trained):
    ckpt, _ = trained
    return torch.load(ckpt, map_location="cpu", weights_only=True)["model"]


def _assert_weights_equal(model: ETMVSNet, state: dict) -> None:
    # spot checks written out by hand, independent of the name table
    pairs = {
        "feature.conv0.0.conv.weight": model.features.level0[0].conv.weight,
        "feature.conv3.2.bn.running_var": model.features.level3[2].bn.running_var,
        "feature.inner3.bias": model.features.lateral0.bias,
        "feature.out1.weight": model.features.output3.weight,
        "feature.la.weight": model.features.epipolar_transformer.local_augmentation.weight,
        "feature.res.weight": model.features.epipolar_transformer.residual.weight,
        "feature.epipolar_encoder.encoder.layers.0.cea.in_proj_weight":
            model.features.epipolar_transformer.attention_layer.cross_attention.in_proj_weight,
        "feature.epipolar_encoder.encoder.layers.0.norm3.bias":
            model.features.epipolar_transformer.attention_layer.norm_feedforward.bias,
        "feature.epipolar_encoder.encoder.layers.0.linear2.weight":
            model.features.epipolar_transformer.attention_layer.feedforward_out.weight,
        "reg.2.conv0.conv.weight": model.regularizers[2].in_block.conv.weight,
        "reg.3.conv9.1.running_mean": model.regularizers[3].up1.bn.running_mean,
        "reg.1.conv11.0.weight": model.regularizers[1].up0.conv.weight,
        "reg.0.prob.bias": model.regularizers[0].probability.bias,
    }
    for name, tensor in pairs.items():
        assert torch.equal(tensor, state[name]), name


def test_model_layout_is_the_authors(reference_state):
    layout = _layout()
    assert len(layout) == 344
    assert [(n, tuple(t.shape)) for n, t in reference_state.items()] == layout
    model = ETMVSNet()
    assert sum(p.numel() for p in model.parameters()) == 1_091_516
    assert len(model.state_dict()) == 344


@pytest.mark.parametrize("form", ["wrapped", "bare", "module_prefix"])
def test_load_checkpoint_forms(reference_state, form):
    state = dict(reference_state)
    if form == "wrapped":
        content = {"epoch": 3, "model": state}
    elif form == "bare":
        content = state
    else:
        content = {"model": {"module." + k: v for k, v in state.items()}}
    model = load_checkpoint(content)
    assert not model.training
    _assert_weights_equal(model, reference_state)


def test_load_checkpoint_file(trained, reference_state):
    ckpt, _ = trained
    _assert_weights_equal(load_checkpoint(ckpt), reference_state)


def test_misfitting_checkpoint_lists_the_tensors(reference_state):
    state = dict(reference_state)
    del state["reg.1.conv4.bn.running_var"]
    state["feature.extra.weight"] = torch.zeros(3)
    state["feature.out2.weight"] = torch.zeros(16, 64, 3, 3)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint({"model": state})
    message = str(info.value)
    assert "missing" in message and "reg.1.conv4.bn.running_var" in message
    assert "unexpected" in message and "feature.extra.weight" in message
    assert "mis-shaped" in message and "feature.out2.weight" in message


def test_not_a_checkpoint(tmp_path):
    bogus = tmp_path / "weights.ckpt"
    bogus.write_text("this is no checkpoint\n")
    with pytest.raises(CheckpointError, match="weights.ckpt"):
        load_checkpoint(bogus)
    with pytest.raises(CheckpointError, match="absent.ckpt"):
        load_checkpoint(tmp_path / "absent.ckpt")
    no_model = tmp_path / "other.pt"
    torch.save({"epoch": 1, "optimizer": {"lr": 0.1}}, no_model)
    with pytest.raises(CheckpointError, match="other.pt"):
        load_checkpoint(no_model)


def test_save_then_load_round_trip(tmp_path, reference_state):
    model = load_checkpoint({"model": reference_state})
    path = tmp_path / "sub" / "saved.ckpt"
    save_checkpoint(path, model, epoch=7, note="x")
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert raw["epoch"] == 7 and raw["note"] == "x"
    assert [(n, tuple(t.shape)) for n, t in raw["model"].items()] == [(n, tuple(t.shape)) for n, t in
                                                                     reference_state.items()]
    for name, tensor in reference_state.items():
        assert torch.equal(raw["model"][name], tensor), name
    _assert_weights_equal(load_checkpoint(path), reference_state)


# --------------------------------------------------------------------------- training mode and inputs

def _toy_batch(height: int = 128, width: int = 128, views: int = 2):
    """Random images and a plausible camera rig: reference at the origin, sources shifted sideways."""
    torch.manual_seed(0)
    images = torch.rand(1, views, 3, height, width)
    intrinsic = np.array([[100.0, 0, width / 2], [0, 100.0, height / 2], [0, 0, 1]], dtype=np.float32)
    extrinsics = np.stack([np.eye(4, dtype=np.float32) for _ in range(views)])
    for v in range(1, views):
        extrinsics[v, 0, 3] = -0.1 * v
    stages = stage_projections(extrinsics, np.stack([intrinsic] * views))
    proj = [torch.from_numpy(s)[None] for s in stages]
    return images, proj, torch.tensor([1.0]), torch.tensor([3.0])


def _row_labels(views: int, height: int, width: int):
    """Labels of a rectified rig: line r+1 is image row r in both views."""
    rows = torch.arange(1, height + 1).reshape(1, height, 1).expand(1, height, width).clone()
    return [(rows, rows.clone()) for _ in range(views - 1)]


def test_training_forward_backward_gives_finite_gradients():
    images, proj, dmin, dmax = _toy_batch()
    model = ETMVSNet().train()
    outputs = model(images, proj, dmin, dmax, epipolar_labels=_row_labels(2, 16, 16))
    loss = sum(-torch.log(out.probability[:, 0] + 1e-6).mean() for out in outputs)
    loss.backward()
    for name, param in model.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
    et = model.features.epipolar_transformer
    assert et.attention_layer.self_attention.in_proj_weight.grad.abs().sum() > 0
    assert et.residual.weight.grad.abs().sum() > 0
    assert [tuple(o.depth.shape) for o in outputs] == [(1, 16, 16), (1, 32, 32), (1, 64, 64), (1, 128, 128)]
    assert [tuple(o.probability.shape) for o in outputs] == [(1, 8, 16, 16), (1, 8, 32, 32),
                                                             (1, 4, 64, 64), (1, 4, 128, 128)]


def test_eval_forward_without_transformer_is_deterministic_and_consistent():
    images, proj, dmin, dmax = _toy_batch(64, 128, views=3)
    model = ETMVSNet(use_epipolar_transformer=False).eval()
    with torch.inference_mode():
        first = model(images, proj, dmin, dmax)
        second = model(images, proj, dmin, dmax)
    assert ((first[0].depth >= 1.0 - 1e-5) & (first[0].depth <= 3.0 + 1e-5)).all()
    for a, b in zip(first, second):
        assert torch.equal(a.depth, b.depth)
        assert a.confidence.shape == (1, 64, 128)
        assert torch.allclose(a.probability.sum(1), torch.ones(1), atol=1e-5)
        best = a.probability.argmax(1, keepdim=True)
        assert torch.equal(a.depth, a.hypotheses.gather(1, best).squeeze(1))
    assert torch.equal(first[-1].confidence, first[-1].probability.max(1)[0])


def _plain_and_lean(reference_state, lean_model=None):
    images, proj, dmin, dmax = _toy_batch(128, 192, views=3)
    model = load_checkpoint({"model": reference_state})
    labels = _row_labels(3, 16, 24)
    with torch.enable_grad():
        plain = model(images, proj, dmin, dmax, epipolar_labels=labels)
    with torch.inference_mode():
        lean = (lean_model or model)(images, proj, dmin, dmax, epipolar_labels=labels)
    return plain, lean


def test_chunked_inference_is_bit_identical_to_unchunked_inference(monkeypatch, reference_state):
    """Warping in chunks of planes and oneDNN convolutions in slabs give the bits of the same
    inference path run on whole tensors."""
    from etmvs_cli.model import cost_volume, regularizer

    monkeypatch.setattr(regularizer, "SLAB_BYTES", 1 << 40)
    monkeypatch.setattr(cost_volume, "WARP_BUDGET_BYTES", 1 << 40)
    _, whole = _plain_and_lean(reference_state)
    monkeypatch.setattr(regularizer, "SLAB_BYTES", 4096)
    monkeypatch.setattr(cost_volume, "WARP_BUDGET_BYTES", 4096)
    _, chunked = _plain_and_lean(reference_state)
    for a, b in zip(whole, chunked):
        assert torch.equal(a.depth, b.depth)
        assert torch.equal(a.probability, b.probability)
        assert torch.equal(a.confidence, b.confidence)


@pytest.mark.parametrize("folded", [False, True], ids=["eval", "batch-norm-folded"])
def test_inference_stays_within_rounding_of_the_plain_path(monkeypatch, reference_state, folded):
    """The inference kernels (oneDNN, channel products, 1-row GEMM slabs, the full-resolution
    FPN level tap by tap) and batch norm folded into the convolutions only move probabilities
    by float rounding."""
    from etmvs_cli.model import cost_volume, regularizer
    from etmvs_cli.model.inference import prepare_for_inference

    monkeypatch.setattr(regularizer, "COLUMN_BUDGET_BYTES", 4096)
    monkeypatch.setattr(regularizer, "SLAB_BYTES", 4096)
    monkeypatch.setattr(cost_volume, "WARP_BUDGET_BYTES", 4096)
    lean_model = prepare_for_inference(load_checkpoint({"model": reference_state})) if folded else None
    plain, lean = _plain_and_lean(reference_state, lean_model)
    for a, b in zip(plain, lean):
        assert torch.allclose(a.probability, b.probability, rtol=0, atol=1e-5)
        assert torch.eq(a.depth, b.depth).float().mean() >= 0.99


def test_batch_items_are_independent(reference_state):
    """A batch of two scenes (own cameras, own line labels) gives each scene's own result."""
    first, proj_a, dmin, dmax = _toy_batch(64, 128, views=3)
    second = torch.rand_like(first)
    proj_b = [p.clone() for p in proj_a]
    for p in proj_b:
        p[:, 2, 0, 0, 3] += 0.05  # the second scene's last source sits elsewhere
    model = load_checkpoint({"model": reference_state})
    with torch.inference_mode():
        single = [model(img, prj, dmin, dmax) for img, prj in ((first, proj_a), (second, proj_b))]
        both = model(torch.cat([first, second]), [torch.cat([a, b]) for a, b in zip(proj_a, proj_b)],
                     dmin.repeat(2), dmax.repeat(2))
    for item, outputs in enumerate(single):
        for alone, batched in zip(outputs, both):
            assert torch.allclose(alone.probability[0], batched.probability[item], rtol=0, atol=1e-5)
            assert torch.eq(alone.depth[0], batched.depth[item]).float().mean() >= 0.99


def test_bad_input_shapes_are_refused():
    images, proj, dmin, dmax = _toy_batch()
    model = ETMVSNet().eval()
    with pytest.raises(InputError, match="multiples of 64"):
        model(images[..., :100], proj, dmin, dmax)
    with pytest.raises(InputError, match="proj_matrices"):
        model(images, proj[:3], dmin, dmax)
