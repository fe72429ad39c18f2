"""Camera bookkeeping shared by inference and training: resizing, per-stage projections, depth range.

Every function here follows the reference implementation's arithmetic (float32 where it used
float32), because the depth maps of published checkpoints depend on those bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from etmvs_cli.io.mvsnet import CamFile

NUM_STAGES = 4
#: Scale of each cascade stage relative to the (resized) input image, coarsest first.
STAGE_SCALES = (0.125, 0.25, 0.5, 1.0)
#: Height and width of the network input must be multiples of this (three stride-2 levels in
#: the regulariser on top of the 1/8 feature grid).
SIZE_BASE = 64


@dataclass(frozen=True)
class InputLayout:
    """What a network's input must be: sides a multiple of ``size_multiple``, and one projection
    stack per stage at ``stage_scales`` of the input (stage 1 first)."""

    size_multiple: int
    stage_scales: tuple[float, ...]


ETMVSNET_LAYOUT = InputLayout(SIZE_BASE, STAGE_SCALES)
CASMVSNET_LAYOUT = InputLayout(32, (0.25, 0.5, 1.0))


@dataclass(frozen=True)
class InputScale:
    """How much a photo is enlarged before the network (always within the maximum input size):
    by ``factor``, or, with ``long_side``, by what brings its longer side to ``long_side``
    pixels, at most ``factor`` and never below 1; with ``max_views``, only in estimates of that
    many views or fewer. Small photos starve the cascade's first stage, which works on an eighth
    of the input: a 450-pixel photo gives it 56 pixels."""

    factor: float = 1.0
    long_side: int | None = None
    max_views: int | None = None

    def enlargement(self, height: int, width: int, views: int = 2) -> float:
        """The factor for a reference photo of ``height x width`` in an estimate of ``views`` views."""
        if self.max_views is not None and views > self.max_views:
            return 1.0
        if self.long_side is None:
            return self.factor
        return min(self.factor, max(1.0, self.long_side / max(height, width)))


def resized_shape(height: int, width: int, max_height: int, max_width: int,
                  base: int = SIZE_BASE, enlarge: float = 1.0) -> tuple[int, int]:
    """The network input size ``(new_h, new_w)`` for an image of ``(height, width)``.

    Scale to fit ``max_height x max_width`` (height first, then width if still too wide), then
    round both sides down to a multiple of ``base`` (64 for ET-MVSNet, 32 for CasMVSNet), as the
    reference test loaders do. ``enlarge`` > 1 first enlarges the image by that factor (still
    within the maximum): a small photo then gives the cascade's coarse stage more pixels.
    """
    height, width = height * enlarge, width * enlarge
    if height > max_height or width > max_width:
        scale = max_height / height
        if scale * width > max_width:
            scale = max_width / width
    else:
        scale = 1.0
    new_w = int(math.floor(scale * width / base) * base)
    new_h = int(math.floor(scale * height / base) * base)
    return new_h, new_w


def scale_intrinsic(intrinsic: np.ndarray, scale_x: float, scale_y: float) -> np.ndarray:
    """Rows 0 and 1 of a (3, 3) intrinsic scaled by ``scale_x`` and ``scale_y`` (dtype kept)."""
    out = np.array(intrinsic, copy=True)
    out[0, :] *= scale_x
    out[1, :] *= scale_y
    return out


def stage_projections(extrinsics: np.ndarray, intrinsics: np.ndarray,
                      scales: tuple[float, ...] = STAGE_SCALES) -> list[np.ndarray]:
    """Per-stage projection stacks as the network takes them.

    Args:
        extrinsics: (V, 4, 4) world-to-camera, float32.
        intrinsics: (V, 3, 3) at the network input resolution, float32.

    Returns:
        one array (V, 2, 4, 4) float32 per stage of ``scales`` (ET-MVSNet's 1/8 ... 1 by default),
        stage 1 first: ``[:, 0]`` the extrinsic, ``[:, 1, :3, :3]`` the intrinsic of that stage
        (``[:, 1]`` otherwise zero).
    """
    extrinsics = np.asarray(extrinsics, dtype=np.float32)
    intrinsics = np.asarray(intrinsics, dtype=np.float32)
    full = np.zeros((len(extrinsics), 2, 4, 4), dtype=np.float32)
    full[:, 0] = extrinsics
    full[:, 1, :3, :3] = intrinsics
    stages = []
    for scale in scales:
        stage = full.copy()
        stage[:, 1, :2, :] = full[:, 1, :2, :] * np.float32(scale)
        stages.append(stage)
    return stages


def camera_centre(extrinsic: np.ndarray) -> np.ndarray:
    """(3,) float64 centre ``-R^T t`` of a (4, 4) world-to-camera extrinsic."""
    extrinsic = np.asarray(extrinsic, dtype=np.float64)
    return -extrinsic[:3, :3].T @ extrinsic[:3, 3]


def depth_range(cam: CamFile, num_planes: int = 192, interval_scale: float = 1.06) -> tuple[float, float]:
    """``(d_min, d_max)`` of the reference's plane sweep for a cam file's depth line.

    With a third value ``num_depth`` the interval is first re-derived as
    ``(depth_min + num_depth * interval - depth_min) / num_planes``; it is then scaled by
    ``interval_scale``. ``d_max`` is the last value of the float32 ``np.arange`` the reference
    builds (not ``depth_min + 191 * interval``, which differs in the last bits).
    """
    depth_min, interval = cam.depth_min, cam.depth_interval
    if cam.num_depth is not None:
        depth_max = depth_min + cam.num_depth * interval
        interval = (depth_max - depth_min) / num_planes
    interval *= interval_scale
    planes = np.arange(depth_min, depth_min + interval * (num_planes - 0.5), interval, dtype=np.float32)
    return float(planes[0]), float(planes[-1])
