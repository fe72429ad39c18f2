"""Sky in a photo: the smooth, bright, not warm-coloured region that reaches the photo's top edge
and that the fused points leave empty.

No point of a scene lies on a ray that sees the sky, so a fused point that a view sees on one of
its sky pixels is a wrong one: the network gives sky pixels a depth like any other (towards the
far end of the depth range, now and then consistent enough between neighbouring views to pass
the fusion's geometric check), and they come out as the halo of sky-coloured points along roof
lines and edges. The fusion leaves those points out as it leaves out points off an object mask
(:func:`etmvs_cli.masks.carve`). docs/reconstruct.md has the figures.

The rule, with its thresholds on 8-bit images at the depth maps' size (about 1,000 pixels wide):

1. *Smooth*: the gradient magnitude of the photo, blurred by a Gaussian of
   :data:`BLUR_SIGMA` pixels, below :data:`MAX_GRADIENT` grey levels per pixel, in a window of
   :data:`WINDOW` pixels (clouds and haze are smooth; leaves, walls with windows and roofs are
   not).
2. *Bright and not warm*: the brightest channel above :data:`MIN_BRIGHTNESS`, and red at most
   :data:`MAX_WARMTH` above blue (a blue, white or grey sky; not a sunlit sand-coloured facade,
   not the ground).
3. *Above*: the regions of such pixels that touch the top edge of the photo (views are stored
   upright), each at least :data:`MIN_SHARE` of the photo, shrunk by :data:`MARGIN` pixels so
   that a point on a roof line a pixel or two off stays.
4. *Empty* (with the fused points, :func:`leave_out_surfaces`): a region onto which the cloud
   projects more than :data:`SURFACE_DENSITY` times as many points per pixel as onto the rest
   of the photo is a surface, not sky: a plain white wall or ceiling reaching the top of the
   photo. On the real sky of castle-P19 that share is 0.0007 to 0.03.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.masks import MaskedView, load_mask, seen_pixels, write_mask

BLUR_SIGMA = 1.5
MAX_GRADIENT = 2.5
WINDOW = 7
MIN_BRIGHTNESS = 110
MAX_WARMTH = 12
MIN_SHARE = 0.002
MARGIN = 3
SURFACE_DENSITY = 0.2


def sky_mask(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR photo -> (H, W) bool, True on the sky (steps 1-3 of the module's
    docstring)."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"a (H, W, 3) BGR image is needed, not one of shape {image.shape}")
    height, width = image.shape[:2]
    colour = image.astype(np.float32)
    grey = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32), (0, 0), BLUR_SIGMA)
    gradient = cv2.magnitude(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
    smooth = cv2.dilate(gradient, np.ones((WINDOW, WINDOW), np.uint8)) < MAX_GRADIENT
    bright = colour.max(axis=2) > MIN_BRIGHTNESS
    cool = colour[..., 2] - colour[..., 0] <= MAX_WARMTH
    candidate = (smooth & bright & cool).astype(np.uint8)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(candidate, connectivity=4)
    top_labels = np.unique(labels[0][candidate[0] > 0])
    large = stats[top_labels, cv2.CC_STAT_AREA] >= MIN_SHARE * height * width
    sky = np.isin(labels, top_labels[large])
    if MARGIN > 0 and sky.any():
        sky = cv2.erode(sky.astype(np.uint8), np.ones((2 * MARGIN + 1,) * 2, np.uint8)).astype(bool)
    return sky


def leave_out_surfaces(sky: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray,
                       points: np.ndarray) -> np.ndarray:
    """``sky`` (H, W) bool of a view (``intrinsic`` (3, 3), ``extrinsic`` (4, 4) world-to-camera,
    pixel centres at integers) without its regions that the fused ``points`` (N, 3) cover like
    a surface (step 4 of the module's docstring)."""
    _, row, column = seen_pixels(points, intrinsic, extrinsic, *sky.shape)
    return _without_surfaces(sky, row, column)


def _without_surfaces(sky: np.ndarray, row: np.ndarray, column: np.ndarray) -> np.ndarray:
    """:func:`leave_out_surfaces` from the pixels (``row``, ``column``, (M,) int64) the points
    land on."""
    count, labels = cv2.connectedComponents(sky.astype(np.uint8), connectivity=8)
    if count < 2:
        return sky
    hits = np.bincount(labels[row, column], minlength=count)
    area = np.bincount(labels.ravel(), minlength=count)
    density = hits / np.maximum(area, 1)
    surface = np.flatnonzero(density[1:] > SURFACE_DENSITY * density[0]) + 1
    return sky & ~np.isin(labels, surface)


def sky_mask_views(depth_dir: str | Path, points: np.ndarray | None = None) -> dict[int, MaskedView]:
    """The sky of every view of a depth folder (the layout ``etmvs depth`` writes: ``images/``,
    ``cams/``, ``depth_est/``), keyed by the view's number in ``pair.txt``: ``keep`` False on
    the sky, at the depth map's size, ready for :func:`etmvs_cli.masks.carve`; with the fused
    ``points`` (N, 3), regions they cover like a surface are not sky. Views without sky are
    left out."""
    views = {}
    for ref, sky, cam in _view_skies(depth_dir):
        if points is not None:
            sky = leave_out_surfaces(sky, cam.intrinsic, cam.extrinsic, points)
        if sky.any():
            views[ref] = MaskedView(cam.intrinsic, cam.extrinsic, ~sky)
    return views


def carve_sky(points: np.ndarray, depth_dir: str | Path) -> tuple[np.ndarray, dict[int, MaskedView]]:
    """(N,) bool, which of ``points`` (N, 3) no view sees on its sky, and the views' skies
    (:func:`sky_mask_views` with these points); each view projects the points once, for the
    density check and the carving both."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    kept = np.ones(len(points), dtype=bool)
    views = {}
    for ref, sky, cam in _view_skies(depth_dir):
        index, row, column = seen_pixels(points, cam.intrinsic, cam.extrinsic, *sky.shape)
        sky = _without_surfaces(sky, row, column)
        if sky.any():
            views[ref] = MaskedView(cam.intrinsic, cam.extrinsic, ~sky)
            kept[index[sky[row, column]]] = False
    return kept, views


def _view_skies(depth_dir: str | Path):
    """``(ref, sky (H, W) bool at the depth map's size, cam)`` for each view of ``pair.txt``
    whose image has sky (:func:`sky_mask`)."""
    from etmvs_cli.io.mvsnet import read_cam, read_pair, read_pfm

    depth_dir = Path(depth_dir)
    for entry in read_pair(depth_dir / "pair.txt"):
        name = f"{entry.ref:08d}"
        found = sorted((depth_dir / "images").glob(name + ".*"))
        if not found:
            raise InputError("no image to find the sky of this view in", depth_dir / "images" / (name + ".jpg"))
        image = cv2.imread(str(found[0]), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError("cannot read the image", found[0])
        height, width = read_pfm(depth_dir / "depth_est" / f"{name}.pfm").shape[:2]
        if image.shape[:2] != (height, width):
            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
        sky = sky_mask(image)
        if sky.any():
            yield entry.ref, sky, read_cam(depth_dir / "cams" / f"{name}_cam.txt", dtype=np.float64)


def sky_dir_for(ply_path: str | Path) -> Path:
    """``cloud.ply`` -> ``cloud_sky/`` beside it: where the fusion writes the sky masks it used."""
    ply_path = Path(ply_path)
    return ply_path.with_name(ply_path.stem + "_sky")


def write_sky_masks(folder: str | Path, views: dict[int, MaskedView]) -> Path:
    """``folder/%08d.png`` for each of ``views`` (white: not sky), the folder emptied first."""
    folder = Path(folder)
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    for ref, view in views.items():
        write_mask(folder / f"{ref:08d}.png", view.keep)
    return folder


def read_sky_masks(folder: str | Path, depth_dir: str | Path) -> list[MaskedView]:
    """The sky masks :func:`write_sky_masks` wrote into ``folder``, with the cameras of
    ``depth_dir``, as :class:`MaskedView` (an empty list where there are none)."""
    from etmvs_cli.io.mvsnet import read_cam

    views = []
    for path in sorted(Path(folder).glob("*.png")):
        cam = read_cam(Path(depth_dir) / "cams" / f"{path.stem}_cam.txt", dtype=np.float64)
        views.append(MaskedView(cam.intrinsic, cam.extrinsic, load_mask(path)))
    return views
