"""Depth maps of a folder against ground-truth depth maps: per view and mean over the views.

Files are matched by the view id, the last number in the file name (``00000012.pfm``,
``depth_map_0012.pfm`` and ``12.npy`` are all view 12). Depth maps are PFM (MVSNet's
``Depths/``) or ``.npy``; masks are images (MVSNet's ``depth_visual_*.png``: a pixel counts where
its value is above 10) or ``.npy`` (non-zero counts). Ground truth and masks are resized to the
prediction's size with nearest-neighbour sampling (OpenCV's INTER_NEAREST, as MVSNet-family
loaders do).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.evaluation.depth_metrics import ABS_THRESHOLDS, REL_THRESHOLDS, depth_error_metrics
from etmvs_cli.io.mvsnet import read_depth_file, read_npy

DEPTH_SUFFIXES = (".pfm", ".npy")
MASK_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".npy")
#: An image mask counts a pixel where its value exceeds this (MVSNet's ``depth_visual`` rule).
MASK_IMAGE_THRESHOLD = 10


@dataclass
class DepthEvalResult:
    """``views``: view id -> metrics; ``mean``: each metric averaged over the views that have a
    valid pixel (``valid_pixels``: their sum); ``warnings``: what the user should know."""

    views: dict[int, dict[str, float]]
    mean: dict[str, float]
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        """``{"views": {"12": {...}}, "mean": {...}}`` (NaN where a view has no valid pixel)."""
        return {"views": {str(v): m for v, m in self.views.items()}, "mean": self.mean}


def view_files(folder: str | Path, suffixes: tuple[str, ...], what: str) -> dict[int, Path]:
    """``{view id: path}`` for the files of ``folder`` with one of ``suffixes``."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{what} folder not found", folder)
    files: dict[int, Path] = {}
    for path in sorted(folder.iterdir()):
        numbers = re.findall(r"\d+", path.stem)
        if path.suffix.lower() not in suffixes or not numbers or not path.is_file():
            continue
        view = int(numbers[-1])
        if view in files:
            raise InputError(f"two {what} files for view {view}: {files[view].name} and {path.name}", folder)
        files[view] = path
    return files


def read_depth_map(path: str | Path) -> np.ndarray:
    """A depth map (H, W) float32 from a PFM or ``.npy`` file."""
    depth = np.squeeze(read_depth_file(path))
    if depth.ndim != 2:
        raise InputError(f"a depth map has 2 dimensions, this one has shape {depth.shape}", path)
    return depth


def read_mask(path: str | Path) -> np.ndarray:
    """A mask (H, W) bool from an image (value > 10) or a ``.npy`` array (non-zero)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        mask = np.squeeze(read_npy(path)) != 0
    else:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise InputError("cannot read mask image", path)
        mask = image > MASK_IMAGE_THRESHOLD
    if mask.ndim != 2:
        raise InputError(f"a mask has 2 dimensions, this one has shape {mask.shape}", path)
    return mask



def resize_nearest(array: np.ndarray, height: int, width: int) -> np.ndarray:
    """``array`` (h, w) resized to (height, width) by nearest-neighbour sampling."""
    if array.shape == (height, width):
        return array
    source = array.astype(np.uint8) if array.dtype == bool else array
    resized = cv2.resize(source, (width, height), interpolation=cv2.INTER_NEAREST)
    return resized.astype(bool) if array.dtype == bool else resized


def evaluate_depth_maps(
    pred_dir: str | Path,
    gt_dir: str | Path,
    mask_dir: str | Path | None = None,
    abs_thresholds: tuple[float, ...] = ABS_THRESHOLDS,
    rel_thresholds: tuple[float, ...] = REL_THRESHOLDS,
    on_view: Callable[[int], None] | None = None,
) -> DepthEvalResult:
    """Evaluate every predicted depth map of ``pred_dir`` (or of its ``depth_est/``, the layout
    ``etmvs depth`` writes) against the ground truth of the same view in ``gt_dir``."""
    pred_dir = Path(pred_dir)
    if (pred_dir / "depth_est").is_dir():
        pred_dir = pred_dir / "depth_est"
    predictions = view_files(pred_dir, DEPTH_SUFFIXES, "predicted depth")
    if not predictions:
        raise InputError("no depth map (.pfm or .npy) in the prediction folder", pred_dir)
    truths = view_files(gt_dir, DEPTH_SUFFIXES, "ground-truth depth")
    masks = view_files(mask_dir, MASK_SUFFIXES, "mask") if mask_dir is not None else {}
    for view in predictions:
        if view not in truths:
            raise InputError(f"no ground-truth depth map for view {view}", gt_dir)
        if mask_dir is not None and view not in masks:
            raise InputError(f"no mask for view {view}", mask_dir)
    views, warnings = {}, []
    for view, pred_path in predictions.items():
        pred = read_depth_map(pred_path)
        height, width = pred.shape
        gt = read_depth_map(truths[view])
        if abs(gt.shape[0] / gt.shape[1] - height / width) > 0.01 * height / width:
            warnings.append(
                f"view {view}: ground truth {gt.shape[1]}x{gt.shape[0]} and prediction {width}x{height} "
                "differ in aspect ratio (a crop cannot be undone by resizing)"
            )
        mask = resize_nearest(read_mask(masks[view]), height, width) if view in masks else None
        views[view] = depth_error_metrics(pred, resize_nearest(gt, height, width), mask, abs_thresholds, rel_thresholds)
        if on_view is not None:
            on_view(view)
    return DepthEvalResult(views, _mean_over_views(views), warnings)


def _mean_over_views(views: dict[int, dict[str, float]]) -> dict[str, float]:
    counted = [m for m in views.values() if m["valid_pixels"] > 0]
    names = [k for k in next(iter(views.values())) if k != "valid_pixels"]
    mean = {k: float(np.mean([m[k] for m in counted])) if counted else math.nan for k in names}
    return {**mean, "valid_pixels": int(sum(m["valid_pixels"] for m in views.values())), "views": len(counted)}
