"""A quick check of an exported graph: onnxruntime against PyTorch on the tracing sample."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def check_graph(graph: str | Path, checkpoint: str | Path) -> float | None:
    """Share of depth pixels (relative difference < 1e-4) on which ``graph`` run by onnxruntime
    and the ``checkpoint`` run by PyTorch agree, on a synthetic 3-view input; None without onnxruntime."""
    import importlib.util

    if importlib.util.find_spec("onnxruntime") is None:
        return None
    import torch

    from etmvs_cli.backends.onnx_export import sample_view_set
    from etmvs_cli.backends.runtimes import OnnxRuntimeGraph
    from etmvs_cli.model import ETMVSNet, load_checkpoint
    from etmvs_cli.model.graph import graph_inputs
    from etmvs_cli.model.inference import prepare_for_inference

    images, projections, depth_min, depth_max = sample_view_set()
    inputs = graph_inputs(images, projections, depth_min, depth_max)
    runtime = OnnxRuntimeGraph(Path(graph))
    depth = runtime.run(inputs).depth
    hypotheses = runtime.info.hypotheses
    network = prepare_for_inference(load_checkpoint(checkpoint, ETMVSNet(hypotheses.ndepths, hypotheses.depth_ratios)))
    bounds = torch.from_numpy(inputs["depth_range"])
    with torch.inference_mode():
        stacks = [torch.from_numpy(p).unsqueeze(0) for p in projections]
        reference = network(torch.from_numpy(images).unsqueeze(0), stacks, bounds[:1], bounds[1:])[-1].depth[0].numpy()
    return float((np.abs(depth - reference) <= 1e-4 * np.abs(reference)).mean())
