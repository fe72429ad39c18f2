"""The network outside PyTorch: the graph, its ONNX export, ONNX Runtime and OpenVINO, each
against the reference fixtures at the tolerances of FIXTURES.md, and their one-line errors."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cli_helpers import assert_one_line_error, run_cli
from etmvs_cli.backends.onnx_export import cached_graph, read_graph_info
from etmvs_cli.backends.runtimes import GRAPH_BACKENDS, open_graph
from etmvs_cli.errors import InputError
from etmvs_cli.io.mvsnet import read_pfm
from etmvs_cli.model import load_checkpoint
from etmvs_cli.model.graph import INPUT_NAMES, EpipolarIndex, ETMVSNetGraph, graph_inputs
from etmvs_cli.model.inference import prepare_for_inference
from etmvs_cli.weights.record import Hypotheses

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def checkpoint(fixtures_dir) -> Path:
    return fixtures_dir / "model_dino_trained" / "model.ckpt"


@pytest.fixture(scope="module")
def reference(fixtures_dir):
    return np.load(fixtures_dir / "model_dino_trained" / "io.npz")


@pytest.fixture(scope="module")
def reference_inputs(reference) -> dict[str, np.ndarray]:
    projections = [reference[f"proj_matrices_stage{s}"] for s in range(1, 5)]
    depths = reference["depth_values"]
    return graph_inputs(reference["imgs"], projections, float(depths[0]), float(depths[-1]))


@pytest.fixture(scope="module")
def graph_cache(tmp_path_factory, checkpoint):
    """A cache folder holding the fixture checkpoint's graph, exported once for the module."""
    cache = tmp_path_factory.mktemp("etmvs_cache")
    patch = pytest.MonkeyPatch()
    patch.setenv("ETMVS_CACHE", str(cache))
    path = cached_graph(checkpoint, Hypotheses())
    yield cache, path
    patch.undo()


def assert_matches_reference(depth, confidence, probability1, reference):
    """FIXTURES.md's agreement: stage-1 probabilities within 1e-4, the final depth equal
    (relative difference < 1e-4) and the final confidence within 1e-3 on 99.5 % of pixels, and
    each earlier stage's confidence too."""
    assert np.abs(probability1 - reference["stage1_attn_weight"]).max() < 1e-4
    expected = reference["stage4_depth"]
    assert depth.shape == expected.shape
    assert (np.abs(depth - expected) <= 1e-4 * np.abs(expected)).mean() >= 0.995
    for stage in range(4):
        close = np.abs(confidence[stage] - reference[f"stage{stage + 1}_photometric_confidence"]) <= 1e-3
        assert close.mean() >= 0.995, stage


def test_packed_lines_are_the_reference_label_maps(reference_inputs, reference):
    """Unpacking the graph's index inputs gives back the reference's line labels: the same
    pixels grouped into the same lines, for every source view."""
    flags = reference["flag"]  # (S, 2, h, w)
    num_sources, _, h, w = flags.shape
    ref_index, src_index = reference_inputs["ref_index"], reference_inputs["src_index"]
    scatter = reference_inputs["scatter_index"].reshape(num_sources, -1)
    for view in range(num_sources):
        ref_labels, src_labels = flags[view, 0].reshape(-1), flags[view, 1].reshape(-1)
        common = np.intersect1d(ref_labels[ref_labels != 0], src_labels[src_labels != 0])
        on_lines = np.isin(src_labels, common)
        assert np.array_equal(scatter[view] < src_index.size, on_lines)
        lines = scatter[view][on_lines] // src_index.shape[1]
        for line in np.unique(lines):
            src_pixels = src_index[line][src_index[line] < num_sources * h * w] - view * h * w
            ref_pixels = ref_index[line][ref_index[line] < h * w]
            label = src_labels[src_pixels[0]]
            assert np.array_equal(np.sort(src_pixels), np.flatnonzero(src_labels == label))
            assert np.array_equal(np.sort(ref_pixels), np.flatnonzero(ref_labels == label))


def test_no_common_line_leaves_a_source_unchanged():
    """A pair with at most one common line gets no line, as the network leaves it alone; with no
    line at all a dummy one that nothing scatters from keeps the sequences non-empty."""
    empty = torch.zeros((1, 6, 8), dtype=torch.int64)
    one = torch.ones((1, 6, 8), dtype=torch.int64)
    index = EpipolarIndex.pack([(empty, one), (one, one)])
    assert index.ref_index.shape == (1, 1) and index.src_index.shape == (1, 1)
    assert (index.scatter_index == index.src_index.size).all()


