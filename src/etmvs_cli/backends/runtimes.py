"""The runtimes that run an exported ET-MVSNet graph: ONNX Runtime and OpenVINO.

Each opens a graph file (:mod:`etmvs_cli.backends.onnx_export`) once and then maps the graph's
inputs (:func:`etmvs_cli.model.graph.graph_inputs`) to its outputs, as numpy arrays. Both are
optional packages: a missing one is an :class:`InputError` with the line that installs it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from etmvs_cli.backends.onnx_export import METADATA_KEYS, first_line, graph_info
from etmvs_cli.errors import InputError

#: What ``--backend`` takes; ``auto`` picks among the installed ones (:func:`resolve_backend`).
BACKENDS = ("torch", "onnxruntime", "openvino")
GRAPH_BACKENDS = ("onnxruntime", "openvino")
#: The Python module each backend needs, and what installs it.
_MODULES = {"torch": "torch", "onnxruntime": "onnxruntime", "openvino": "openvino"}
INSTALL_HINTS = {"onnxruntime": "pip install 'etmvs[onnx]'", "openvino": "pip install 'etmvs[openvino]'"}


@dataclass(frozen=True)
class GraphOutput:
    """depth (H, W); confidence (4, H, W), every stage's; probability1 (D_1, H/8, W/8)."""

    depth: np.ndarray
    confidence: np.ndarray
    probability1: np.ndarray


def is_installed(backend: str) -> bool:
    """Whether ``backend``'s package imports (a broken install counts as missing)."""
    try:
        importlib.import_module(_MODULES[backend])
    except ImportError:
        return False
    return True


def require_backend(backend: str) -> None:
    """:class:`InputError` with the install line when ``backend``'s package is missing."""
    if backend not in BACKENDS:
        raise InputError(f"--backend must be auto or one of {', '.join(BACKENDS)}, got {backend!r}")
    if not is_installed(backend):
        raise InputError(f"--backend {backend}: {_MODULES[backend]} is not installed ({INSTALL_HINTS[backend]})")


def resolve_backend(backend: str, device_type: str, graph_only: bool = False) -> str:
    """``backend`` itself (checked installed), or for ``auto`` the fastest installed one for a
    ``device_type`` ("cpu" / "cuda"): OpenVINO on the CPU (where it measured fastest, see
    docs/benchmarks.md), else PyTorch; PyTorch on CUDA. ``graph_only``: the weights are an
    exported graph, so ``auto`` picks among the ONNX backends."""
    if backend == "auto":
        if device_type == "cpu" and is_installed("openvino"):
            return "openvino"
        if not graph_only:
            return "torch"
        backend = "onnxruntime"
    require_backend(backend)
    return backend


class GraphRuntime:
    """An exported graph opened by a runtime; :meth:`run` maps inputs to a :class:`GraphOutput`;
    ``info`` is what its metadata says (:class:`etmvs_cli.backends.onnx_export.GraphInfo`)."""

    backend = ""
    #: what :func:`etmvs_cli.model.graph.graph_inputs` rounds the line sizes to for this runtime
    line_round_to = 1

    def run(self, inputs: dict[str, np.ndarray]) -> GraphOutput:
        raise NotImplementedError


class OnnxRuntimeGraph(GraphRuntime):
    """The graph in an ONNX Runtime session: the CUDA execution provider on ``cuda`` (TensorRT's
    first where installed), the CPU one otherwise."""

    backend = "onnxruntime"

    def __init__(self, path: Path, device_type: str = "cpu"):
        import onnxruntime

        available = onnxruntime.get_available_providers()
        providers = ["CPUExecutionProvider"]
        if device_type == "cuda":
            wanted = ("TensorrtExecutionProvider", "CUDAExecutionProvider")
            providers = [p for p in wanted if p in available] + providers
            if len(providers) == 1:
                raise InputError("--device cuda with --backend onnxruntime needs onnxruntime-gpu "
                                 f"(this onnxruntime offers {', '.join(available)})")
        options = onnxruntime.SessionOptions()
        options.log_severity_level = 3
        try:
            self.session = onnxruntime.InferenceSession(str(path), options, providers=providers)
        except Exception as error:  # onnxruntime's Fail / InvalidGraph / InvalidProtobuf
            raise InputError(f"onnxruntime {onnxruntime.__version__} cannot run this graph: {first_line(error)}",
                             path) from None
        self.info = graph_info(path, dict(self.session.get_modelmeta().custom_metadata_map))

    def run(self, inputs: dict[str, np.ndarray]) -> GraphOutput:
        return GraphOutput(*self.session.run(None, inputs))


