"""A :class:`SparseModel` written as an MVSNet-layout scene, ready for ``etmvs depth``.

Layout::

    OUT/images/%08d.jpg       the images, view ids in file-name order
    OUT/cams/%08d_cam.txt     extrinsic, intrinsic, ``depth_min depth_interval 192 depth_max``
    OUT/pair.txt              the best sources of each view (MVSNet view selection)
    OUT/masks/%08d.png        the views' masks, where the model has them (:mod:`etmvs_cli.masks`)
    OUT/views.json            view id -> original file name, per-view point count and depth range,
                              and the images left out (with the reason)
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import EmptyResultError, InputError
from etmvs_cli.geometry.view_selection import (
    depth_range_from_box,
    depth_range_from_depths,
    frustum_samples,
    in_view,
    pair_scores,
    point_depths,
    select_sources,
)
from etmvs_cli.io.atomic import atomic_path, write_failed, write_text_atomic
from etmvs_cli.masks import load_mask, write_mask
from etmvs_cli.io.mvsnet import CamFile, PairEntry, write_cam, write_pair
from etmvs_cli.poses.images import STORED_PIXELS
from etmvs_cli.poses.model import SparseModel
from etmvs_cli.run.local import ordered_map, worker_count

NUM_PLANES = 192
#: A view whose own points are fewer than this takes its depth range from every point in its frustum.
MIN_POINTS_FOR_RANGE = 20


@dataclass
class SceneOptions:
    """How the views stage turns poses into a scene.

    ``num_sources``: sources kept per view in ``pair.txt``. ``depth_range``: one ``(min, max)``
    for every view, overriding everything else. ``bbox``: ``(xmin, ymin, zmin, xmax, ymax, zmax)``
    of the object in world units; the depth range of each view is then that of the box's corners.
    Without either, the range comes from the model (given ranges, else its points).
    ``jpeg_quality``: of the written images. ``num_threads``: images decoded, undistorted and
    encoded at once (-1: one per core).
    """

    num_sources: int = 10
    depth_range: tuple[float, float] | None = None
    bbox: tuple[float, ...] | None = None
    jpeg_quality: int = 95
    num_threads: int = -1

    def validate(self) -> None:
        if self.num_sources < 1:
            raise InputError(f"--num-sources must be at least 1, got {self.num_sources}")
        if self.depth_range is not None:
            lo, hi = self.depth_range
            if not (0 < lo < hi):
                raise InputError(f"--depth-range needs 0 < MIN < MAX, got {lo}, {hi}")
        if self.bbox is not None:
            if len(self.bbox) != 6 or not all(a < b for a, b in zip(self.bbox[:3], self.bbox[3:])):
                raise InputError("--bbox needs six numbers xmin,ymin,zmin,xmax,ymax,zmax with each min < max")


@dataclass
class SceneReport:
    """What :func:`write_scene` wrote: ``views`` (id -> original name), the ranges and the left-outs."""

    views: dict[int, str]
    depth_ranges: dict[int, tuple[float, float]]
    pairs: list[PairEntry]
    left_out: dict[str, str] = field(default_factory=dict)


def view_depth_ranges(model: SparseModel, options: SceneOptions) -> list[tuple[float, float] | None]:
    """Per view ``(d_min, d_max)``, or ``None`` where nothing tells it."""
    ranges: list[tuple[float, float] | None] = []
    for view in range(model.num_views):
        extrinsic = model.extrinsics[view]
        if options.depth_range is not None:
            ranges.append(tuple(options.depth_range))
        elif options.bbox is not None:
            try:
                ranges.append(depth_range_from_box(extrinsic, options.bbox[:3], options.bbox[3:]))
            except ValueError:
                ranges.append(None)
        elif model.depth_ranges is not None:
            ranges.append(tuple(float(v) for v in model.depth_ranges[view]))
        elif len(model.points):
            own = model.observations[view]
            if len(own) >= MIN_POINTS_FOR_RANGE:
                points = model.points[own]
            else:
                size = tuple(model.sizes[view])
                points = model.points[in_view(model.intrinsics[view], extrinsic, size, model.points)]
            try:
                ranges.append(depth_range_from_depths(point_depths(extrinsic, points)))
            except ValueError:
                ranges.append(None)
        else:
            ranges.append(None)
    return ranges


def choose_pairs(model: SparseModel, ranges: list[tuple[float, float]], num_sources: int) -> list[PairEntry]:
    """MVSNet view selection on the model's points, or on samples of the viewing volumes
    (:func:`frustum_samples`) when the model has no points."""
    if len(model.points) and sum(len(o) for o in model.observations):
        points, observations = model.points, model.observations
    else:
        points, observations = frustum_samples(
            model.intrinsics, model.extrinsics, model.sizes, np.array(ranges, dtype=np.float64)
        )
    return select_sources(pair_scores(model.centers, points, observations), num_sources)


def write_image_jpeg(source: Path, target: Path, expected_size: tuple[int, int], quality: int,
                     undistort: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
    """The image ``source`` as a JPEG ``target``; ``undistort`` (the photo's pixels -> its pinhole
    image's) first where the photo still has its lens distortion. The image written must be
    ``expected_size`` ``(width, height)``; :class:`InputError` naming ``source`` otherwise."""
    image = cv2.imread(str(source), STORED_PIXELS)
    if image is None:
        raise InputError("cannot read image (missing, truncated or not an image)", source)
    if undistort is not None:
        try:
            image = undistort(image)
        except ValueError as exc:
            raise InputError(str(exc), source) from None
    height, width = image.shape[:2]
    if (width, height) != tuple(expected_size):
        raise InputError(
            f"image is {width} x {height} but its camera is for {expected_size[0]} x {expected_size[1]}", source
        )
    with atomic_path(target) as tmp:
        if not cv2.imwrite(str(tmp), image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)]):
            raise write_failed(target)


def _undistorter(model: SparseModel):
    """The :class:`~etmvs_cli.poses.undistortion.Undistorter` of ``model.lens_model``, or ``None``."""
    if model.lens_model is None:
        return None
    from etmvs_cli.poses.colmap import load_reconstruction
    from etmvs_cli.poses.undistortion import Undistorter

    return Undistorter(load_reconstruction(model.lens_model))


def write_scene(
    model: SparseModel,
    out_dir: str | Path,
    options: SceneOptions | None = None,
    on_view: Callable[[int, int], None] | None = None,
) -> SceneReport:
    """Write ``model`` as an MVSNet-layout scene in ``out_dir``.

    Views without a depth range or without any source view are left out (the report says
    why); the others are numbered 0..N-1 in the model's order. ``on_view(done, total)`` is
    called after each image. Raises :class:`EmptyResultError` when fewer than two views remain.
    """
    options = options or SceneOptions()
    options.validate()
    out_dir = Path(out_dir)
    ranges = view_depth_ranges(model, options)
    left_out = {model.names[v]: "no depth range (no point in front of it; give --depth-range or --bbox)"
                for v, r in enumerate(ranges) if r is None}
    usable = [v for v, r in enumerate(ranges) if r is not None]
    if len(usable) < 2:
        raise EmptyResultError(
            "fewer than two views have a depth range; give --depth-range MIN,MAX or --bbox for posed "
            "images without points"
        )
    sub = _subset(model, usable)
    pairs = choose_pairs(sub, [ranges[v] for v in usable], options.num_sources)
    keep = [entry.ref for entry in pairs if entry.sources]
    for entry in pairs:
        if not entry.sources:
            left_out[sub.names[entry.ref]] = "shares no point with any other view"
    if len(keep) < 2:
        raise EmptyResultError("fewer than two views overlap (no shared points): nothing to match")
    new_id = {old: new for new, old in enumerate(keep)}
    final_pairs = []
    for entry in pairs:
        if entry.ref not in new_id:
            continue
        kept = [(new_id[s], sc) for s, sc in zip(entry.sources, entry.scores) if s in new_id]
        final_pairs.append(PairEntry(new_id[entry.ref], [s for s, _ in kept], [sc for _, sc in kept]))
    undistorter = _undistorter(model)
    if undistorter is not None:
        undistorter.prepare([model.names[usable[old]] for old in keep])

    def write_view(old: int) -> None:
        view, source_view = new_id[old], usable[old]
        write_image_jpeg(
            model.image_path(source_view), out_dir / "images" / f"{view:08d}.jpg",
            tuple(model.sizes[source_view]), options.jpeg_quality,
            None if undistorter is None else functools.partial(undistorter.undistort, model.names[source_view]),
        )
        mask_path = model.mask_path(source_view)
        if mask_path is not None:
            write_mask(out_dir / "masks" / f"{view:08d}.png", load_mask(mask_path, tuple(model.sizes[source_view])))

    views, view_ranges, records = {}, {}, []
    for done, (old, _) in enumerate(zip(keep, ordered_map(write_view, keep, worker_count(options.num_threads))),
                                    start=1):
        view, source_view = new_id[old], usable[old]
        d_min, d_max = ranges[source_view]
        write_cam(
            out_dir / "cams" / f"{view:08d}_cam.txt",
            CamFile(model.extrinsics[source_view], model.intrinsics[source_view], d_min,
                    (d_max - d_min) / NUM_PLANES, NUM_PLANES, d_max),
        )
        views[view] = model.names[source_view]
        view_ranges[view] = (d_min, d_max)
        records.append({
            "id": view,
            "name": model.names[source_view],
            "points": int(len(model.observations[source_view])),
            "depth_min": d_min,
            "depth_max": d_max,
        })
        if on_view is not None:
            on_view(done, len(keep))
    write_pair(out_dir / "pair.txt", final_pairs)
    write_text_atomic(
        out_dir / "views.json",
        json.dumps({"source": model.source, "views": records, "left_out": left_out}, indent=1) + "\n",
    )
    return SceneReport(views, view_ranges, final_pairs, left_out)


def _subset(model: SparseModel, views: list[int]) -> SparseModel:
    return SparseModel(
        names=[model.names[v] for v in views],
        image_dir=model.image_dir,
        intrinsics=model.intrinsics[views],
        extrinsics=model.extrinsics[views],
        sizes=model.sizes[views],
        points=model.points,
        observations=[model.observations[v] for v in views],
        depth_ranges=None if model.depth_ranges is None else model.depth_ranges[views],
        source=model.source,
        mask_dir=model.mask_dir,
        lens_model=model.lens_model,
    )


def read_views(scene_dir: str | Path) -> dict:
    """The ``views.json`` of a scene written by :func:`write_scene`."""
    path = Path(scene_dir) / "views.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read views.json ({exc.__class__.__name__})", path) from None