def test_graph_in_pytorch_matches_the_reference(checkpoint, reference_inputs, reference):
    graph = ETMVSNetGraph(prepare_for_inference(load_checkpoint(checkpoint))).eval()
    with torch.enable_grad():
        outputs = graph(*(torch.from_numpy(reference_inputs[name]) for name in INPUT_NAMES))
    assert_matches_reference(*(out.numpy() for out in outputs), reference)


@pytest.mark.parametrize("backend", GRAPH_BACKENDS)
def test_backend_matches_the_reference(backend, graph_cache, reference_inputs, reference):
    out = open_graph(backend, graph_cache[1]).run(reference_inputs)
    assert_matches_reference(out.depth, out.confidence, out.probability1, reference)


@pytest.mark.parametrize("backend", GRAPH_BACKENDS)
def test_backend_on_two_views_and_another_size(backend, graph_cache, checkpoint, reference):
    """The graph was traced on 3 views of 128 x 192; 2 views of 320 x 192 run too, and agree
    with PyTorch's network."""
    images = reference["imgs"][:2, :, :192, :320].copy()
    projections = [reference[f"proj_matrices_stage{s}"][:2] for s in range(1, 5)]
    depths = reference["depth_values"]
    out = open_graph(backend, graph_cache[1]).run(graph_inputs(images, projections, float(depths[0]),
                                                               float(depths[-1])))
    network = prepare_for_inference(load_checkpoint(checkpoint))
    with torch.inference_mode():
        stacks = [torch.from_numpy(p).unsqueeze(0) for p in projections]
        expected = network(torch.from_numpy(images).unsqueeze(0), stacks, torch.tensor(depths[:1]),
                           torch.tensor(depths[-1:]))[-1].depth[0].numpy()
    assert out.depth.shape == (192, 320)
    assert (np.abs(out.depth - expected) <= 1e-4 * expected).mean() >= 0.995


def test_graph_metadata_carries_the_card(graph_cache, checkpoint):
    from etmvs_cli.backends.onnx_export import file_sha256

    info = read_graph_info(graph_cache[1])
    assert info.hypotheses == Hypotheses()
    assert info.source_sha256 == file_sha256(checkpoint)


@pytest.mark.parametrize("backend", GRAPH_BACKENDS)
def test_depth_command_with_a_backend(backend, graph_cache, checkpoint, fixtures_dir, tmp_path, monkeypatch):
    """``etmvs depth --backend B`` with the checkpoint (its graph from the cache, no export)
    writes the reference's depth and confidence, as the torch backend does."""
    monkeypatch.setenv("ETMVS_CACHE", str(graph_cache[0]))
    out = tmp_path / backend
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", out, "--weights", checkpoint, "--backend",
                     backend, "--num-views", "5", "--max-width", "576", "--max-height", "448", "--views", "0",
                     "--device", "cpu")
    assert result.exit_code == 0, result.output
    assert "exporting" not in result.output
    reference = np.load(fixtures_dir / "model_dino_trained" / "io.npz")
    depth = read_pfm(out / "depth_est" / "00000000.pfm")
    confidence = read_pfm(out / "confidence" / "00000000.pfm")
    assert (np.abs(depth - reference["stage4_depth"]) <= 1e-4 * reference["stage4_depth"]).mean() >= 0.995
    assert (np.abs(confidence - reference["stage4_photometric_confidence"]) <= 1e-3).mean() >= 0.995
    for sub in ("cams/00000000_cam.txt", "images/00000000.jpg", "preview/00000000.png", "weights.json"):
        assert (out / sub).is_file()


def test_depth_command_runs_an_exported_graph(graph_cache, fixtures_dir, tmp_path):
    """``--weights model.onnx``: the graph itself, with auto picking an ONNX backend; asking
    for other hypotheses than the graph's, or for torch, is refused."""
    graph = tmp_path / "model.onnx"
    shutil.copyfile(graph_cache[1], graph)
    common = [fixtures_dir / "scene_dino", "--weights", graph, "--num-views", "3", "--max-width", "320",
              "--max-height", "256", "--views", "0", "--device", "cpu"]
    result = run_cli("depth", *common[:1], "--out", tmp_path / "out", *common[1:], "--backend", "auto")
    assert result.exit_code == 0, result.output
    assert read_pfm(tmp_path / "out" / "depth_est" / "00000000.pfm").shape == (192, 320)
    refused = run_cli("depth", *common[:1], "--out", tmp_path / "other", *common[1:], "--backend", "onnxruntime",
                      "--ndepths", "16,8,4,4")
    assert_one_line_error(refused, "model.onnx", "--ndepths")
    torch_refused = run_cli("depth", *common[:1], "--out", tmp_path / "other", *common[1:])
    assert_one_line_error(torch_refused, "model.onnx", "onnxruntime or openvino")


