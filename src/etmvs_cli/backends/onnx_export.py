"""ET-MVSNet weights as an ONNX file: :class:`etmvs_cli.model.graph.ETMVSNetGraph` exported with
dynamic views, height and width, the weights' card carried in its metadata.

The file is one ``.onnx`` (weights embedded, about 4 MB). Its metadata (``metadata_props``):

    etmvs.graph       the graph's version (GRAPH_VERSION); a file without it is not ours
    etmvs.card        the checkpoint's card, JSON (name, recommended hypotheses, fusion threshold)
    etmvs.hypotheses  the hypotheses fixed in the graph, JSON {"ndepths": [...], "depth_ratios": [...]}
    etmvs.source      the SHA-256 of the checkpoint it was exported from
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager, redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path
from etmvs_cli.weights.record import Hypotheses

#: Changes whenever the graph's inputs, outputs or computation change, so that cached files of
#: an older graph are not reused.
GRAPH_VERSION = "1"
#: The ONNX operator set the graph is written in (GridSample 2D needs 16 or more).
OPSET = 18
ONNX_EXTRA_HINT = "pip install 'etmvs[onnx]'"


@dataclass(frozen=True)
class GraphInfo:
    """What an exported graph's metadata says."""

    path: Path
    hypotheses: Hypotheses
    card: dict
    source_sha256: str


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def sample_view_set() -> tuple[np.ndarray, list[np.ndarray], float, float]:
    """A synthetic view set to trace and check the graph with: 3 views of 128 x 192 from cameras
    on a line, whose epipolar lines give every dynamic size a value above 1 (sizes 0 and 1
    would be fixed in the graph). Returns images (3, 3, 128, 192), the 4 stages' projection
    stacks (3, 2, 4, 4), and the depth range."""
    from etmvs_cli.geometry.cameras import stage_projections

    rng = np.random.default_rng(0)
    num_views, height, width = 3, 128, 192
    intrinsic = np.array([[160.0, 0, width / 2], [0, 160.0, height / 2], [0, 0, 1]], dtype=np.float32)
    extrinsics = np.tile(np.eye(4, dtype=np.float32), (num_views, 1, 1))
    for view in range(num_views):
        extrinsics[view, :3, 3] = (-0.2 * view, 0.05 * view, 0.02 * view)
    projections = stage_projections(extrinsics, np.tile(intrinsic, (num_views, 1, 1)))
    images = rng.random((num_views, 3, height, width), dtype=np.float32)
    return images, projections, 2.0, 6.0


def sample_inputs() -> dict[str, np.ndarray]:
    """:func:`etmvs_cli.model.graph.graph_inputs` of :func:`sample_view_set`."""
    from etmvs_cli.model.graph import graph_inputs

    return graph_inputs(*sample_view_set())


def export_onnx(checkpoint: str | Path, out: str | Path, hypotheses: Hypotheses | None = None) -> GraphInfo:
    """Write the ONNX graph of an ET-MVSNet ``checkpoint`` to ``out`` (atomically).

    Args:
        hypotheses: fixed in the graph; None: what the checkpoint's card recommends, else the
            authors' DTU setting.

    Raises:
        InputError: the checkpoint is not ET-MVSNet's, or the exporter's packages are missing.
        CheckpointError: the file is not a checkpoint, or its tensors do not fit.
    """
    import torch

    from etmvs_cli.model import ETMVSNet, load_checkpoint
    from etmvs_cli.model.checkpoint import checkpoint_architecture, read_checkpoint_file
    from etmvs_cli.model.graph import INPUT_NAMES, OUTPUT_NAMES, ETMVSNetGraph
    from etmvs_cli.model.inference import prepare_for_inference
    from etmvs_cli.model.networks import DISPLAY_NAMES
    from etmvs_cli.weights.record import card_of, checkpoint_hypotheses

    require_exporter()
    checkpoint, out = Path(checkpoint), Path(out)
    content = read_checkpoint_file(checkpoint)
    architecture = checkpoint_architecture(checkpoint, content)
    if architecture != "etmvsnet":
        raise InputError(f"the ONNX graph is of ET-MVSNet; this checkpoint is {DISPLAY_NAMES[architecture]}'s "
                         "(it runs with --backend torch)", checkpoint)
    card = card_of(content)
    hypotheses = hypotheses or checkpoint_hypotheses(card, checkpoint) or Hypotheses.authors()
    network = load_checkpoint(content, ETMVSNet(hypotheses.ndepths, hypotheses.depth_ratios), origin=str(checkpoint))
    graph = ETMVSNetGraph(prepare_for_inference(network)).eval()
    sample = sample_inputs()
    args = tuple(torch.from_numpy(sample[name]) for name in INPUT_NAMES)
    dim = torch.export.Dim
    # at least 2 sources where traced (a size of 1 would be fixed); 2 views run all the same
    views = dim("views", min=3, max=256)
    rows, columns = dim("rows64", min=1, max=1024), dim("columns64", min=1, max=1024)
    lines = dim("lines", min=1)
    dynamic = {"images": {0: views, 2: 64 * rows, 3: 64 * columns}, "rotations": {1: views - 1},
               "translations": {1: views - 1}, "depth_range": None, "position": {1: 8 * rows, 2: 8 * columns},
               "ref_index": {0: lines, 1: dim("ref_length", min=1)},
               "src_index": {0: lines, 1: dim("src_length", min=1)},
               "scatter_index": {0: views - 1, 1: 8 * rows, 2: 8 * columns}}
    # autograd on (no parameter needs it) keeps every module on its plain path: the CPU-only
    # kernels the modules pick at inference (oneDNN calls, slabs) are not ONNX operators
    with torch.enable_grad(), _quiet_exporter():
        program = torch.export.export(graph, args, dynamic_shapes=dynamic, strict=False)
        onnx_program = torch.onnx.export(program, args, input_names=list(INPUT_NAMES),
                                         output_names=list(OUTPUT_NAMES), opset_version=OPSET, dynamo=True,
                                         verbose=False)
    model = onnx_program.model_proto
    metadata = {"etmvs.graph": GRAPH_VERSION, "etmvs.card": json.dumps(card),
                "etmvs.hypotheses": json.dumps(hypotheses.record()), "etmvs.source": file_sha256(checkpoint)}
    del model.metadata_props[:]
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        tmp.write_bytes(model.SerializeToString())
    return GraphInfo(out, hypotheses, card, metadata["etmvs.source"])


