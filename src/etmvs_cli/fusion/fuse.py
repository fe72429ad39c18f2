"""Depth-map fusion: per-view consistency checks, then one coloured point cloud.

Views are processed one at a time (streaming): a view's depth map is checked against all of its
``pair.txt`` sources at once, as tensors on the chosen device, in chunks of pixels, so the working
memory does not grow with the number of views. Only pixels that pass the photometric test
(confidence above the threshold) and have a positive depth are checked geometrically; the others
could not be kept anyway.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from etmvs_cli.device import resolve_device
from etmvs_cli.errors import EmptyResultError, InputError
from etmvs_cli.fusion.consistency import ConsistencyRule, average_depth
from etmvs_cli.fusion.dynamic import DynamicCheck
from etmvs_cli.fusion.normals import depth_map_normals, estimate_normals
from etmvs_cli.fusion.pcd import FixedThresholdCheck
from etmvs_cli.fusion.voxel import voxel_merge
from etmvs_cli.fusion.workspace import FusionWorkspace
from etmvs_cli.geometry.reprojection import (
    pixels_to_world,
    reproject_through_sources,
    reprojection_errors,
    round_trip_cameras,
)
from etmvs_cli.io.atomic import (
    atomic_path,
    remove_temporaries,
    remove_temporaries_of,
    write_text_atomic,
)
from etmvs_cli.io.clouds import check_cloud_path, write_cloud
from etmvs_cli.run import ClusterOptions, ViewJob, intra_op_threads, map_views
from etmvs_cli.weights.record import (
    WEIGHTS_RECORD,
    checkpoint_fusion_conf,
    checkpoint_fusion_rule,
    read_weights_record,
)

METHODS = ("dynamic", "pcd")
DEFAULT_CONF = {"dynamic": 0.55, "pcd": 0.9}
#: The photometric threshold CasMVSNet's authors fuse with (their test script's ``--conf``): its
#: confidence sums the probability of four planes, higher than ET-MVSNet's one-plane maximum.
CASMVSNET_CONF = 0.9
NORMALS = ("open3d", "depth", "none")
PCD_DEFAULTS = {"min_views": 5, "max_reproj_px": 0.25, "max_rel_depth": 0.001}
#: The dynamic check's DTU settings (:class:`FusionOptions` defaults), what a weights card's
#: ``"fusion_rule"`` replaces.
DTU_DYNAMIC = {"first_level": 1, "pixel_step": 0.5, "relative_step": None, "keep_reference_above": 0.75}
MAX_AUTO_WORKERS = 4  # each view in flight holds its chunk intermediates (~50 MB) and source stack


def _tnt(first_level: int, conf: float, pixel_step: float, relative_step: float) -> dict:
    """One scene's settings in the authors' Tanks and Temples scripts (``s``, ``conf``, ``dist``,
    ``rel_diff``): levels i = 1..10 within ``i * pixel_step`` px and ``i * relative_step``, the
    witness test from level ``first_level`` on, no reference-depth rule."""
    return {"method": "dynamic", "conf": conf, "first_level": first_level, "pixel_step": pixel_step,
            "relative_step": relative_step, "keep_reference_above": None, "follow_weights": False}


#: Fusion settings as :class:`FusionOptions` fields, by preset and scene ("*": every scene).
#: "weights" (the default) takes what the depth maps' weights recommend (``weights.json``) and
#: the DTU settings for the rest; the others are the authors' test scripts: "dtu"
#: (test_dtu_dypcd.py) and the Tanks and Temples per-scene tables of test_dypcd_tnt_inter.py and
#: test_dypcd_tnt_adv.py.
PRESETS: dict[str, dict[str, dict]] = {
    "weights": {"*": {}},
    "dtu": {"*": {"follow_weights": False}},
    "tnt-intermediate": {
        "Family": _tnt(2, 0.35, 1 / 8, 1 / 1500), "Francis": _tnt(4, 0.4, 1 / 4, 1 / 1500),
        "Horse": _tnt(2, 0.2, 1 / 2, 1 / 1000), "Lighthouse": _tnt(3, 0.75, 1 / 4, 1 / 1000),
        "M60": _tnt(2, 0.4, 1 / 4, 1 / 1600), "Panther": _tnt(2, 0.3, 1 / 4, 1 / 1500),
        "Playground": _tnt(3, 0.4, 1 / 4, 1 / 1600), "Train": _tnt(3, 0.4, 1 / 4, 1 / 1600),
    },
    "tnt-advanced": {
        "Auditorium": _tnt(1, 0.1, 1 / 2, 1 / 1000), "Ballroom": _tnt(2, 0.05, 1 / 4, 1 / 1300),
        "Courtroom": _tnt(1, 0.2, 1 / 4, 1 / 1500), "Museum": _tnt(1, 0.25, 1 / 4, 1 / 1500),
        "Palace": _tnt(1, 0.15, 1 / 4, 1 / 1500), "Temple": _tnt(1, 0.15, 1 / 4, 1 / 1500),
    },
}


def preset_settings(preset: str, scene: str | None = None) -> dict:
    """The :class:`FusionOptions` fields of ``preset`` for ``scene``; :class:`InputError` naming
    the scenes a per-scene preset knows."""
    if preset not in PRESETS:
        raise InputError(f"--preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    table = PRESETS[preset]
    if "*" in table:
        return dict(table["*"])
    if scene not in table:
        raise InputError(f"--preset {preset} has settings for the scenes {', '.join(table)}, not for "
                         f"{scene!r}; name one with --scene")
    return dict(table[scene])


@dataclass
class FusionOptions:
    """How to fuse. ``None`` thresholds take the method's defaults.

    - ``method``: ``"dynamic"`` (the published DTU rule) or ``"pcd"`` (fixed thresholds).
    - ``conf``: photometric threshold, keep ``confidence > conf`` (0.55 dynamic, 0.9 pcd).
    - ``views``: reference views to fuse (default: every view of ``pair.txt``); their sources
      are always all the ``pair.txt`` sources.
    - ``min_views``, ``max_reproj_px``, ``max_rel_depth``: the pcd rule (5, 0.25, 0.001; the
      original MVSNet rule is 3, 1, 0.01); not used by ``dynamic``.
    - ``keep_reference_above``: dynamic only, confidence above which a pixel keeps its own depth.
    - ``first_level``, ``pixel_step``, ``relative_step``: dynamic only, see
      :class:`~etmvs_cli.fusion.dynamic.DynamicCheck` (1, 0.5 and None, DTU's rule; the
      Tanks and Temples presets set them per scene, see :data:`PRESETS`).
    - ``follow_weights``: for the dynamic rule, take what the weights behind the depth maps
      recommend (the workspace's ``weights.json``): their threshold when ``conf`` is None,
      their levels when the four dynamic settings above are DTU's (see :meth:`for_workspace`).
    - ``normals``: ``"depth"`` (from each view's depth map, almost free), ``"open3d"`` (plane
      fit to the ``normal_neighbours`` nearest fused points, minutes on a DTU-sized scan) or
      ``"none"``; meshing needs normals.
    - ``save_masks``: write per-view mask PNGs (the geometric test then runs on every pixel).
    - ``masks``: a folder of object masks ``%08d.png`` at the depth maps' size; by default the
      workspace's own ``masks/`` where the depth stage wrote them. A fused point that a view
      sees on a masked pixel is left out (:func:`etmvs_cli.masks.carve`).
    - ``sky``: also leave out a fused point that a view sees on its sky (:mod:`etmvs_cli.sky`:
      the smooth, bright, not warm region at the top of the photo that the fused points leave
      empty): the halo of sky-coloured points along roof lines. The masks used are written to
      ``<stem>_sky/`` beside the cloud.
    - ``voxel``: merge the fused points that share a cell of a grid with this edge (world
      units) into one, their mean (:mod:`etmvs_cli.fusion.voxel`); 0 keeps every point.
    - ``workers``: reference views fused at the same time, each in its own thread with
      single-threaded tensor operations (0: one per PyTorch CPU thread, at most 4, on the CPU;
      one on CUDA); the result does not depend on it.
    - ``chunk_pairs``: pixel-source pairs per tensor batch (about 1 MB per float32
      intermediate: large enough that per-batch overhead is small, small enough to bound
      memory); ``cache_views``: depth maps kept on the device.
    """

    method: str = "dynamic"
    conf: float | None = None
    views: list[int] | None = None
    device: str = "auto"
    min_views: int | None = None
    max_reproj_px: float | None = None
    max_rel_depth: float | None = None
    keep_reference_above: float | None = 0.75
    first_level: int = 1
    pixel_step: float = 0.5
    relative_step: float | None = None
    follow_weights: bool = True
    normals: str = "depth"
    normal_neighbours: int = 20
    save_masks: bool = False
    masks: Path | None = None
    sky: bool = False
    voxel: float = 0.0
    write_stats: bool = True
    workers: int = 0
    chunk_pairs: int = 1 << 18
    cache_views: int = 24
    cluster: ClusterOptions = field(default_factory=ClusterOptions)
    #: what :meth:`for_workspace` took from the weights' record: "conf" and/or "rule"
    from_weights: tuple[str, ...] = ()

    def confidence_threshold(self) -> float:
        return DEFAULT_CONF[self.method] if self.conf is None else float(self.conf)

    def for_workspace(self, workspace: str | Path) -> FusionOptions:
        """These options settled for ``workspace``. With ``follow_weights`` and the dynamic rule,
        what the weights behind its depth maps recommend (``weights.json``) fills in what was
        not chosen: their threshold (chosen from their calibration) when ``conf`` is None, their
        levels (chosen on held-out scenes, :mod:`etmvs_cli.fusion.calibration`) when the
        dynamic settings are DTU's. Weights that recommend nothing keep the DTU preset, but for
        CasMVSNet's threshold (:data:`CASMVSNET_CONF`) where the maps come from a CasMVSNet."""
        if not self.follow_weights or self.method != "dynamic" or self.from_weights:
            return self
        record = read_weights_record(workspace) or {}
        changes: dict = {}
        taken: list[str] = []
        conf = checkpoint_fusion_conf(record) if self.conf is None else None
        if conf is None and self.conf is None and str(record.get("architecture", "")).startswith("casmvsnet"):
            conf = CASMVSNET_CONF
        if conf is not None:
            changes["conf"] = conf
            taken.append("conf")
        rule = checkpoint_fusion_rule(record, Path(workspace) / WEIGHTS_RECORD)
        if rule is not None and all(getattr(self, key) == value for key, value in DTU_DYNAMIC.items()):
            changes |= rule
            taken.append("rule")
        return replace(self, **changes, from_weights=tuple(taken)) if changes else self

    def rule(self) -> ConsistencyRule:
        """The consistency rule these options describe; :class:`InputError` when they disagree."""
        if self.method not in METHODS:
            raise InputError(f"--method must be one of {', '.join(METHODS)}, got {self.method!r}")
        pcd_values = {"min_views": self.min_views, "max_reproj_px": self.max_reproj_px,
                      "max_rel_depth": self.max_rel_depth}
        if self.method == "pcd":
            chosen = {k: PCD_DEFAULTS[k] if v is None else v for k, v in pcd_values.items()}
            return FixedThresholdCheck(**chosen)
        given = [f"--{k.replace('_', '-')}" for k, v in pcd_values.items() if v is not None]
        if given:
            raise InputError(f"{', '.join(given)} only apply to --method pcd")
        return DynamicCheck(keep_reference_above=self.keep_reference_above, first_level=self.first_level,
                            pixel_step=self.pixel_step, relative_step=self.relative_step)

    def validate(self) -> None:
        self.rule()
        conf = self.confidence_threshold()
        if not np.isfinite(conf):
            raise InputError(f"--conf must be a number, got {conf}")
        if self.normals not in NORMALS:
            raise InputError(f"--normals must be one of {', '.join(NORMALS)}, got {self.normals!r}")
        if self.chunk_pairs < 1 or self.cache_views < 1 or self.normal_neighbours < 3:
            raise InputError("chunk_pairs and cache_views must be positive, normal_neighbours at least 3")
        if not np.isfinite(self.voxel) or self.voxel < 0:
            raise InputError(f"--voxel must be 0 (keep every point) or a positive size, got {self.voxel}")
        if self.workers < 0:
            raise InputError(f"--workers must be 0 (automatic) or more, got {self.workers}")
        self.cluster.validate()

    def view_workers(self, device: torch.device) -> int:
        """How many reference views to fuse at once on ``device`` (see ``workers``)."""
        if self.workers > 0:
            return self.workers
        return 1 if device.type != "cpu" else max(1, min(torch.get_num_threads(), MAX_AUTO_WORKERS))


@dataclass
class ViewStats:
    """What fusion did with one reference view.

    ``photometric``: share of the view's pixels with a positive depth and ``confidence > conf``;
    ``geometric``: share of those that also pass the geometric test; ``final``: share of all
    pixels kept (= photometric x geometric); ``points``: how many.
    """

    view: int
    sources: int
    width: int
    height: int
    photometric: float
    geometric: float
    final: float
    points: int
    seconds: float


@dataclass
class FusedCloud:
    """Fused points in memory: ``points`` (N, 3) float32, ``colors`` (N, 3) uint8 RGB,
    ``normals`` (N, 3) when computed from the depth maps, per-view stats, and ``centres`` (V, 3)
    the camera centre of each fused view (in the order of ``views``)."""

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray | None
    views: list[ViewStats]
    centres: np.ndarray

    @property
    def num_points(self) -> int:
        return len(self.points)

    @property
    def viewpoints(self) -> np.ndarray:
        """(N, 3) float32: the centre of the camera each point came from."""
        return np.repeat(self.centres, [v.points for v in self.views], axis=0)


@dataclass
class FusionResult:
    """What :func:`fuse_workspace` wrote and found."""

    ply_path: Path
    stats_path: Path | None
    mask_dir: Path | None
    views: list[ViewStats]
    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray | None
    seconds: dict[str, float] = field(default_factory=dict)
    #: fused points left out because a view's mask covers them (None: no masks)
    outside_masks: int | None = None
    #: fused points left out because a view sees them on its sky (None: ``sky`` off)
    sky_points: int | None = None

    @property
    def num_points(self) -> int:
        return len(self.points)


ProgressCallback = Callable[[int, int, ViewStats], None]


def stats_path_for(ply_path: str | Path) -> Path:
    """``cloud.ply`` -> ``cloud.stats.json`` beside it."""
    ply_path = Path(ply_path)
    return ply_path.with_name(ply_path.stem + ".stats.json")


def mask_dir_for(ply_path: str | Path) -> Path:
    """``cloud.ply`` -> ``cloud_masks/`` beside it."""
    ply_path = Path(ply_path)
    return ply_path.with_name(ply_path.stem + "_masks")


def fuse_workspace(
    workspace: str | Path,
    out_ply: str | Path,
    options: FusionOptions | None = None,
    progress: ProgressCallback | None = None,
    comments: Sequence[str] = (),
) -> FusionResult:
    """Fuse a workspace into ``out_ply``: binary PLY (x, y, z, normals, red, green, blue; with
    ``comments`` in its header), or LAS / LAZ where it is named so (:mod:`etmvs_cli.io.clouds`).

    Also writes ``<stem>.stats.json`` beside it (unless ``options.write_stats`` is off) and, with
    ``options.save_masks``, ``<stem>_masks/%08d_{photo,geo,final}.png``. Raises
    :class:`InputError` for bad input and :class:`EmptyResultError` when no point passes; in
    both cases no cloud is written. ``progress(done, total, view_stats)`` is called after each view.
    """
    options = (options or FusionOptions()).for_workspace(workspace)
    out_ply = Path(out_ply)
    check_cloud_path(out_ply)
    started = time.perf_counter()
    mask_dir = mask_dir_for(out_ply) if options.save_masks else None
    stats_path = stats_path_for(out_ply) if options.write_stats else None
    remove_stale_temporaries(out_ply, stats_path, mask_dir)
    cloud = fuse_cloud(workspace, options, progress=progress, mask_dir=mask_dir)
    if cloud.num_points == 0:
        raise EmptyResultError(explain_empty(cloud.views, options))
    keep = _inside_masks(cloud, workspace, options)
    outside = None if keep is None else int((~keep).sum())
    on_sky = None
    if not options.sky:
        from etmvs_cli.sky import sky_dir_for

        shutil.rmtree(sky_dir_for(out_ply), ignore_errors=True)  # a run with --sky wrote them
    else:
        below_sky = _below_sky(cloud.points if keep is None else cloud.points[keep], workspace, out_ply)
        on_sky = int((~below_sky).sum())
        keep = below_sky if keep is None else _within(keep, below_sky)
    points, colors, normals = cloud.points, cloud.colors, cloud.normals
    viewpoints = cloud.viewpoints if options.normals == "open3d" else None
    if keep is not None:
        points, colors = points[keep], colors[keep]
        normals = None if normals is None else normals[keep]
        viewpoints = None if viewpoints is None else viewpoints[keep]
    if options.voxel > 0:
        merged = voxel_merge(points, colors, normals, options.voxel)
        points, colors, normals = merged.points, merged.colors, merged.normals
        viewpoints = None if viewpoints is None else viewpoints[merged.first]
    fused_at = time.perf_counter()
    if options.normals == "open3d":
        normals = estimate_normals(points, viewpoints, options.normal_neighbours)
    normals_at = time.perf_counter()
    write_cloud(out_ply, points, colors=colors, normals=normals, comments=comments)
    written_at = time.perf_counter()
    seconds = {"fusion": fused_at - started, "normals": normals_at - fused_at,
               "write": written_at - normals_at, "total": written_at - started}
    if stats_path is not None:
        document = _stats_document(workspace, out_ply, cloud, options, seconds)
        if outside is not None:
            document.update(num_points=len(points), outside_masks=outside)
        if on_sky is not None:
            document.update(num_points=len(points), sky_points=on_sky)
        if options.voxel > 0:
            document.update(num_points=len(points), voxel=options.voxel)
        write_text_atomic(stats_path, json.dumps(document, indent=2) + "\n")
    remove_stale_temporaries(out_ply, stats_path, mask_dir)  # those of a view worker killed in this run
    return FusionResult(ply_path=out_ply, stats_path=stats_path, mask_dir=mask_dir, views=cloud.views,
                        points=points, colors=colors, normals=normals, seconds=seconds,
                        outside_masks=outside, sky_points=on_sky)


def _inside_masks(cloud: FusedCloud, workspace: str | Path, options: FusionOptions) -> np.ndarray | None:
    """(N,) bool: the cloud's points that no view's mask leaves out (:func:`etmvs_cli.masks.carve`);
    ``None`` where the workspace has no masks. Raises :class:`EmptyResultError` when the masks
    leave out every point."""
    from etmvs_cli.masks import carve, depth_mask_views

    views = depth_mask_views(workspace, options.masks)
    if not views:
        return None
    keep = carve(cloud.points, views)
    if not keep.any():
        raise EmptyResultError(f"all {cloud.num_points:,} fused points fall outside the masks of "
                               f"{len(views)} view(s); check that the masks are white on the object")
    return keep


def _below_sky(points: np.ndarray, workspace: str | Path, out_ply: Path) -> np.ndarray:
    """(N,) bool: which of ``points`` (N, 3) no view sees on its sky (:mod:`etmvs_cli.sky`);
    the sky masks go to ``<stem>_sky/`` beside ``out_ply``. Raises :class:`EmptyResultError`
    when every point is on some view's sky."""
    from etmvs_cli.sky import carve_sky, sky_dir_for, write_sky_masks

    keep, views = carve_sky(points, workspace)
    write_sky_masks(sky_dir_for(out_ply), views)
    if len(points) and not keep.any():
        raise EmptyResultError(f"every one of the {len(points):,} fused points lies on the sky of some view")
    return keep


def _within(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Two keep masks, ``second`` over the points ``first`` kept -> one over all of them."""
    combined = first.copy()
    combined[np.flatnonzero(first)] = second
    return combined


def remove_stale_temporaries(out: Path, stats_path: Path | None, *folders: Path | None) -> None:
    """Remove the hidden temporaries that killed writes of these outputs left behind: beside the
    cloud and its statistics only their own, in the output's own ``folders`` (masks, tiles) all."""
    for path in (out, stats_path):
        if path is not None:
            remove_temporaries_of(path)
    for folder in folders:
        if folder is not None:
            remove_temporaries(folder)


def fuse_cloud(
    workspace: str | Path,
    options: FusionOptions | None = None,
    progress: ProgressCallback | None = None,
    mask_dir: Path | None = None,
) -> FusedCloud:
    """Run the consistency checks of every reference view; return the points in memory."""
    options = (options or FusionOptions()).for_workspace(workspace)
    options.validate()
    rule = options.rule()
    conf = options.confidence_threshold()
    device = resolve_device(options.device)
    ws = FusionWorkspace(workspace, device, cache_size=options.cache_views)
    views = ws.views if options.views is None else list(options.views)
    unknown = [v for v in views if v not in ws.pairs]
    if unknown:
        raise InputError(f"view {unknown[0]} is not listed in pair.txt", ws.root / "pair.txt")
    if not views:
        raise InputError("no view to fuse (--views is empty)")

    mask_dir = mask_dir.resolve() if mask_dir is not None else None
    job = ViewJob(setup=partial(_open_workspace, Path(workspace).resolve(), options),
                  work=partial(_fuse_timed, rule=rule, conf=conf, options=options, mask_dir=mask_dir),
                  device=options.device)
    workers = options.view_workers(device)
    points, colors, centres, normals, stats = [], [], [], [], []
    with intra_op_threads(1 if workers > 1 and device.type == "cpu" else torch.get_num_threads()):
        for done, (fused, seconds) in enumerate(map_views(job, views, options.cluster, workers), start=1):
            points.append(fused.points)
            colors.append(fused.colors)
            normals.append(fused.normals)
            centres.append(fused.centre)
            view_stats = ViewStats(seconds=seconds, **fused.stats)
            stats.append(view_stats)
            if progress is not None:
                progress(done, len(views), view_stats)
    return FusedCloud(points=_concatenate(points), colors=_concatenate(colors),
                      normals=_concatenate(normals) if options.normals == "depth" else None, views=stats,
                      centres=np.stack(centres))


def _open_workspace(root: Path, options: FusionOptions) -> FusionWorkspace:
    return FusionWorkspace(root, resolve_device(options.device), cache_size=options.cache_views)


def _fuse_timed(ws: FusionWorkspace, view: int, rule: ConsistencyRule, conf: float, options: FusionOptions,
                mask_dir: Path | None) -> tuple[ViewPoints, float]:
    started = time.perf_counter()
    fused = fuse_view(ws, view, rule, conf, options, mask_dir)
    return fused, time.perf_counter() - started


def _concatenate(arrays: list[np.ndarray]) -> np.ndarray:
    """``np.concatenate(arrays)`` (along the first axis) into memory from PyTorch's allocator.

    NumPy asks the kernel for transparent huge pages for large arrays; on a busy machine the page
    compaction this can trigger costs several times the copy itself (a DTU-sized cloud, 26 M
    points: about 0.25 s instead of 0.6-1.1 s).
    """
    shape = (sum(len(a) for a in arrays), *arrays[0].shape[1:])
    out = torch.empty(shape, dtype=torch.from_numpy(arrays[0][:0].copy()).dtype).numpy()  # may be read-only
    return np.concatenate(arrays, out=out)


@dataclass
class ViewPoints:
    """One reference view's fused points: ``points`` (P, 3) float32 world, ``colors`` (P, 3)
    uint8, ``normals`` (P, 3) float32 or None, ``centre`` (3,) its camera centre, ``stats``
    the fields of :class:`ViewStats` but ``seconds``."""

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray | None
    centre: np.ndarray
    stats: dict


def fuse_view(ws: FusionWorkspace, view: int, rule: ConsistencyRule, conf_threshold: float,
               options: FusionOptions, mask_dir: Path | None) -> ViewPoints:
    """Check one reference view against its sources and back-project the pixels that pass;
    with ``mask_dir``, its photometric, geometric and final masks are written there."""
    device = ws.device
    depth = ws.depth(view)
    confidence = ws.confidence(view)
    cam = ws.camera(view)
    height, width = depth.shape
    sources = ws.sources(view)

    valid = depth > 0
    photometric = valid & (confidence > conf_threshold)
    candidates = valid if mask_dir is not None else photometric
    checked = _check_geometry(ws, view, sources, depth.flatten(), confidence.flatten(),
                              candidates.flatten(), rule, options.chunk_pairs)
    if mask_dir is None:  # every candidate passed the photometric test
        keep, num_photometric = checked.passed, len(checked.index)
    else:
        keep, num_photometric = checked.passed & photometric.flatten()[checked.index], int(photometric.sum())
    kept = _flat_nonzero(keep)
    final_flat = checked.index.index_select(0, kept)  # (P,) row-major, like a boolean mask of the map
    intrinsic = torch.from_numpy(cam.intrinsic).to(device, torch.float64)
    extrinsic = torch.from_numpy(cam.extrinsic).to(device, torch.float64)
    world = pixels_to_world(checked.pixels.index_select(1, kept), checked.depth.index_select(0, kept),
                            intrinsic, extrinsic).T.cpu().numpy()
    normals = None
    if options.normals == "depth":
        fused_depth = depth.flatten().index_put((checked.index,), checked.depth)
        normals = depth_map_normals(fused_depth.view(height, width), intrinsic, extrinsic, final_flat).cpu().numpy()
    image = ws.image(view, height, width)
    colors = torch.from_numpy(image).view(-1, 3).index_select(0, final_flat.cpu()).numpy()
    centre = np.linalg.inv(cam.extrinsic.astype(np.float64))[:3, 3].astype(np.float32)

    if mask_dir is not None:
        geometric = torch.zeros(height * width, dtype=torch.bool, device=device)
        geometric[checked.index] = checked.passed
        final = torch.zeros_like(geometric)
        final[final_flat] = True
        _write_masks(mask_dir, view, {"photo": photometric, "geo": geometric.view(height, width) & valid,
                                      "final": final.view(height, width)})

    num_final = len(world)
    stats = {"view": view, "sources": len(sources), "width": width, "height": height,
             "photometric": num_photometric / (width * height),
             "geometric": num_final / num_photometric if num_photometric else 0.0,
             "final": num_final / (width * height), "points": num_final}
    return ViewPoints(points=world, colors=colors, normals=normals, centre=centre, stats=stats)


@dataclass
class _CheckedPixels:
    """The geometric test of the M candidate pixels of a view: ``index`` (M,) their row-major
    flat indices (ascending), ``pixels`` (2, M) their x, y, ``passed`` (M,) bool, ``depth`` (M,)
    their fused depth (their own depth where not averaged)."""

    index: Tensor
    pixels: Tensor
    passed: Tensor
    depth: Tensor


def _check_geometry(ws: FusionWorkspace, view: int, sources: list[int], depth: Tensor, confidence: Tensor,
                    candidates: Tensor, rule: ConsistencyRule, chunk_pairs: int) -> _CheckedPixels:
    """Geometric test of the ``candidates`` pixels of one view against all its sources.

    ``depth``, ``confidence``, ``candidates`` flattened (H W,) -> the candidates' outcome.
    """
    height, width = ws.depth(view).shape
    index = _flat_nonzero(candidates)
    pixels = ws.pixel_coordinates(height, width).index_select(1, index).to(depth.dtype)  # (2, M)
    cand_depth = depth.index_select(0, index)
    passed = torch.zeros_like(cand_depth, dtype=torch.bool)
    if not sources:
        return _CheckedPixels(index=index, pixels=pixels, passed=passed, depth=cand_depth)
    src_depths = [ws.depth(s) for s in sources]
    src_cams = [ws.camera(s) for s in sources]
    device = depth.device
    ref_cam = ws.camera(view)
    cameras = round_trip_cameras(
        torch.from_numpy(ref_cam.intrinsic).to(device), torch.from_numpy(ref_cam.extrinsic).to(device),
        torch.from_numpy(np.stack([c.intrinsic for c in src_cams])).to(device),
        torch.from_numpy(np.stack([c.extrinsic for c in src_cams])).to(device),
        [tuple(d.shape) for d in src_depths])
    # one (S, H, W) batch when the sizes agree: grid_sample then runs over the sources in parallel
    same_size = all(d.shape == src_depths[0].shape for d in src_depths)
    maps = torch.stack(src_depths) if same_size else src_depths
    chunk_pixels = max(chunk_pairs // len(sources), 256)
    keep_own = rule.keep_reference_above
    cand_confidence = confidence.index_select(0, index) if keep_own is not None else None
    averaged = torch.empty_like(cand_depth)
    for start in range(0, len(index), chunk_pixels):
        part = slice(start, start + chunk_pixels)
        ref_pixels, ref_depth = pixels[:, part], cand_depth[part]
        trip = reproject_through_sources(ref_pixels, ref_depth, cameras, maps)
        dist, rel = reprojection_errors(trip, ref_pixels, ref_depth)
        consistency = rule.check(dist, rel)
        passed[part] = consistency.geometric
        fused = average_depth(ref_depth, trip.depth, consistency)
        if cand_confidence is not None:  # confident pixels keep their own depth
            fused = torch.where(cand_confidence[part] > keep_own, ref_depth, fused)
        averaged[part] = fused
    return _CheckedPixels(index=index, pixels=pixels, passed=passed, depth=averaged)


def _flat_nonzero(mask: Tensor) -> Tensor:
    """Indices of the True entries of a 1-D bool ``mask`` (M,) int64, ascending, on its device."""
    if mask.device.type == "cpu":  # NumPy's is several times faster than torch's on the CPU
        return torch.from_numpy(np.flatnonzero(mask.numpy()))
    return mask.nonzero().squeeze(1)


def _write_masks(mask_dir: Path, view: int, masks: dict[str, Tensor]) -> None:
    mask_dir.mkdir(parents=True, exist_ok=True)
    for name, mask in masks.items():
        path = mask_dir / f"{view:08d}_{name}.png"
        with atomic_path(path) as tmp:
            if not cv2.imwrite(str(tmp), mask.cpu().numpy().astype(np.uint8) * 255):
                raise InputError("cannot write mask image", path)


def explain_empty(views: list[ViewStats], options: FusionOptions) -> str:
    """One line saying which test removed every point, and what to try."""
    conf = options.confidence_threshold()
    pixels = sum(v.width * v.height for v in views)
    photometric = sum(round(v.photometric * v.width * v.height) for v in views)
    if photometric == 0:
        return (f"no point passed: the photometric test (confidence > {conf:g}) removed all {pixels} pixels "
                f"of {len(views)} views (or no depth is positive); try a lower --conf")
    return (f"no point passed: {photometric} pixels passed the photometric test (confidence > {conf:g}) but "
            f"the geometric test ({options.method}) removed all of them; check that cams/ and pair.txt "
            f"belong to these depth maps, or try a lower --conf")


def _stats_document(workspace, out_ply: Path, cloud: FusedCloud, options: FusionOptions,
                    seconds: dict[str, float]) -> dict:
    return {
        "workspace": str(workspace),
        "cloud": str(out_ply),
        "method": options.method,
        "conf": options.confidence_threshold(),
        "rule": options.rule().describe(),
        "from_weights": list(options.from_weights),
        "num_points": cloud.num_points,
        "num_views": len(cloud.views),
        "seconds": {k: round(v, 4) for k, v in seconds.items()},
        "views": [asdict(v) | {"seconds": round(v.seconds, 4)} for v in cloud.views],
    }
