"""``etmvs fuse``: depth maps of a workspace -> coloured point cloud (and a mesh)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from etmvs_cli.cli.app import app
from etmvs_cli.cli.cluster import CLUSTER_OPT, RAY_ACTORS_OPT, RAY_ADDRESS_OPT, RAY_CPUS_OPT, cluster_options
from etmvs_cli.cli.common import (
    MESH_FAR_OPT,
    MESH_MIN_PIECE_OPT,
    console,
    parse_int_list,
    progress_bar,
    reports_errors,
)
from etmvs_cli.errors import InputError

if TYPE_CHECKING:  # the fusion stack (torch, open3d) is imported when the command runs
    from etmvs_cli.fusion import FusionOptions, FusionResult
    from etmvs_cli.fusion.tiled import TiledResult, TileOptions


@app.command("fuse")
@reports_errors
def fuse(
    workspace: Annotated[Path, typer.Argument(
        help="Folder in the test-output layout (cams/, images/, depth_est/, confidence/, pair.txt), "
             "as `etmvs depth` writes it.")],
    out: Annotated[Path, typer.Option(
        "--out", "-o", help="Point cloud to write: .ply (binary PLY), .las or .laz (LAS 1.4, normals as extra "
                            "dimensions; needs pip install \"etmvs[las]\"). With --tile-points, the name of the "
                            "merged cloud; the tiles go to <out stem>_tiles/.")],
    method: Annotated[str, typer.Option(
        "--method", help="dynamic: dynamic-check fusion (the published DTU numbers); "
                         "pcd: fixed thresholds (see --min-views).")] = "dynamic",
    preset: Annotated[str, typer.Option(
        "--preset", help="weights: what the weights that made the depth maps recommend (WORKSPACE/weights.json: "
                         "the confidence threshold and dynamic-check levels chosen from their calibration), the "
                         "DTU settings where they recommend nothing (the authors' weights); or the authors' test "
                         "settings: dtu, tnt-intermediate or tnt-advanced (their Tanks and Temples scripts' "
                         "per-scene confidence threshold and dynamic-check levels; see --scene). Options given "
                         "explicitly override the preset.")] = "weights",
    scene: Annotated[Optional[str], typer.Option(
        "--scene", help="Scene of a per-scene preset, e.g. Family or Auditorium (default: the name of the "
                        "WORKSPACE folder).")] = None,
    conf: Annotated[Optional[float], typer.Option(
        "--conf", help="Keep pixels with confidence above this (default for dynamic: the threshold the "
                       "weights that made the depth maps recommend, read from WORKSPACE/weights.json, else "
                       "0.55, the DTU preset (also with --preset dtu); 0.9 for pcd; a Tanks and Temples preset "
                       "sets its scene's).")] = None,
    views: Annotated[Optional[str], typer.Option(
        "--views", help="Comma-separated reference views to fuse (default: all of pair.txt).")] = None,
    device: Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")] = "auto",
    workers: Annotated[int, typer.Option(
        "--workers", "-j", help="Reference views fused at once, each in its own thread (0: one per CPU "
                                "thread of PyTorch, at most 4, on the CPU; one on CUDA). The cloud is the same.")] = 0,
    min_views: Annotated[Optional[int], typer.Option(
        "--min-views", help="pcd: sources that must agree (default 5; the original MVSNet rule uses 3).")] = None,
    max_reproj_px: Annotated[Optional[float], typer.Option(
        "--max-reproj-px", help="pcd: largest reprojection error in pixels (default 0.25; MVSNet: 1).")] = None,
    max_rel_depth: Annotated[Optional[float], typer.Option(
        "--max-rel-depth", help="pcd: largest relative depth difference (default 0.001; MVSNet: 0.01).")] = None,
    normals: Annotated[str, typer.Option(
        "--normals", help="depth: from each view's depth map (almost free); open3d: plane fit to the "
                          "20 nearest fused points (smoother, minutes on millions of points); none.")] = "depth",
    mesh: Annotated[Optional[Path], typer.Option(
        "--mesh", help="Also write a Poisson mesh here (.ply, .obj, .off, .stl, .gltf or .glb).")] = None,
    mesh_depth: Annotated[int, typer.Option("--mesh-depth", help="Octree depth of the Poisson solve.")] = 9,
    mesh_trim: Annotated[float, typer.Option(
        "--mesh-trim", help="Drop mesh vertices whose Poisson density is below this quantile.")] = 0.02,
    mesh_far: float = MESH_FAR_OPT,
    mesh_min_piece: float = MESH_MIN_PIECE_OPT,
    save_masks: Annotated[bool, typer.Option(
        "--save-masks", help="Write photometric / geometric / final mask PNGs per view to <out stem>_masks/.")] = False,
    masks: Annotated[Optional[Path], typer.Option(
        "--masks", help="Folder of object masks named like the views (00000000.png), at the depth maps' size "
                        "(white = keep): a point that a view sees on a black pixel is left out, and so is a mesh "
                        "face. Default: WORKSPACE/masks/, which etmvs depth writes where it had masks.")] = None,
    sky: Annotated[bool, typer.Option(
        "--sky", help="Also leave out points (and mesh faces) that a view sees on its sky: the smooth, bright, "
                      "not warm region at the top of its image (WORKSPACE/images/) that the fused points leave "
                      "empty. The masks used go to <out stem>_sky/. Off here, as in the published fusion; "
                      "etmvs reconstruct does it by default.")] = False,
    voxel: Annotated[float, typer.Option(
        "--voxel", help="Merge the fused points in each cube of this edge (scene units) into one, their mean "
                        "position, colour and normal (0: keep every point). Evens out the density where many "
                        "views overlap and shrinks large clouds.")] = 0.0,
    tile_points: Annotated[int, typer.Option(
        "--tile-points", help="Fuse in spatial tiles of at most about this many points each (0: no tiles). "
                              "The fusing process then holds one tile, not the whole cloud: for thousands of "
                              "photos. The tiles (one cloud file each, in --out's format) and their index.json "
                              "go to <out stem>_tiles/; a rerun resumes. Same points as without tiles.")] = 0,
    merge: Annotated[str, typer.Option(
        "--merge", help="With --tile-points, also write the tiles as one cloud at --out: always, never, or "
                        "auto (where it holds at most 50 million points).")] = "auto",
    cluster: str = CLUSTER_OPT,
    ray_address: Optional[str] = RAY_ADDRESS_OPT,
    ray_actors: int = RAY_ACTORS_OPT,
    ray_cpus: int = RAY_CPUS_OPT,
) -> None:
    """Fuse depth maps into a coloured point cloud with normals; statistics go to <out stem>.stats.json."""
    from etmvs_cli.diagnostics import low_keep_notes
    from etmvs_cli.fusion import FusionOptions
    from etmvs_cli.fusion.fuse import preset_settings
    from etmvs_cli.fusion.mesh import MESH_SUFFIXES, MeshOptions, mesh_point_cloud

    from etmvs_cli.io.clouds import check_cloud_path

    check_cloud_path(out)
    if tile_points < 0:
        raise InputError(f"--tile-points must be 0 (no tiles) or positive, got {tile_points}")
    if mesh is not None and tile_points:
        raise InputError("--mesh is not available with --tile-points yet; fuse without tiles to mesh")
    if mesh is not None and mesh.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"mesh format must be one of {', '.join(MESH_SUFFIXES)}", mesh)
    if mesh is not None and normals == "none":
        raise InputError("--mesh needs normals; drop --normals none")
    mesh_options = MeshOptions(depth=mesh_depth, density_quantile=mesh_trim, far_spacings=mesh_far,
                               min_piece_share=mesh_min_piece)
    mesh_options.validate()
    settings = preset_settings(preset, scene or workspace.resolve().name)
    given = {"conf": conf} if conf is not None else {}
    options = FusionOptions(**{**settings, "method": method, **given}, views=parse_int_list(views, "--views"),
                            device=device, min_views=min_views, max_reproj_px=max_reproj_px,
                            max_rel_depth=max_rel_depth, normals=normals, save_masks=save_masks, masks=masks, sky=sky, workers=workers, voxel=voxel,
                            cluster=cluster_options(cluster, ray_address, ray_actors, ray_cpus))
    options.validate()
    if tile_points:
        from etmvs_cli.fusion.tiled import TileOptions

        tile_options = TileOptions(points_per_tile=tile_points, merge=merge)
        tile_options.validate()
        _report_tiled(_fuse_tiled_with_progress(workspace, out, options, tile_options))
        return

    result = _fuse_with_progress(workspace, out, options)
    console.print(f"[green]wrote[/] {result.ply_path} ({result.num_points:,} points from {len(result.views)} views, "
                  f"{result.seconds['total']:.1f} s); statistics in {result.stats_path}")
    for note in low_keep_notes(result.views, options.for_workspace(workspace).confidence_threshold(), options.method):
        console.print(f"[yellow]note[/]: {note}", soft_wrap=True)
    if result.mask_dir is not None:
        console.print(f"masks in {result.mask_dir}")
    if result.outside_masks:
        console.print(f"{result.outside_masks:,} points outside the object masks left out")
    if result.sky_points is not None:
        console.print(f"{result.sky_points:,} points on the sky of some view left out")
    if mesh is not None:
        with console.status("meshing (screened Poisson)"):
            from etmvs_cli.masks import depth_mask_views

            carving = depth_mask_views(workspace, masks)
            if sky:
                from etmvs_cli.sky import read_sky_masks, sky_dir_for

                carving += read_sky_masks(sky_dir_for(result.ply_path), workspace)
            meshed = mesh_point_cloud(result.points, result.normals, result.colors, mesh, mesh_options,
                                      masks=carving)
        console.print(f"[green]wrote[/] {meshed.path} ({meshed.num_vertices:,} vertices, "
                      f"{meshed.num_triangles:,} triangles; {meshed.stray_points:,} stray points far from the rest "
                      "left out)")
        from etmvs_cli.surface.clean import describe_clean

        console.print(f"  mesh clean-up: {describe_clean(meshed.clean)}")


def _fuse_with_progress(workspace: Path, out: Path, options: FusionOptions) -> FusionResult:
    """Run the fusion with a per-view progress bar on a terminal (none when output is redirected)."""
    from etmvs_cli.fusion import ViewStats, fuse_workspace

    if not console.is_terminal:
        return fuse_workspace(workspace, out, options)
    with progress_bar() as bar:
        task = bar.add_task("fusing views", total=None)

        def on_view(done: int, total: int, stats: "ViewStats") -> None:
            bar.update(task, completed=done, total=total,
                       description=f"fusing views (view {stats.view}: {stats.points:,} points)")

        try:
            return fuse_workspace(workspace, out, options, progress=on_view)
        except BaseException:
            bar.live.transient = True  # on failure leave only the error line behind
            raise


def _report_tiled(result: "TiledResult") -> None:
    tiles = sum(1 for count in result.tile_points if count)
    console.print(f"[green]wrote[/] {tiles} tiles to {result.tiles_dir} ({result.num_points:,} points from "
                  f"{len(result.views)} views, {result.seconds['total']:.1f} s); index in {result.index_path}")
    if result.merged is not None:
        console.print(f"[green]wrote[/] {result.merged} (the tiles merged)")
    if result.stats_path is not None:
        console.print(f"statistics in {result.stats_path}")
    if result.outside_masks:
        console.print(f"{result.outside_masks:,} points outside the object masks left out")


_STAGES = {"plan": "planning tiles (sampling views)", "views": "fusing views into tiles",
           "tiles": "writing tiles", "merge": "merging tiles"}


def _fuse_tiled_with_progress(workspace: Path, out: Path, options: "FusionOptions",
                              tile_options: "TileOptions") -> "TiledResult":
    """Tiled fusion with one progress bar per stage on a terminal (none when output is redirected)."""
    from etmvs_cli.fusion.tiled import fuse_tiled

    if not console.is_terminal:
        return fuse_tiled(workspace, out, options, tile_options)
    with progress_bar() as bar:
        tasks: dict[str, int] = {}

        def on_stage(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(_STAGES[stage], total=total)
            bar.update(tasks[stage], completed=done, total=total)

        try:
            return fuse_tiled(workspace, out, options, tile_options, progress=on_stage)
        except BaseException:
            bar.live.transient = True
            raise