@contextmanager
def _quiet_exporter() -> Iterator[None]:
    """The exporter's own progress lines, warnings and notes (about torchvision, constant
    folding) silenced; its errors still raise."""
    loggers = [logging.getLogger(name) for name in ("torch.onnx", "torch.export", "torch._export", "onnxscript")]
    levels = [logger.level for logger in loggers]
    try:
        for logger in loggers:
            logger.setLevel(logging.ERROR)
        with warnings.catch_warnings(), redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


def require_exporter() -> None:
    """:class:`InputError` with the install line unless the ONNX exporter's packages are installed."""
    import importlib.util

    missing = [name for name in ("onnx", "onnxscript") if importlib.util.find_spec(name) is None]
    if missing:
        raise InputError(f"exporting to ONNX needs {' and '.join(missing)}: {ONNX_EXTRA_HINT}")


#: The metadata keys an exported graph carries.
METADATA_KEYS = ("etmvs.graph", "etmvs.card", "etmvs.hypotheses", "etmvs.source")


def read_graph_info(path: str | Path) -> GraphInfo:
    """The metadata of an exported graph; :class:`InputError` naming the file when it is not one
    of ours (another model's ONNX file, an older graph, not ONNX at all)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such ONNX file", path)
    return graph_info(path, _metadata_props(path))


def graph_info(path: Path, metadata: dict[str, str]) -> GraphInfo:
    """:func:`read_graph_info` of metadata already read (a runtime that opened the file reads
    it without the ``onnx`` package, whose import alone takes a second)."""
    if "etmvs.graph" not in metadata:
        raise InputError("not an ET-MVSNet graph exported by etmvs (no etmvs.graph metadata; "
                         "make one with: etmvs export WEIGHTS --onnx OUT.onnx)", path)
    if metadata["etmvs.graph"] != GRAPH_VERSION:
        raise InputError(f"an ET-MVSNet graph of version {metadata['etmvs.graph']}, this etmvs runs version "
                         f"{GRAPH_VERSION}: export it again with etmvs export", path)
    try:
        hypotheses = json.loads(metadata["etmvs.hypotheses"])
        card = json.loads(metadata.get("etmvs.card", "{}"))
        return GraphInfo(path, Hypotheses(tuple(hypotheses["ndepths"]), tuple(hypotheses["depth_ratios"])),
                         card if isinstance(card, dict) else {}, metadata.get("etmvs.source", ""))
    except (KeyError, TypeError, ValueError) as error:
        raise InputError(f"malformed etmvs metadata in the graph ({error})", path) from None


def _metadata_props(path: Path) -> dict[str, str]:
    """The ``metadata_props`` of an ONNX file, read with whichever ONNX package is installed."""
    try:
        import onnx
    except ImportError:
        onnx = None
    if onnx is not None:
        try:
            model = onnx.load(str(path), load_external_data=False)
        except Exception as error:  # protobuf's DecodeError and others: not ONNX
            raise InputError(f"not an ONNX file ({type(error).__name__})", path) from None
        return {entry.key: entry.value for entry in model.metadata_props}
    try:
        import onnxruntime
    except ImportError:
        raise InputError(f"reading an ONNX file needs onnx or onnxruntime: {ONNX_EXTRA_HINT}", path) from None
    try:
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as error:
        raise InputError(f"not an ONNX file onnxruntime can open ({first_line(error)})", path) from None
    return dict(session.get_modelmeta().custom_metadata_map)


def first_line(error: BaseException) -> str:
    """The first line of an exception's message (at most 300 characters), for a one-line error."""
    text = str(error).strip().splitlines()
    return text[0][:300] if text else type(error).__name__


def graph_cache_dir() -> Path:
    """Where graphs exported on the fly are kept: ``$ETMVS_CACHE/graphs``, else
    ``$XDG_CACHE_HOME/etmvs/graphs``, else ``~/.cache/etmvs/graphs``."""
    root = os.environ.get("ETMVS_CACHE")
    if root:
        return Path(root) / "graphs"
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "etmvs" / "graphs"


def cached_graph(checkpoint: str | Path, hypotheses: Hypotheses, on_export=None) -> Path:
    """The graph of ``checkpoint`` with ``hypotheses``, exported once and kept in
    :func:`graph_cache_dir` under the checkpoint's hash; ``on_export()`` is called before an
    export (a minute on two cores)."""
    key = hashlib.sha256(json.dumps([file_sha256(checkpoint), hypotheses.record(), GRAPH_VERSION, OPSET])
                         .encode()).hexdigest()[:24]
    path = graph_cache_dir() / f"etmvsnet-{key}.onnx"
    if not path.is_file():
        if on_export is not None:
            on_export()
        export_onnx(checkpoint, path, hypotheses)
    return path
