"""Running the depth network outside PyTorch: its ONNX graph and the runtimes that run it."""

from etmvs_cli.backends.onnx_export import GraphInfo, cached_graph, export_onnx, read_graph_info
from etmvs_cli.backends.runtimes import (
    BACKENDS,
    GRAPH_BACKENDS,
    GraphOutput,
    GraphRuntime,
    open_graph,
    require_backend,
    resolve_backend,
)

__all__ = ["BACKENDS", "GRAPH_BACKENDS", "GraphInfo", "GraphOutput", "GraphRuntime", "cached_graph", "export_onnx",
           "open_graph", "read_graph_info", "require_backend", "resolve_backend"]
