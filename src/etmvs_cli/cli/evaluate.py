"""``etmvs eval-dtu`` (the DTU benchmark metric), ``etmvs eval-tnt`` (Tanks and Temples) and
``etmvs eval-depth`` (depth-map errors)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from etmvs_cli.cli.app import app
from etmvs_cli.cli.common import console, fail, parse_float_list, parse_int_list, progress_bar, reports_errors

#: Result tables go to stdout (progress and errors go to stderr).
results_console = Console(highlight=False)


def _mm(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:.4f}"


def _count(value: int) -> str:
    """A point count in a few characters: 812, 9,999, 61.2k, 2.41M."""
    if value < 10_000:
        return f"{value:,}"
    if value < 1_000_000:
        return f"{value / 1e3:.1f}k"
    return f"{value / 1e6:.2f}M"


def _json_ready(value):
    """``value`` with every NaN replaced by None (``null``), so that the file is strict JSON."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    return None if isinstance(value, float) and math.isnan(value) else value


def _write_json(path: Path, content: dict) -> None:
    from etmvs_cli.io.atomic import write_text_atomic

    write_text_atomic(path, json.dumps(_json_ready(content), indent=2, allow_nan=False) + "\n")
    console.print(f"[green]written[/]: {path}")


@app.command("eval-dtu")
@reports_errors
def eval_dtu(
    pred: Path = typer.Argument(..., help="Folder of predicted clouds named by --pattern (mvsnet001_l3.ply, ...), or one PLY file with a single --scans."),
    dtu: Path = typer.Option(..., "--dtu", help="DTU's 'SampleSet/MVS Data' folder, holding Points/stl/stlSSS_total.ply and ObsMask/ObsMaskS_10.mat, ObsMask/PlaneS.mat."),
    scans: str = typer.Option(None, "--scans", help="Comma-separated scan ids, e.g. 1,4,9. Default: the 22 evaluation scans."),
    json_out: Path = typer.Option(None, "--json", help="Also write the results as JSON: {\"scans\": {\"1\": {...}}, \"mean\": {...}, \"settings\": {...}}."),
    vis: Path = typer.Option(None, "--vis", help="Folder for error-coloured clouds pred2stl_SSS.ply and stl2pred_SSS.ply (counted points white to red over 0-10 mm, others blue to green)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random order of the 0.2 mm thinning (scan S uses the seed pair (SEED, S))."),
    pattern: str = typer.Option("mvsnet{scan:03d}_l3.ply", "--pattern", help="File name of a scan's cloud inside PRED, with {scan} formatted by Python."),
    workers: int = typer.Option(-1, "--workers", help="Threads for the nearest-neighbour queries (-1: all cores)."),
) -> None:
    """The DTU benchmark metric (accuracy, completeness, overall in mm), equal to its MATLAB scripts."""
    from etmvs_cli.evaluation.dtu import DTUEvalOptions, evaluate_dtu
    from etmvs_cli.evaluation.dtu_data import DTU_EVALUATION_SCANS

    scan_list = parse_int_list(scans, "--scans")
    if scans is not None and not scan_list:
        fail("--scans: no scan id given")
    options = DTUEvalOptions(seed=seed, workers=workers)
    with progress_bar() as progress:
        task = progress.add_task("eval-dtu", total=len(scan_list or DTU_EVALUATION_SCANS))

        def on_progress(scan: int, stage: str) -> None:
            progress.update(task, description=f"scan {scan}: {stage}")
            if stage == "done":
                progress.advance(task)

        result = evaluate_dtu(pred, dtu, scan_list, options, pattern=pattern, vis_dir=vis, on_progress=on_progress)
    table = Table(title="DTU evaluation (mm)", caption="used: points closer than 20 mm, in the observation "
                  "mask (prediction) or above the ground plane (stl); --json has every count")
    for name in ("scan", "accuracy", "completeness", "overall", "prediction\nused/thinned",
                 "stl\nused/above", "time\n(s)"):
        table.add_column(name, justify="right", no_wrap=True)
    for m in result.scans:
        table.add_row(str(m.scan), _mm(m.accuracy), _mm(m.completeness), _mm(m.overall),
                      f"{_count(m.num_accuracy)}/{_count(m.num_thinned)}",
                      f"{_count(m.num_completeness)}/{_count(m.num_above_plane)}", f"{m.seconds:.1f}")
    mean = result.mean
    table.add_section()
    table.add_row("mean", _mm(mean["accuracy"]), _mm(mean["completeness"]), _mm(mean["overall"]),
                  f"{mean['num_scans']} scan(s)", "", "", style="bold")
    results_console.print(table)
    if any(math.isnan(m.overall) for m in result.scans):
        console.print("[yellow]warning[/]: a scan had no point to count (n/a); the mean is n/a too")
    if vis is not None:
        console.print(f"[green]written[/]: error-coloured clouds in {vis}")
    if json_out is not None:
        _write_json(json_out, result.as_dict())


