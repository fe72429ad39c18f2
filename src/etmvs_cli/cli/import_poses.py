"""``etmvs import``: known camera poses into a workspace, skipping structure from motion."""

from __future__ import annotations

from pathlib import Path

import typer

from etmvs_cli.cli.app import app
from etmvs_cli.cli.common import progress_bar, reports_errors
from etmvs_cli.cli.reconstruct import (
    BBOX_OPT,
    DEPTH_RANGE_OPT,
    NUM_SOURCES_OPT,
    WORKSPACE_OPT,
    StageBars,
    print_summary,
    scene_options,
)


@app.command("import")
@reports_errors
def import_poses(
    path: Path = typer.Argument(..., help="A COLMAP model folder (text or binary), a folder with cams/ (MVSNet layout), a Middlebury *_par.txt file, or a TUM RGB-D sequence folder."),
    workspace: Path = WORKSPACE_OPT,
    fmt: str = typer.Option("auto", "--format", help="auto, colmap, cams, middlebury or tum (a TUM RGB-D sequence: rgb/, depth/, assoc.txt, groundtruth.txt; undistorted with the fr1 calibration, its depth readings kept as WS/import/tum/depth_gt for etmvs eval-depth)."),
    images: Path = typer.Option(None, "--images", help="Folder of the images (needed for COLMAP; default: beside the *_par.txt file, or PATH/images for cams)."),
    num_sources: int = NUM_SOURCES_OPT,
    depth_range: str = DEPTH_RANGE_OPT,
    bbox: str = BBOX_OPT,
) -> None:
    """Known poses (COLMAP, MVSNet cams/, Middlebury, TUM RGB-D) into a workspace, skipping structure from motion.

    Writes WS/scene in the MVSNet layout; etmvs reconstruct IMAGES --workspace WS then goes on from the depth stage.
    """
    from etmvs_cli.reconstruct import import_into_workspace

    with progress_bar() as bars:
        summary = import_into_workspace(workspace, path, fmt=fmt, images_dir=images,
                                        scene_options=scene_options(num_sources, depth_range, bbox),
                                        progress=StageBars(bars))
    print_summary(summary, workspace)
