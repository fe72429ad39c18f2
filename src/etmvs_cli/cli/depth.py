"""``etmvs depth``: depth maps for a scene in the MVSNet layout."""

from __future__ import annotations

from pathlib import Path

import typer

from etmvs_cli.cli.app import app
from etmvs_cli.cli.cluster import CLUSTER_OPT, RAY_ACTORS_OPT, RAY_ADDRESS_OPT, RAY_CPUS_OPT, cluster_options
from etmvs_cli.cli.common import (
    ARCH_OPT,
    BACKEND_OPT,
    DEPTH_RATIOS_OPT,
    INPUT_SCALE_OPT,
    NDEPTHS_OPT,
    console,
    fail,
    parse_float_list,
    parse_input_scale,
    parse_int_list,
    parse_per_stage,
    progress_bar,
    reports_errors,
)


@app.command()
@reports_errors
def depth(
    scene: Path = typer.Argument(..., help="Scene folder in the MVSNet layout: images/, cams/, pair.txt."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (depth_est/, confidence/, cams/, images/, preview/, pair.txt)."),
    weights: Path = typer.Option(None, "--weights", "-w", help="ET-MVSNet or CasMVSNet checkpoint (the authors' format or ours; --arch), or an ET-MVSNet graph made by etmvs export (.onnx, run by --backend onnxruntime or openvino). Default: the bundled weights."),
    num_views: int = typer.Option(5, "--num-views", "-n", help="Views per estimate: the reference plus the first N-1 sources of pair.txt (5 for DTU, 11 for Tanks and Temples)."),
    max_width: int = typer.Option(1152, "--max-width", help="Largest network input width; images are scaled down to fit, then cut to a multiple of 64 (32 for CasMVSNet)."),
    max_height: int = typer.Option(864, "--max-height", help="Largest network input height (see --max-width)."),
    views: str = typer.Option(None, "--views", help="Comma-separated reference view ids to process, e.g. 0,3,7. Default: every view of pair.txt."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or cuda."),
    interval_scale: float = typer.Option(1.06, "--interval-scale", help="Factor on the cam file's depth interval (the DTU preset uses 1.06)."),
    arch: str = ARCH_OPT,
    backend: str = BACKEND_OPT,
    ndepths: str = NDEPTHS_OPT,
    depth_ratios: str = DEPTH_RATIOS_OPT,
    input_scale: str = INPUT_SCALE_OPT,
    confidence: str = typer.Option("final", "--confidence", help="final: the last stage's probability (DTU); product: the product of every stage's (the authors' Tanks and Temples scripts, Lighthouse excepted)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Recompute views whose outputs already exist (default: skip them, so an interrupted run resumes)."),
    adapt: float = typer.Option(0.0, "--adapt", help="First fine-tune a copy of the weights on this scene's own views for at most this many minutes (self-supervised: photometric, smoothness and multi-view consistency losses, with the depth loss on a few synthetic scenes textured with its photos so that the weights do not drift), kept as OUT/adapted.ckpt and reused on a rerun; 0: no adaptation."),
    masks: Path = typer.Option(None, "--masks", help="Folder of object masks, one PNG per view at its image's size (white = keep), named like the view's image (00000000.png) or like the photo it came from (views.json): no depth where a mask is black. Default: the scene's own masks/ folder, where it has one."),
    masks_partial: bool = typer.Option(False, "--masks-partial", help="Let some views go without a mask."),
    cluster: str = CLUSTER_OPT,
    ray_address: str = RAY_ADDRESS_OPT,
    ray_actors: int = RAY_ACTORS_OPT,
    ray_cpus: int = RAY_CPUS_OPT,
) -> None:
    """Estimate a depth and a confidence map for every view of an MVSNet-layout scene."""
    from etmvs_cli.depth import DepthOptions, run_depth
    from etmvs_cli.diagnostics import describe_flat_views, flat_views

    options = DepthOptions(
        weights=weights,
        num_views=num_views,
        max_width=max_width,
        max_height=max_height,
        views=parse_int_list(views, "--views"),
        device=device,
        interval_scale=interval_scale,
        ndepths=parse_per_stage(ndepths, parse_int_list, "--ndepths"),
        depth_ratios=parse_per_stage(depth_ratios, parse_float_list, "--depth-ratios"),
        input_scale=parse_input_scale(input_scale),
        overwrite=overwrite,
        adapt_minutes=adapt,
        confidence=confidence,
        masks=masks,
        masks_partial=masks_partial,
        arch=arch,
        backend=backend,
        cluster=cluster_options(cluster, ray_address, ray_actors, ray_cpus),
    )
    if options.views == []:
        fail("--views: no view id given")
    if adapt > 0:
        console.print(f"adapting the weights to {scene} for up to {adapt:g} minutes before the depth maps")
    with progress_bar() as progress:
        task = progress.add_task("depth", total=None)
        skipped = []

        def on_start(total: int) -> None:
            progress.update(task, total=total)

        def on_view(view: int, was_skipped: bool) -> None:
            if was_skipped:
                skipped.append(view)
            progress.advance(task)

        def on_export() -> None:
            progress.console.print(f"exporting the weights to ONNX for --backend {backend} "
                                   "(once per checkpoint and hypotheses; kept in the cache)")

        written = run_depth(scene, out, options, on_view=on_view, on_start=on_start, on_export=on_export)
    note = f" ({len(skipped)} already done, skipped; --overwrite recomputes them)" if skipped else ""
    console.print(f"[green]depth[/]: {len(written)} view(s) written to {out}{note}")
    flat = flat_views(out, options.views)
    if flat:
        console.print(f"[yellow]warning:[/] {describe_flat_views(flat)}")