@app.command("eval-tnt")
@reports_errors
def eval_tnt(
    recon: Path = typer.Argument(..., help="The reconstruction to evaluate (PLY point cloud), in its own frame (or in the scan's, with --no-align)."),
    gt: Path = typer.Option(..., "--gt", help="The benchmark's folder of one scene, named after it (e.g. Ignatius/), holding X.ply, X.json (crop), X_trans.txt, X_COLMAP_SfM.log and X_mapping_reference.txt."),
    log: Path = typer.Option(None, "--log", help="Camera trajectory of the reconstruction (.log, one camera per image of the benchmark's set, in name order). Default: RECON with .log, else cameras.log beside RECON (what etmvs reconstruct writes)."),
    json_out: Path = typer.Option(None, "--json", help="Also write the results as JSON: precision, recall, fscore, tau, transformation, ICP passes, curves, seconds."),
    plot: Path = typer.Option(None, "--plot", help="Where to draw the precision/recall curves (PNG). Default: PR_<scene>_@d_th_0_<tau>.png beside RECON."),
    vis: Path = typer.Option(None, "--vis", help="Folder for the error-coloured clouds <scene>.precision.ply (the evaluated reconstruction) and <scene>.recall.ply (the scan), white at distance 0 to black at 3 tau, as the toolbox writes them."),
    no_align: bool = typer.Option(False, "--no-align", help="The cloud is already in the scan's frame: no trajectory alignment, no ICP (the .log and the alignment files are not read)."),
    tau: float = typer.Option(None, "--tau", help="Distance threshold in metres. Default: the scene's (Barn 0.01, Caterpillar 0.005, Church 0.025, Courthouse 0.025, Ignatius 0.003, Meetingroom 0.01, Truck 0.005); needed for other scenes."),
    alignment: str = typer.Option("toolbox", "--alignment", help="toolbox: start ICP where the toolbox's RANSAC on the camera centres puts it (its numbers; like the toolbox on current open3d, a run may draw another sample); refit: then a least-squares fit on all RANSAC inliers (repeatable)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the RANSAC of the trajectory alignment."),
    workers: int = typer.Option(-1, "--workers", help="Threads for the nearest-neighbour queries and the point transforms and crops (-1: all cores)."),
) -> None:
    """The Tanks and Temples metric (precision, recall, F-score at tau), equal to the benchmark's toolbox."""
    from etmvs_cli.evaluation.tnt import TNTEvalOptions, evaluate_tnt
    from etmvs_cli.evaluation.tnt_plot import plot_name, write_curves, write_error_clouds

    options = TNTEvalOptions(tau=tau, align=not no_align, alignment=alignment, seed=seed, workers=workers)
    with progress_bar() as progress:
        task = progress.add_task("eval-tnt", total=None)
        result = evaluate_tnt(recon, gt, log, options, keep_distances=vis is not None,
                              on_stage=lambda stage: progress.update(task, description=f"eval-tnt: {stage}"))
        progress.update(task, description="eval-tnt: done", total=1, completed=1)
    table = Table(title=f"Tanks and Temples: {result.scene} (tau {result.tau:g} m)",
                  caption="points: both clouds cropped and downsampled at tau / 2")
    for name in ("precision", "recall", "f-score", "reconstruction\npoints", "scan\npoints", "time\n(s)"):
        table.add_column(name, justify="right", no_wrap=True)
    table.add_row(f"{result.precision:.4f}", f"{result.recall:.4f}", f"{result.fscore:.4f}",
                  _count(result.num_reconstruction), _count(result.num_ground_truth), f"{result.seconds['total']:.1f}")
    results_console.print(table)
    plot_path = write_curves(plot or recon.parent / plot_name(result.scene, result.tau), result)
    console.print(f"[green]written[/]: {plot_path}")
    if vis is not None:
        precision_cloud, recall_cloud = write_error_clouds(vis, result)
        console.print(f"[green]written[/]: {precision_cloud}, {recall_cloud}")
    if json_out is not None:
        _write_json(json_out, result.as_dict())


