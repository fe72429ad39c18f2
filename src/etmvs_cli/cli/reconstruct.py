"""``etmvs reconstruct``: photos to a point cloud and a mesh, in a resumable workspace."""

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
    MESH_FAR_OPT,
    MESH_MIN_PIECE_OPT,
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
from etmvs_cli.reconstruct import STAGES, Progress


class StageBars(Progress):
    """One rich progress bar per stage, on stderr."""

    def __init__(self, bars):
        self.bars = bars
        self.tasks: dict[str, int] = {}

    def _task(self, stage: str, total: int | None = None) -> int:
        if stage not in self.tasks:
            self.tasks[stage] = self.bars.add_task(stage, total=total)
        return self.tasks[stage]

    def begin(self, stage: str, total: int | None) -> None:
        self.bars.update(self._task(stage, total), total=total, completed=0)

    def update(self, stage: str, done: int | None = None, total: int | None = None, note: str = "") -> None:
        task = self._task(stage, total)
        changes = {"description": f"{stage} ({note})" if note else stage}
        if total is not None:
            changes["total"] = total
        if done is not None:
            changes["completed"] = done
        self.bars.update(task, **changes)

    def end(self, stage: str, outcome: str) -> None:
        task = self._task(stage, 1)
        total = self.bars.tasks[task].total or 1
        label = {"done": stage, "skipped": f"{stage} (done earlier)", "failed": f"{stage} (failed)"}[outcome]
        completed = total if outcome != "failed" else self.bars.tasks[task].completed
        self.bars.update(task, description=label, total=total, completed=completed)

    def note(self, message: str) -> None:
        self.bars.console.print(f"[yellow]note[/]: {message}", soft_wrap=True)


def parse_numbers(value: str | None, option: str, names: str) -> tuple[float, ...] | None:
    """``"1,2,3"`` -> ``(1.0, 2.0, 3.0)`` with as many numbers as ``names`` ("fx,fy,cx,cy") lists."""
    if value is None:
        return None
    numbers = parse_float_list(value, option)
    count = len(names.split(","))
    if len(numbers) != count:
        fail(f"{option}: expected {count} numbers {names}, got {value!r}")
    return tuple(numbers)


def print_summary(summary: dict, workspace: Path) -> None:
    """The outcome in a few lines on stderr."""
    parts = []
    if summary.get("images") is not None:
        parts.append(f"{summary.get('registered')} of {summary['images']} images registered")
    if summary.get("views") is not None:
        parts.append(f"{summary['views']} views")
    if summary.get("points") is not None:
        parts.append(f"{summary['points']:,} points")
    if summary.get("mesh"):
        parts.append(f"mesh of {summary['mesh'].get('faces', 0):,} triangles")
    if summary.get("model"):
        parts.append(f"textured model of {summary['model'].get('faces', 0):,}")
    console.print(f"[green]done[/]: {', '.join(parts)}")
    if summary.get("flat_views"):
        from etmvs_cli.diagnostics import describe_flat_views

        flat = {int(view): share for view, share in summary["flat_views"].items()}
        console.print(f"  [yellow]warning[/]: {describe_flat_views(flat)}")
    clean = (summary.get("mesh") or {}).get("clean")
    if clean:
        from etmvs_cli.surface.clean import describe_clean

        console.print(f"  mesh clean-up: {describe_clean(clean)}")
    for key in ("cloud", "mesh", "model_glb", "model_obj", "contact_sheet", "cloud_preview", "mesh_preview",
                "scene", "report"):
        path = summary.get("outputs", {}).get(key)
        if path:
            console.print(f"  {key:13s} {workspace / path}")
    seconds = {k: v for k, v in summary.get("seconds", {}).items() if v is not None}
    if seconds:
        console.print("  seconds       " + ", ".join(f"{k} {v:.1f}" for k, v in seconds.items()))
    console.print(f"  summary       {workspace / 'summary.json'}")


