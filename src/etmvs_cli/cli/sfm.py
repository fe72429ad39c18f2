"""``etmvs sfm``: poses and an MVSNet-layout scene from photos (the first two stages of reconstruct)."""

from __future__ import annotations

from pathlib import Path

import typer

from etmvs_cli.cli.app import app
from etmvs_cli.cli.common import progress_bar, reports_errors
from etmvs_cli.cli.reconstruct import (
    BBOX_OPT,
    CAMERA_MODE_OPT,
    CAMERA_MODEL_OPT,
    DEPTH_RANGE_OPT,
    FRAMES_OPT,
    GEOREFERENCE_OPT,
    IMAGES_ARG,
    INTRINSICS_OPT,
    GUIDED_OPT,
    MAPPER_OPT,
    MATCHER_OPT,
    MAX_FEATURES_OPT,
    MASKS_OPT,
    MASKS_PARTIAL_OPT,
    MAX_IMAGE_SIZE_OPT,
    NEIGHBOURS_OPT,
    NUM_SOURCES_OPT,
    SCALE_DISTANCE_OPT,
    SEED_OPT,
    THREADS_OPT,
    VERBOSE_OPT,
    WORKSPACE_OPT,
    StageBars,
    frame_options,
    print_summary,
    scene_options,
    sfm_options,
)


@app.command()
@reports_errors
def sfm(
    images: Path = IMAGES_ARG,
    workspace: Path = WORKSPACE_OPT,
    from_stage: str = typer.Option(None, "--from", help="Redo from this stage on: poses or views."),
    max_image_size: int = MAX_IMAGE_SIZE_OPT,
    max_features: int = MAX_FEATURES_OPT,
    matcher: str = MATCHER_OPT,
    neighbours: int = NEIGHBOURS_OPT,
    guided: str = GUIDED_OPT,
    mapper: str = MAPPER_OPT,
    camera_model: str = CAMERA_MODEL_OPT,
    camera_mode: str = CAMERA_MODE_OPT,
    intrinsics: str = INTRINSICS_OPT,
    seed: int = SEED_OPT,
    threads: int = THREADS_OPT,
    num_sources: int = NUM_SOURCES_OPT,
    depth_range: str = DEPTH_RANGE_OPT,
    bbox: str = BBOX_OPT,
    masks: Path = MASKS_OPT,
    masks_partial: bool = MASKS_PARTIAL_OPT,
    frames: int = FRAMES_OPT,
    georeference: str = GEOREFERENCE_OPT,
    scale_distance: str = SCALE_DISTANCE_OPT,
    verbose: bool = VERBOSE_OPT,
) -> None:
    """Camera poses (pycolmap) and an MVSNet-layout scene from photos: the first two stages of reconstruct.

    Writes WS/scene (images/, cams/, pair.txt, views.json), ready for etmvs depth.
    """
    from etmvs_cli.errors import InputError
    from etmvs_cli.reconstruct import PipelineOptions, run_pipeline

    if from_stage not in (None, "poses", "views"):
        raise InputError(f"--from must be poses or views here, got {from_stage!r}")
    options = PipelineOptions(
        sfm=sfm_options(max_image_size, max_features, matcher, camera_model, camera_mode, intrinsics, seed, threads,
                        verbose, mapper=mapper, neighbours=neighbours, guided=guided, masks=masks,
                        masks_partial=masks_partial, georeference=georeference, scale_distance=scale_distance),
        frames=frame_options(frames),
        scene=scene_options(num_sources, depth_range, bbox),
    )
    with progress_bar() as bars:
        summary = run_pipeline(workspace, images, options, last_stage="views", from_stage=from_stage,
                               progress=StageBars(bars))
    print_summary(summary, workspace)