@app.command("eval-depth")
@reports_errors
def eval_depth(
    pred_dir: Path = typer.Argument(..., help="Folder of predicted depth maps (.pfm or .npy, view id = last number of the name), or an 'etmvs depth' output folder (its depth_est/)."),
    gt: Path = typer.Option(..., "--gt", help="Folder of ground-truth depth maps (.pfm as in MVSNet's Depths/, or .npy), matched to the predictions by view id and resized to them (nearest neighbour)."),
    mask: Path = typer.Option(None, "--mask", help="Folder of masks (images, counted where > 10, e.g. MVSNet's depth_visual_*.png; or .npy, counted where non-zero)."),
    thresholds: str = typer.Option("2,4,8", "--thresholds", help="Absolute error thresholds in scene units (mm on DTU): the share of pixels within each is reported."),
    json_out: Path = typer.Option(None, "--json", help="Also write per-view and mean metrics as JSON."),
) -> None:
    """Depth-map errors against ground truth: mean absolute and relative error, shares within thresholds."""
    from etmvs_cli.evaluation.depth_eval import evaluate_depth_maps
    from etmvs_cli.evaluation.depth_metrics import REL_THRESHOLDS, metric_names

    abs_thresholds = tuple(parse_float_list(thresholds, "--thresholds"))
    if not abs_thresholds or any(t <= 0 for t in abs_thresholds):
        fail(f"--thresholds: expected positive numbers, got {thresholds!r}")
    with progress_bar() as progress:
        task = progress.add_task("eval-depth", total=None)
        result = evaluate_depth_maps(pred_dir, gt, mask, abs_thresholds, REL_THRESHOLDS,
                                     on_view=lambda view: progress.advance(task))
    for warning in dict.fromkeys(result.warnings):
        console.print(f"[yellow]warning[/]: {warning}")
    names = metric_names(abs_thresholds, REL_THRESHOLDS)
    headers = ["view", "abs. error", "rel. error"]
    headers += [f"<= {100 * t:g}%" for t in REL_THRESHOLDS] + [f"<= {t:g}" for t in abs_thresholds] + ["pixels"]
    table = Table(title="Depth-map errors (shares in % of valid pixels)")
    for header in headers:
        table.add_column(header, justify="right")

    def cells(metrics: dict) -> list[str]:
        values = [metrics[n] for n in names[:-1]]
        if math.isnan(values[0]):
            return ["n/a"] * len(values)
        return [f"{values[0]:.4f}", f"{values[1]:.5f}"] + [f"{100 * v:.2f}" for v in values[2:]]

    for view, metrics in result.views.items():
        table.add_row(str(view), *cells(metrics), f"{metrics['valid_pixels']:,}")
    table.add_section()
    table.add_row(f"mean of {result.mean['views']}", *cells(result.mean), f"{result.mean['valid_pixels']:,}", style="bold")
    results_console.print(table)
    if json_out is not None:
        _write_json(json_out, result.as_dict())