def parse_scale_distance(value: str | None) -> tuple[str, str, float] | None:
    """``"a.jpg,b.jpg,2.5"`` -> ``("a.jpg", "b.jpg", 2.5)``."""
    if value is None:
        return None
    parts = [part.strip() for part in value.rsplit(",", 2)]
    try:
        return parts[0], parts[1], float(parts[2])
    except (IndexError, ValueError):
        fail(f"--scale-distance: expected PHOTO_A,PHOTO_B,METRES such as img1.jpg,img7.jpg,2.5, got {value!r}")


def sfm_options(max_image_size, max_features, matcher, camera_model, camera_mode, intrinsics, seed, threads,
                verbose, mapper="auto", neighbours=30, guided="auto", masks=None, masks_partial=False,
                georeference="auto", scale_distance=None):
    from etmvs_cli.poses.options import SfmOptions

    return SfmOptions(max_image_size=max_image_size, max_features=max_features, matcher=matcher,
                      camera_model=camera_model, camera_mode=camera_mode,
                      intrinsics=parse_numbers(intrinsics, "--intrinsics", "fx,fy,cx,cy"),
                      seed=seed, num_threads=threads, verbose=verbose, mapper=mapper,
                      retrieval_neighbours=neighbours, guided=guided, masks=masks, masks_partial=masks_partial,
                      georeference=georeference, scale_distance=parse_scale_distance(scale_distance))


def frame_options(frames):
    from etmvs_cli.poses.video import FrameOptions

    return FrameOptions(frames=frames)


def scene_options(num_sources, depth_range, bbox):
    from etmvs_cli.poses.scene_writer import SceneOptions

    return SceneOptions(num_sources=num_sources,
                        depth_range=parse_numbers(depth_range, "--depth-range", "MIN,MAX"),
                        bbox=parse_numbers(bbox, "--bbox", "xmin,ymin,zmin,xmax,ymax,zmax"))


# Options shared with ``etmvs sfm`` (defined once, used by both commands).
IMAGES_ARG = typer.Argument(..., help="Folder of photos of one object or scene (jpg, png, tif, bmp), 3 or more, overlapping; or a video of it (mp4, mov, m4v, avi, mkv, webm), whose sharpest frames are chosen into WS/frames.")
FRAMES_OPT = typer.Option(None, "--frames", help="For a video: how many frames to choose, the sharpest of equal stretches of time (fewer where the camera stood still). Default: 2 a second, from 30 to 200.")
WORKSPACE_OPT = typer.Option(..., "--workspace", help="Workspace folder for every output; a second run resumes in it.")
MAX_IMAGE_SIZE_OPT = typer.Option(1600, "--max-image-size", help="Longest image side for feature extraction (pixels).")
MAX_FEATURES_OPT = typer.Option(8192, "--max-features", help="SIFT features per image at most.")
MATCHER_OPT = typer.Option("auto", "--matcher", help="Which image pairs are matched: auto (exhaustive up to 2 x NEIGHBOURS + 1 images; beyond, sequential for numbered video frames, else retrieval), exhaustive (every pair), sequential (each frame with its 10 successors and, to close loops, its 5 most similar frames) or retrieval (each image with its NEIGHBOURS most similar, by a descriptor built from the set's own features).")
NEIGHBOURS_OPT = typer.Option(30, "--neighbours", help="Images each image is matched with by --matcher retrieval (pairs grow like NEIGHBOURS x images).")
MAPPER_OPT = typer.Option("auto", "--mapper", help="auto (incremental below 200 images, global from 200), incremental (COLMAP) or global (GLOMAP-style: rotation averaging and global positioning, faster on large sets).")
GUIDED_OPT = typer.Option("auto", "--guided", help="Guided matching: auto (a second, guided pass over the pairs of the images the first model leaves out), never, or always (every pair; slow on large photos).")
CAMERA_MODEL_OPT = typer.Option("auto", "--camera-model", help="auto (SIMPLE_RADIAL; for photos without an EXIF focal length it maps with SIMPLE_PINHOLE cameras too and keeps the model that registers and explains more), or one COLMAP model: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV.")
INTRINSICS_OPT = typer.Option(None, "--intrinsics", help="fx,fy,cx,cy of a calibrated camera, in pixels of the photos (all one size): one PINHOLE camera, kept fixed; only poses and points are estimated.")
CAMERA_MODE_OPT = typer.Option("auto", "--camera-mode", help="auto (one camera per image size: one when all photos have the same size), single or per-image.")
SEED_OPT = typer.Option(0, "--seed", help="Random seed of RANSAC and the mapper.")
THREADS_OPT = typer.Option(-1, "--threads", help="CPU threads for structure from motion (-1: all). With 1 the poses are exactly reproducible.")
NUM_SOURCES_OPT = typer.Option(10, "--num-sources", help="Source views kept per view in pair.txt (MVSNet view selection).")
DEPTH_RANGE_OPT = typer.Option(None, "--depth-range", help="MIN,MAX depth for every view, instead of the range from the sparse points.")
BBOX_OPT = typer.Option(None, "--bbox", help="xmin,ymin,zmin,xmax,ymax,zmax of the object in world units; each view's depth range is that of the box.")
MASKS_OPT = typer.Option(None, "--masks", help="Folder of object masks, one PNG per photo (NAME.png or STEM.png for photo NAME, its size, white = keep): no features, depth, points or mesh where a mask is black. Turned with the photo's EXIF orientation.")
MASKS_PARTIAL_OPT = typer.Option(False, "--masks-partial", help="Let some photos go without a mask (by default every photo needs one).")
GEOREFERENCE_OPT = typer.Option("auto", "--georeference", help="The model's frame: auto (turned upright from the cameras' up; in metres, east-north-up around the first photo with GPS, where at least 3 photos carry GPS that fixes the scale to 15 %), gps (as auto, and GPS in at least 3 photos required) or none (the frame structure from motion left). summary.json says what was done and why.")
SCALE_DISTANCE_OPT = typer.Option(None, "--scale-distance", help="PHOTO_A,PHOTO_B,METRES: the distance between the places two photos were taken from, to put a model without usable GPS in metres.")
FROM_OPT = typer.Option(None, "--from", help=f"Redo from this stage on: {', '.join(STAGES)}.")
VERBOSE_OPT = typer.Option(False, "--verbose", help="Show COLMAP's log lines.")


