"""``etmvs export``: the network as an ONNX graph, for ONNX Runtime, OpenVINO, TensorRT and others."""

from __future__ import annotations

from pathlib import Path

import typer

from etmvs_cli.cli.app import app
from etmvs_cli.cli.common import (
    DEPTH_RATIOS_OPT,
    NDEPTHS_OPT,
    console,
    fail,
    parse_float_list,
    parse_int_list,
    parse_per_stage,
    reports_errors,
)


@app.command()
@reports_errors
def export(
    weights: Path = typer.Argument(None, help="ET-MVSNet checkpoint (the authors' format or ours). Default: the bundled weights."),
    onnx: Path = typer.Option(..., "--onnx", help="The ONNX file to write (one file, weights embedded, the weights' card in its metadata)."),
    ndepths: str = NDEPTHS_OPT,
    depth_ratios: str = DEPTH_RATIOS_OPT,
    check: bool = typer.Option(True, "--check/--no-check", help="Run the written graph once with onnxruntime (where installed) against PyTorch on a small synthetic input, and report how many depth pixels agree."),
) -> None:
    """Write the network as an ONNX graph with dynamic views, height and width.

    The epipolar pair search and the inversion of the reference camera stay outside the graph;
    their results are inputs (docs/backends.md lists them, and etmvs_cli.model.graph.graph_inputs
    computes them). The hypotheses per stage are fixed in the graph.
    """
    from etmvs_cli.backends.onnx_export import export_onnx
    from etmvs_cli.depth import DepthOptions, resolve_hypotheses, resolve_weights

    if onnx.suffix.lower() != ".onnx":
        fail(f"--onnx must name a .onnx file, got {onnx}")
    checkpoint = resolve_weights(weights)
    options = DepthOptions(weights=checkpoint, ndepths=parse_per_stage(ndepths, parse_int_list, "--ndepths"),
                           depth_ratios=parse_per_stage(depth_ratios, parse_float_list, "--depth-ratios"))
    hypotheses = resolve_hypotheses(options, checkpoint)
    with console.status(f"exporting {checkpoint.name} to ONNX (about a minute on two cores)"):
        info = export_onnx(checkpoint, onnx, hypotheses)
    size = onnx.stat().st_size / 1e6
    console.print(f"[green]export[/]: {onnx} ({size:.1f} MB), hypotheses "
                  f"{','.join(map(str, info.hypotheses.ndepths))} / {','.join(f'{r:g}' for r in info.hypotheses.depth_ratios)}")
    if check:
        from etmvs_cli.backends.check import check_graph

        report = check_graph(onnx, checkpoint)
        if report is None:
            console.print("check skipped: onnxruntime is not installed (pip install 'etmvs[onnx]')")
        else:
            console.print(f"check: onnxruntime and PyTorch agree on {report:.2%} of the depth pixels "
                          "(relative difference < 1e-4) of a synthetic 3-view input")
