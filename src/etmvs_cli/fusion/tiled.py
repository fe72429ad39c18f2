"""Fusion in spatial tiles: the driver holds an index of the points, never the points.

Three passes, each spread over the workers like untiled fusion (threads here, Ray actors with
``--cluster ray``):

1. **Plan.** Each view's depth map gives a small sample of where its points will lie (pixels
   that pass the photometric test, back-projected; a fixed number of samples over all views, so
   the plan's memory does not grow with the views). :func:`~etmvs_cli.fusion.tiles.plan_tiles`
   splits space until no tile expects more than the point budget.
2. **Views.** Each reference view is fused as without tiles, its points sorted by tile and
   written to ``parts/%08d.npy`` with their tiles' row ranges (``parts/%08d.json``).
3. **Tiles.** Each tile gathers its rows of every view in view order, leaves out what the masks
   leave out (only the views that can see the tile are asked), merges voxels, estimates
   normals where asked, and writes ``tile_%04d.{ply,las,laz}``.

A point belongs to exactly one tile, so the tiles hold the points of the untiled cloud, each once,
and the merged cloud (the tiles' files concatenated, streaming) is that cloud with its points in
tile order. With ``--normals open3d`` a point's neighbours are looked for in its own tile only,
so the normals within a few point spacings of a tile's border may differ from an untiled run's.

Everything is written atomically and a rerun resumes: views whose parts exist and tiles whose
files exist are not done again, as long as the plan's settings are the same.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch

from etmvs_cli.device import resolve_device
from etmvs_cli.errors import EmptyResultError, InputError
from etmvs_cli.fusion.fuse import (
    FusionOptions,
    ViewStats,
    explain_empty,
    fuse_view,
    mask_dir_for,
    remove_stale_temporaries,
    stats_path_for,
)
from etmvs_cli.fusion.normals import estimate_normals
from etmvs_cli.fusion.tiles import TilePlan, box_seen_by, plan_tiles
from etmvs_cli.fusion.voxel import voxel_merge
from etmvs_cli.fusion.workspace import FusionWorkspace
from etmvs_cli.geometry.reprojection import pixels_to_world
from etmvs_cli.io.atomic import atomic_path, write_text_atomic
from etmvs_cli.io.clouds import check_cloud_path, write_cloud
from etmvs_cli.io.las import LAS_SUFFIXES, LasFrame, las_appender
from etmvs_cli.io.ply import concatenate_ply
from etmvs_cli.masks import MaskFile, carve, depth_mask_files
from etmvs_cli.run import ViewJob, intra_op_threads, map_views

MERGES = ("auto", "always", "never")
INDEX_NAME = "index.json"
INDEX_FORMAT = "etmvs-tiles-1"


@dataclass
class TileOptions:
    """How to cut the scene.

    - ``points_per_tile``: the most points a tile is planned to hold (before voxel merging);
      a tile worker holds about 60 bytes a point (twice that with ``--normals open3d``).
    - ``merge``: also write the tiles as one cloud at the output path: ``always``, ``never``,
      or ``auto``: where it holds at most ``merge_limit`` points (a size desktop viewers open).
    - ``sample_points``: samples over all views that the plan is made from.
    - ``keep_parts``: keep the per-view parts once the tiles are written (for inspection).
    """

    points_per_tile: int = 10_000_000
    merge: str = "auto"
    merge_limit: int = 50_000_000
    sample_points: int = 1_000_000
    keep_parts: bool = False

    def validate(self) -> None:
        if self.points_per_tile < 1:
            raise InputError(f"--tile-points must be positive, got {self.points_per_tile}")
        if self.merge not in MERGES:
            raise InputError(f"--merge must be one of {', '.join(MERGES)}, got {self.merge!r}")
        if self.sample_points < 1 or self.merge_limit < 0:
            raise InputError("sample_points must be positive and merge_limit not negative")


@dataclass
class TiledResult:
    """What :func:`fuse_tiled` wrote: the tiles' folder and index, the merged cloud (None when
    not merged), the per-tile point counts, the per-view statistics."""

    tiles_dir: Path
    index_path: Path
    merged: Path | None
    tile_points: list[int]
    views: list[ViewStats]
    stats_path: Path | None
    outside_masks: int | None = None
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def num_points(self) -> int:
        return sum(self.tile_points)


#: ``progress(stage, done, total)``, stage one of "plan", "views", "tiles", "merge"
StageProgress = Callable[[str, int, int], None]


def tiles_dir_for(out: str | Path) -> Path:
    """``cloud.ply`` -> ``cloud_tiles/`` beside it."""
    out = Path(out)
    return out.with_name(out.stem + "_tiles")


def fuse_tiled(workspace: str | Path, out: str | Path, options: FusionOptions | None = None,
               tiles: TileOptions | None = None, progress: StageProgress | None = None) -> TiledResult:
    """Fuse a workspace in tiles into ``<out stem>_tiles/`` (one cloud file per tile, in
    ``out``'s format, and ``index.json``) and, where ``tiles.merge`` says so, ``out``.

    Raises :class:`InputError` for bad input and :class:`EmptyResultError` when no point passes.
    """
    workspace = Path(workspace).resolve()
    out = Path(out).resolve()
    check_cloud_path(out)
    options = (options or FusionOptions()).for_workspace(workspace)
    tiles = tiles or TileOptions()
    options.validate()
    tiles.validate()
    if options.sky:
        raise InputError("--sky is not available with --tile-points yet; fuse without tiles for it")
    report = progress or (lambda stage, done, total: None)
    started = time.perf_counter()
    folder = tiles_dir_for(out)
    mask_dir = mask_dir_for(out) if options.save_masks else None
    remove_stale_temporaries(out, stats_path_for(out), folder, mask_dir)  # those of a killed run
    device = resolve_device(options.device)
    ws = FusionWorkspace(workspace, device, cache_size=options.cache_views)
    views = ws.views if options.views is None else list(options.views)
    unknown = [v for v in views if v not in ws.pairs]
    if unknown:
        raise InputError(f"view {unknown[0]} is not listed in pair.txt", ws.root / "pair.txt")
    if not views:
        raise InputError("no view to fuse (--views is empty)")
    masks = depth_mask_files(workspace, options.masks)  # before any work: a bad mask folder ends the run here
    workers = options.view_workers(device)
    settings = _settings(options, tiles, views, out.suffix.lower())

    with intra_op_threads(1 if workers > 1 and device.type == "cpu" else torch.get_num_threads()):
        plan = _plan(workspace, folder, options, tiles, views, settings, workers, report)
        planned_at = time.perf_counter()
        fused = _fuse_views(workspace, folder, options, plan, views, workers, report, mask_dir)
    fused_at = time.perf_counter()
    if sum(fused.counts) == 0:
        _remove_outputs(folder, out)
        raise EmptyResultError(explain_empty(fused.stats, options))

    frame = LasFrame.for_bounds(fused.lower, fused.upper) if out.suffix.lower() in LAS_SUFFIXES else None
    tile_job = ViewJob(setup=partial(_TileWorker, options, folder, out.suffix.lower(), frame, masks, fused.centres),
                       work=_TileWorker.run, device="cpu", item_name="tile")
    items = [(tile, slices) for tile, slices in enumerate(fused.slices)]
    written = []
    for done, result in enumerate(map_views(tile_job, items, options.cluster, 1), start=1):
        written.append(result)
        report("tiles", done, len(items))
    tiled_at = time.perf_counter()
    tile_points = [entry["points"] for entry in written]
    if sum(tile_points) == 0:
        _remove_outputs(folder, out)
        raise EmptyResultError(f"all {sum(fused.counts):,} fused points fall outside the masks; check that the "
                               "masks are white on the object")

    total = sum(tile_points)
    merge = tiles.merge == "always" or (tiles.merge == "auto" and total <= tiles.merge_limit)
    files = [folder / entry["file"] for entry in written if entry["points"]]
    if merge:
        report("merge", 0, 1)
        _merge(files, out, frame, options.normals != "none")
        report("merge", 1, 1)
    else:
        out.unlink(missing_ok=True)  # a merged cloud of an earlier run would no longer match the tiles
    merged_at = time.perf_counter()

    boxes = plan.bounds()
    index = {"format": INDEX_FORMAT, "settings": settings, "plan": plan.to_dict(), "complete": True,
             "num_points": total, "merged": out.name if merge else None,
             "frame": None if frame is None else {"offsets": frame.offsets, "scales": frame.scales},
             "tiles": [{"tile": entry["tile"], "file": entry["file"] if entry["points"] else None,
                        "points": entry["points"], "lower": entry["lower"], "upper": entry["upper"],
                        "region": [_finite_or_none(boxes[entry["tile"]][0]), _finite_or_none(boxes[entry["tile"]][1])]}
                       for entry in written]}
    index_path = folder / INDEX_NAME
    write_text_atomic(index_path, json.dumps(index, indent=1) + "\n")
    if not tiles.keep_parts:
        shutil.rmtree(folder / "parts", ignore_errors=True)
    outside = None
    if any(entry["outside_masks"] is not None for entry in written):
        outside = sum(entry["outside_masks"] or 0 for entry in written)
    seconds = {"plan": planned_at - started, "views": fused_at - planned_at, "tiles": tiled_at - fused_at,
               "merge": merged_at - tiled_at, "total": time.perf_counter() - started}
    stats_path = None
    if options.write_stats:
        stats_path = stats_path_for(out)
        document = {"workspace": str(workspace), "cloud": str(out) if merge else None, "tiles": str(folder),
                    "method": options.method, "conf": options.confidence_threshold(),
                    "rule": options.rule().describe(), "from_weights": list(options.from_weights),
                    "num_points": total, "num_tiles": plan.num_tiles, "num_views": len(fused.stats),
                    "outside_masks": outside, "voxel": options.voxel,
                    "seconds": {k: round(v, 4) for k, v in seconds.items()},
                    "views": [vars(v) | {"seconds": round(v.seconds, 4)} for v in fused.stats]}
        write_text_atomic(stats_path, json.dumps(document, indent=2) + "\n")
    # those of a worker killed in this run (Ray started it again; its tiles were done again)
    remove_stale_temporaries(out, stats_path, folder, mask_dir)
    return TiledResult(tiles_dir=folder, index_path=index_path, merged=out if merge else None,
                       tile_points=tile_points, views=fused.stats, stats_path=stats_path, outside_masks=outside,
                       seconds=seconds)


def _settings(options: FusionOptions, tiles: TileOptions, views: list[int], suffix: str) -> dict:
    """What the plan and the parts depend on: a rerun with other settings starts over."""
    return {"method": options.method, "conf": options.confidence_threshold(), "rule": options.rule().describe(),
            "views": views, "normals": options.normals, "voxel": options.voxel,
            "masks": None if options.masks is None else str(Path(options.masks).resolve()),
            "points_per_tile": tiles.points_per_tile, "sample_points": tiles.sample_points, "format": suffix}


def _remove_outputs(folder: Path, out: Path) -> None:
    shutil.rmtree(folder, ignore_errors=True)
    out.unlink(missing_ok=True)


def _finite_or_none(corner: list[float]) -> list[float | None]:
    return [float(c) if np.isfinite(c) else None for c in corner]


# --- pass 1: the plan ---------------------------------------------------------------------------
def _plan(workspace: Path, folder: Path, options: FusionOptions, tiles: TileOptions, views: list[int],
          settings: dict, workers: int, report: StageProgress) -> TilePlan:
    """The plan of an earlier run with the same settings, else a new one (the old parts removed)."""
    index_path = folder / INDEX_NAME
    if index_path.is_file():
        try:
            earlier = json.loads(index_path.read_text())
        except (OSError, ValueError):
            earlier = {}
        if earlier.get("format") == INDEX_FORMAT and earlier.get("settings") == settings:
            return TilePlan.from_dict(earlier["plan"])
    shutil.rmtree(folder, ignore_errors=True)
    per_view = max(16, tiles.sample_points // len(views))
    job = ViewJob(setup=partial(_open_workspace, workspace, options),
                  work=partial(_sample_view, conf=options.confidence_threshold(), count=per_view),
                  device=options.device)
    samples, weights = [], []
    for done, (points, weight) in enumerate(map_views(job, views, options.cluster, workers), start=1):
        samples.append(points)
        weights.append(np.full(len(points), weight))
        report("plan", done, len(views))
    plan = plan_tiles(np.concatenate(samples), np.concatenate(weights), tiles.points_per_tile, options.voxel)
    write_text_atomic(index_path, json.dumps({"format": INDEX_FORMAT, "settings": settings, "plan": plan.to_dict(),
                                              "complete": False}, indent=1) + "\n")
    return plan


def _open_workspace(root: Path, options: FusionOptions) -> FusionWorkspace:
    return FusionWorkspace(root, resolve_device(options.device), cache_size=options.cache_views)


def _sample_view(ws: FusionWorkspace, view: int, conf: float, count: int) -> tuple[np.ndarray, float]:
    """Up to ``count`` evenly spread pixels of ``view`` that pass the photometric test,
    back-projected: (K, 3) float32, and how many such pixels each stands for."""
    depth, confidence = ws.depth(view), ws.confidence(view)
    passing = torch.from_numpy(np.flatnonzero(((depth > 0) & (confidence > conf)).cpu().numpy().ravel()))
    if not len(passing):
        return np.zeros((0, 3), np.float32), 0.0
    chosen = passing[torch.linspace(0, len(passing) - 1, min(count, len(passing))).round().long()]
    height, width = depth.shape
    pixels = ws.pixel_coordinates(height, width).index_select(1, chosen.to(depth.device)).to(torch.float64)
    cam = ws.camera(view)
    world = pixels_to_world(pixels, depth.flatten().index_select(0, chosen.to(depth.device)).to(torch.float64),
                            torch.from_numpy(cam.intrinsic).to(depth.device, torch.float64),
                            torch.from_numpy(cam.extrinsic).to(depth.device, torch.float64))
    return world.T.cpu().numpy().astype(np.float32), len(passing) / len(chosen)


# --- pass 2: the views ----------------------------------------------------------------------------
@dataclass
class _FusedViews:
    """What the driver keeps of pass 2: per-view statistics, per-tile (view, start, count) row
    ranges in view order, the points' bounds, the points and the camera centre per view."""

    stats: list[ViewStats]
    slices: list[list[tuple[int, int, int]]]
    lower: np.ndarray
    upper: np.ndarray
    counts: list[int]
    centres: dict[int, list[float]]


def _fuse_views(workspace: Path, folder: Path, options: FusionOptions, plan: TilePlan, views: list[int],
                workers: int, report: StageProgress, mask_dir: Path | None) -> _FusedViews:
    job = ViewJob(setup=partial(_open_workspace, workspace, options),
                  work=partial(_fuse_view_into_tiles, options=options, plan=plan, parts=folder / "parts",
                               mask_dir=mask_dir),
                  device=options.device)
    fused = _FusedViews(stats=[], slices=[[] for _ in range(plan.num_tiles)], lower=np.full(3, np.inf),
                        upper=np.full(3, -np.inf), counts=[], centres={})
    for done, record in enumerate(map_views(job, views, options.cluster, workers), start=1):
        stats = ViewStats(**record["stats"])
        fused.stats.append(stats)
        fused.counts.append(stats.points)
        fused.centres[stats.view] = record["centre"]
        for tile, start, count in record["tiles"]:
            fused.slices[tile].append((stats.view, start, count))
        if stats.points:
            fused.lower = np.minimum(fused.lower, record["lower"])
            fused.upper = np.maximum(fused.upper, record["upper"])
        report("views", done, len(views))
    return fused


def part_dtype(normals: bool) -> np.dtype:
    """The rows of a view's part file: x, y, z (float32), nx, ny, nz with normals, red, green, blue."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    return np.dtype(fields + [("red", "u1"), ("green", "u1"), ("blue", "u1")])


def _fuse_view_into_tiles(ws: FusionWorkspace, view: int, options: FusionOptions, plan: TilePlan, parts: Path,
                          mask_dir: Path | None) -> dict:
    """Fuse one view and write its points sorted by tile; the record of an earlier run where
    its part is complete."""
    record_path = parts / f"{view:08d}.json"
    if record_path.is_file() and (parts / f"{view:08d}.npy").is_file():
        return json.loads(record_path.read_text())
    started = time.perf_counter()
    fused = fuse_view(ws, view, options.rule(), options.confidence_threshold(), options, mask_dir)
    tile = plan.assign(fused.points)
    order = np.argsort(tile, kind="stable")
    rows = np.empty(len(order), dtype=part_dtype(fused.normals is not None))
    rows["x"], rows["y"], rows["z"] = fused.points[order].T
    if fused.normals is not None:
        rows["nx"], rows["ny"], rows["nz"] = fused.normals[order].T
    rows["red"], rows["green"], rows["blue"] = fused.colors[order].T
    with atomic_path(parts / f"{view:08d}.npy") as tmp:
        np.save(tmp, rows)
    tiles, starts = np.unique(tile[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    record = {"stats": fused.stats | {"seconds": time.perf_counter() - started},
              "tiles": [[int(t), int(s), int(e - s)] for t, s, e in zip(tiles, starts, ends)],
              "centre": fused.centre.tolist(),  # what an untiled run orients open3d normals towards
              "lower": fused.points.min(axis=0).tolist() if len(order) else None,
              "upper": fused.points.max(axis=0).tolist() if len(order) else None}
    write_text_atomic(record_path, json.dumps(record) + "\n")
    return record


# --- pass 3: the tiles ----------------------------------------------------------------------------
class _TileWorker:
    """Gathers, carves, merges and writes tiles; opened once per worker. Of the workspace's
    masks (found once, by the driver) a tile reads only those of the views that can see it."""

    def __init__(self, options: FusionOptions, folder: Path, suffix: str, frame: LasFrame | None,
                 masks: list[MaskFile], centres: dict[int, list[float]]):
        self.options, self.folder, self.suffix, self.frame, self.masks = options, folder, suffix, frame, masks
        self.centres = {view: np.asarray(centre, dtype=np.float32) for view, centre in centres.items()}

    def run(self, item: tuple[int, list[tuple[int, int, int]]]) -> dict:
        tile, slices = item
        name = f"tile_{tile:04d}{self.suffix}"
        record_path = self.folder / f"tile_{tile:04d}.json"
        if record_path.is_file():
            record = json.loads(record_path.read_text())
            if record["points"] == 0 or (self.folder / name).is_file():
                return record
        points, colors, normals, sources = self._gather(slices)
        outside = None
        if self.masks:
            keep = carve(points, self._masked_views(points))
            outside = int((~keep).sum())
            points, colors, sources = points[keep], colors[keep], sources[keep]
            normals = None if normals is None else normals[keep]
        if self.options.voxel > 0 and len(points):
            merged = voxel_merge(points, colors, normals, self.options.voxel)
            points, colors, normals, sources = merged.points, merged.colors, merged.normals, sources[merged.first]
        if self.options.normals == "open3d":
            viewpoints = (np.stack([self.centres[v] for v in sources.tolist()]) if len(points)
                          else np.zeros((0, 3), np.float32))
            normals = estimate_normals(points, viewpoints, self.options.normal_neighbours)
        if len(points):
            write_cloud(self.folder / name, points, colors, normals, frame=self.frame)
        record = {"tile": tile, "file": name, "points": len(points), "outside_masks": outside,
                  "lower": points.min(axis=0).tolist() if len(points) else None,
                  "upper": points.max(axis=0).tolist() if len(points) else None}
        write_text_atomic(record_path, json.dumps(record) + "\n")
        return record

    def _gather(self, slices: list[tuple[int, int, int]]):
        """The tile's rows of every view, in view order: points (N, 3) float32, colours (N, 3)
        uint8, normals (N, 3) or None, and the view (N,) each came from."""
        normals = self.options.normals == "depth"
        parts = [np.load(self.folder / "parts" / f"{view:08d}.npy", mmap_mode="r")[start:start + count]
                 for view, start, count in slices]
        rows = np.concatenate(parts) if parts else np.empty(0, dtype=part_dtype(normals))
        points = np.stack([rows["x"], rows["y"], rows["z"]], axis=1)
        colors = np.stack([rows["red"], rows["green"], rows["blue"]], axis=1)
        sources = np.repeat([view for view, _, _ in slices], [count for _, _, count in slices]).astype(np.int64)
        return points, colors, (np.stack([rows["nx"], rows["ny"], rows["nz"]], axis=1) if normals else None), sources

    def _masked_views(self, points: np.ndarray) -> list:
        """The masks of the views that can see the tile's points (the others cannot leave one out)."""
        if not len(points):
            return []
        lower, upper = points.min(axis=0).astype(np.float64), points.max(axis=0).astype(np.float64)
        return [mask.load() for mask in self.masks
                if box_seen_by(lower, upper, mask.intrinsic, mask.extrinsic, mask.size[1], mask.size[0])]


def _merge(files: list[Path], out: Path, frame: LasFrame | None, normals: bool) -> None:
    """The tiles' files one after the other into ``out``, streaming."""
    if out.suffix.lower() in LAS_SUFFIXES:
        with las_appender(out, frame, normals) as merged:
            for path in files:
                merged.append_file(path)
    else:
        concatenate_ply(files, out)