@app.command()
@reports_errors
def reconstruct(
    images: Path = IMAGES_ARG,
    workspace: Path = WORKSPACE_OPT,
    weights: Path = typer.Option(None, "--weights", "-w", help="ET-MVSNet or CasMVSNet checkpoint for the depth stage (--arch). Default: the bundled weights (required while none are bundled)."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when available), cpu or cuda, for depth and fusion."),
    max_width: int = typer.Option(1152, "--max-width", help="Largest network input width for the depth stage."),
    max_height: int = typer.Option(864, "--max-height", help="Largest network input height for the depth stage."),
    num_views: int = typer.Option(5, "--num-views", "-n", help="Views per depth estimate: the reference and its best N-1 sources."),
    arch: str = ARCH_OPT,
    backend: str = BACKEND_OPT,
    ndepths: str = NDEPTHS_OPT,
    depth_ratios: str = DEPTH_RATIOS_OPT,
    input_scale: str = INPUT_SCALE_OPT,
    conf: float = typer.Option(None, "--conf", help="Fusion confidence threshold (default: the one the weights' card recommends, from their calibration; 0.55, the DTU preset, for weights without one)."),
    adapt: float = typer.Option(0.0, "--adapt", help="Before the depth maps, fine-tune a copy of the weights on the scene's own views for at most this many minutes (self-supervised, held by the depth loss on a few synthetic scenes textured with its photos); the copy is kept as WS/depth/adapted.ckpt and reported in summary.json. 0: no adaptation."),
    sky: bool = typer.Option(True, "--sky/--no-sky", help="Leave out fused points and mesh faces that a photo sees on its sky (the smooth, bright, not warm region at the photo's top that the fused points leave empty): the halo of sky-coloured points along the roof lines of outdoor captures. The masks used are written to WS/fused_sky/ (docs/reconstruct.md)."),
    mesh: bool = typer.Option(True, "--mesh/--no-mesh", help="Mesh the fused cloud (Poisson) as the last stage."),
    mesh_depth: int = typer.Option(None, "--mesh-depth", help="Poisson octree depth (default: the mesher's)."),
    mesh_far: float = MESH_FAR_OPT,
    mesh_min_piece: float = MESH_MIN_PIECE_OPT,
    texture: bool = typer.Option(True, "--texture/--no-texture", help="Make the textured model (WS/model/model.obj + .mtl + .png and model.glb) as the last stage."),
    faces: int = typer.Option(200_000, "--faces", help="Faces of the textured model at most (quadric decimation of the mesh; mesh.ply keeps every face)."),
    texture_size: int = typer.Option(4096, "--texture-size", help="Side of the model's square texture in pixels, a power of two from 256 to 16384."),
    texture_views: int = typer.Option(16, "--texture-views", help="Photos each face's texture is blended from, the best first (1: its best photo alone, the sharpest, with the most visible seams and the lowest scores on photos held back; see docs/textured_model.md)."),
    from_stage: str = FROM_OPT,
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
    cluster: str = CLUSTER_OPT,
    ray_address: str = RAY_ADDRESS_OPT,
    ray_actors: int = RAY_ACTORS_OPT,
    ray_cpus: int = RAY_CPUS_OPT,
) -> None:
    """Photos to a point cloud, a mesh and a textured model: poses, views, depth, fusion, mesh, model.

    Each stage is kept in the workspace: run again to resume, --from STAGE to redo. Every run
    ends by writing WS/report.html (open it with `etmvs view WS`).
    """
    from etmvs_cli.reconstruct import (
        DepthStageOptions,
        FusionStageOptions,
        MeshStageOptions,
        ModelStageOptions,
        PipelineOptions,
        run_pipeline,
    )

    on_cluster = cluster_options(cluster, ray_address, ray_actors, ray_cpus)
    options = PipelineOptions(
        sfm=sfm_options(max_image_size, max_features, matcher, camera_model, camera_mode, intrinsics, seed, threads,
                        verbose, mapper=mapper, neighbours=neighbours, guided=guided, masks=masks,
                        masks_partial=masks_partial, georeference=georeference, scale_distance=scale_distance),
        frames=frame_options(frames),
        scene=scene_options(num_sources, depth_range, bbox),
        depth=DepthStageOptions(weights=weights, device=device, num_views=num_views, max_width=max_width,
                                max_height=max_height, adapt_minutes=adapt,
                                ndepths=parse_per_stage(ndepths, parse_int_list, "--ndepths"),
                                depth_ratios=parse_per_stage(depth_ratios, parse_float_list, "--depth-ratios"),
                                input_scale=parse_input_scale(input_scale),
                                arch=arch, backend=backend, cluster=on_cluster),
        fusion=FusionStageOptions(conf=conf, device=device, cluster=on_cluster, sky=sky),
        mesh=MeshStageOptions(enabled=mesh, depth=mesh_depth, far_spacings=mesh_far, min_piece_share=mesh_min_piece),
        model=ModelStageOptions(enabled=texture, faces=faces, texture_size=texture_size, texture_views=texture_views),
    )
    with progress_bar() as bars:
        summary = run_pipeline(workspace, images, options, last_stage="model", from_stage=from_stage,
                               progress=StageBars(bars))
    print_summary(summary, workspace)


@app.command()
@reports_errors
def view(
    workspace: Path = typer.Argument(..., help="A workspace of `etmvs reconstruct`."),
    open_browser: bool = typer.Option(True, "--open/--no-open", help="Open the page in the desktop's web browser (where there is a desktop); the path is printed either way."),
) -> None:
    """Open WS/report.html: the summary, the pictures and the textured model in a 3D view."""
    import os
    import sys
    import webbrowser

    from etmvs_cli.errors import InputError
    from etmvs_cli.reconstruct import Workspace

    ws = Workspace(workspace)
    if not ws.report_path.is_file():
        raise InputError("no report.html in this workspace; run etmvs reconstruct on it first", ws.root)
    if not ws.model_glb_path.is_file():
        console.print("[yellow]note[/]: no textured model in this workspace yet (the model stage has not run); "
                      "the page shows the rest")
    uri = ws.report_path.resolve().as_uri()
    has_desktop = sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if open_browser and has_desktop and webbrowser.open(uri):
        console.print(f"opened {ws.report_path}")
    else:
        typer.echo(str(ws.report_path))