class OpenVinoGraph(GraphRuntime):
    """The graph compiled by OpenVINO's CPU plugin for the shapes of each input met (the last
    :data:`COMPILED_SHAPES` kept), tuned for one request at a time.

    Static shapes let OpenVINO plan its memory and pick its kernels once: at 1152 x 832 a
    first request 1.35x faster and half the peak memory of the dynamic graph. Its "snippets"
    (fused element-wise kernels, static shapes only) are off: with them the final confidences
    moved by more than 1e-3 on 0.9 % of the reference fixture's pixels (FIXTURES.md allows
    0.5 %); without, the maps are the dynamic graph's. The line sizes come rounded to
    :attr:`line_round_to`, so that a scene's views share a few shapes.
    """

    backend = "openvino"
    line_round_to = 64
    COMPILED_SHAPES = 4
    CONFIG = {"PERFORMANCE_HINT": "LATENCY", "SNIPPETS_MODE": "DISABLE"}

    def __init__(self, path: Path, device_type: str = "cpu"):
        import openvino

        if device_type != "cpu":
            raise InputError(f"--backend openvino runs on the CPU here; give --device cpu (got {device_type})")
        self.core = openvino.Core()
        try:
            self.model = self.core.read_model(str(path))
        except Exception as error:
            raise InputError(f"openvino {openvino.__version__} cannot run this graph: {first_line(error)}",
                             path) from None
        self.info = graph_info(path, {key: self.model.get_rt_info(["framework", key]).astype(str)
                                      for key in METADATA_KEYS if self.model.has_rt_info(["framework", key])})
        self.path = path
        self.compiled: dict[tuple, object] = {}

    def _compile(self, shapes: tuple) -> object:
        import openvino

        self.model.reshape({name: openvino.PartialShape(list(shape)) for name, shape in shapes})
        try:
            return self.core.compile_model(self.model, "CPU", self.CONFIG)
        except Exception as error:
            raise InputError(f"openvino {openvino.__version__} cannot run this graph: {first_line(error)}",
                             self.path) from None

    def run(self, inputs: dict[str, np.ndarray]) -> GraphOutput:
        shapes = tuple((name, tuple(value.shape)) for name, value in inputs.items())
        compiled = self.compiled.pop(shapes, None)
        if compiled is None:
            compiled = self._compile(shapes)
            while len(self.compiled) >= self.COMPILED_SHAPES:
                self.compiled.pop(next(iter(self.compiled)))
        self.compiled[shapes] = compiled  # the most recent last
        results = compiled.create_infer_request().infer(inputs)
        return GraphOutput(*(np.array(results[output]) for output in compiled.outputs))


def open_graph(backend: str, path: str | Path, device_type: str = "cpu") -> GraphRuntime:
    """``path`` (an exported graph, checked to be ours) opened by ``backend``."""
    require_backend(backend)
    if not Path(path).is_file():
        raise InputError("no such ONNX file", path)
    runtime = {"onnxruntime": OnnxRuntimeGraph, "openvino": OpenVinoGraph}.get(backend)
    if runtime is None:
        raise InputError(f"--backend {backend} does not run ONNX graphs (use onnxruntime or openvino)", path)
    return runtime(Path(path), device_type)