def test_an_onnx_file_of_another_model(fixtures_dir, tmp_path):
    import onnx
    from onnx import TensorProto, helper

    value = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    other = helper.make_model(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "other", [value],
                                                [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])]))
    path = tmp_path / "other.onnx"
    onnx.save(other, str(path))
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", tmp_path / "out", "--weights", path,
                     "--backend", "onnxruntime", "--views", "0")
    assert_one_line_error(result, "other.onnx", "not an ET-MVSNet graph")
    (tmp_path / "text.onnx").write_text("not protobuf")
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", tmp_path / "out", "--weights",
                     tmp_path / "text.onnx", "--backend", "onnxruntime", "--views", "0")
    assert_one_line_error(result, "text.onnx")
    assert not (tmp_path / "out" / "depth_est").exists()


@pytest.mark.parametrize("backend", GRAPH_BACKENDS)
def test_an_opset_the_runtime_cannot_run(backend, graph_cache, fixtures_dir, tmp_path):
    import onnx

    model = onnx.load(str(graph_cache[1]))
    for entry in model.opset_import:
        if entry.domain in ("", "ai.onnx"):
            entry.version = 99
    path = tmp_path / "future.onnx"
    onnx.save(model, str(path))
    with pytest.raises(InputError, match="cannot run this graph"):
        open_graph(backend, path)
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", tmp_path / "out", "--weights", path,
                     "--backend", backend, "--views", "0", "--device", "cpu")
    assert_one_line_error(result, "future.onnx", "cannot run this graph")


def test_a_backend_that_is_not_installed(fixtures_dir, checkpoint, tmp_path):
    """With openvino's package unimportable (a folder of that name first on the path whose
    import fails, as a broken or absent install does), --backend openvino says what to install,
    and auto falls back to another backend."""
    shadow = tmp_path / "shadow" / "openvino"
    shadow.mkdir(parents=True)
    (shadow / "__init__.py").write_text("raise ImportError('openvino is not installed here')\n")
    code = ("import sys\nfrom etmvs_cli.cli import main\n"
            f"sys.argv = ['etmvs', 'depth', {str(fixtures_dir / 'scene_dino')!r}, '--out', {str(tmp_path / 'out')!r},"
            f" '--weights', {str(checkpoint)!r}, '--views', '0', '--backend', 'openvino', '--device', 'cpu']\n"
            "main()\n")
    env = {"PYTHONPATH": str(tmp_path / "shadow"), "PATH": "/usr/bin:/bin"}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                            env={**__import__("os").environ, **env})
    assert result.returncode != 0
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "etmvs[openvino]" in errors[0], result.stderr
    assert "Traceback" not in result.stderr
    from etmvs_cli.backends.runtimes import resolve_backend

    sys.path.insert(0, str(tmp_path / "shadow"))
    saved = sys.modules.pop("openvino", None)
    try:
        assert resolve_backend("auto", "cpu") == "torch"
    finally:
        sys.path.remove(str(tmp_path / "shadow"))
        sys.modules.pop("openvino", None)
        if saved is not None:
            sys.modules["openvino"] = saved


def test_export_refuses_casmvsnet(tmp_path):
    from etmvs_cli.backends.onnx_export import export_onnx
    from etmvs_cli.model import CasMVSNet, save_checkpoint

    path = tmp_path / "cas.ckpt"
    save_checkpoint(path, CasMVSNet())
    with pytest.raises(InputError, match="CasMVSNet"):
        export_onnx(path, tmp_path / "cas.onnx")
    assert not (tmp_path / "cas.onnx").exists()
    result = run_cli("export", path, "--onnx", tmp_path / "cas.onnx")
    assert_one_line_error(result, "cas.ckpt", "--backend torch")


def test_rounded_line_sizes_run_the_same(graph_cache, reference_inputs, reference):
    """Line counts and lengths rounded up to 64 (what OpenVINO's per-shape compilation is fed):
    the shapes are multiples of 64, and onnxruntime gives the reference's maps from them."""
    projections = [reference[f"proj_matrices_stage{s}"] for s in range(1, 5)]
    depths = reference["depth_values"]
    rounded = graph_inputs(reference["imgs"], projections, float(depths[0]), float(depths[-1]), line_round_to=64)
    for name in ("ref_index", "src_index"):
        assert all(size % 64 == 0 for size in rounded[name].shape)
        assert rounded[name].shape[0] >= reference_inputs[name].shape[0]
    out = open_graph("onnxruntime", graph_cache[1]).run(rounded)
    assert_matches_reference(out.depth, out.confidence, out.probability1, reference)
