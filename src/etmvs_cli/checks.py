"""Value checks on numbers read from files: cameras, view pairs, depth maps, checkpoints.

Each reader calls these right after parsing, so that a bad number stops the run with an
:class:`~etmvs_cli.errors.InputError` naming the file and the value, before anything is computed
from it. Questionable but usable values (a depth range spanning three orders of magnitude, a
camera far from all the others) are logged as warnings on the ``etmvs_cli`` logger, which the
command line prints as one line each.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from etmvs_cli.errors import CheckpointError, InputError

log = logging.getLogger(__name__)

#: Largest deviation of ``R @ R.T`` from the identity accepted for the rotation of an extrinsic
#: (cam files print ~6-10 decimals, and float32 parsing adds ~1e-7).
ROTATION_TOLERANCE = 1e-3
#: A depth range whose ``max / min`` exceeds this is suspicious: plane sweeps cover it coarsely.
WIDE_DEPTH_RATIO = 1000.0
#: A camera whose distance to the median centre exceeds this multiple of the median such
#: distance is reported as far from the rest.
FAR_CAMERA_FACTOR = 20.0


def _at(matrix: np.ndarray, bad: np.ndarray) -> str:
    row, col = (int(i) for i in np.argwhere(bad)[0])
    return f"[{row}][{col}] = {matrix[row, col]}"


def check_cam_values(
    extrinsic: np.ndarray,
    intrinsic: np.ndarray,
    depth_line: Sequence[float],
    path: str | Path,
) -> None:
    """Check the numbers of one cam file: ``extrinsic`` (4, 4), ``intrinsic`` (3, 3), float64, and
    the depth line ``depth_min depth_interval [num_depth [depth_max]]``.

    Raises :class:`InputError` naming ``path`` and the value for a non-finite number, a rotation
    that is not one or a non-positive focal length. The depth line is only checked to be finite
    here (the authors' test outputs write it as zeros); :func:`check_depth_range` checks it where a
    plane sweep needs it.
    """
    for name, matrix in (("extrinsic", extrinsic), ("intrinsic", intrinsic)):
        bad = ~np.isfinite(matrix)
        if bad.any():
            raise InputError(f"{name}{_at(matrix, bad)} is not a finite number", path)
    if not np.isfinite(depth_line).all():
        raise InputError(f"the depth line {' '.join(f'{v:g}' for v in depth_line)} holds a non-finite number", path)
    rotation = extrinsic[:3, :3]
    error = float(np.abs(rotation @ rotation.T - np.eye(3)).max())
    if error > ROTATION_TOLERANCE or np.linalg.det(rotation) < 0:
        kind = "a reflection" if np.linalg.det(rotation) < 0 else f"R R^T differs from I by {error:.3g}"
        raise InputError(f"the extrinsic's 3 x 3 part is not a rotation ({kind}); "
                         "cam files hold a world-to-camera [R | t]", path)
    if not np.allclose(extrinsic[3], [0, 0, 0, 1]):
        raise InputError(f"the extrinsic's last row is {extrinsic[3].tolist()}, not 0 0 0 1", path)
    fx, fy = float(intrinsic[0, 0]), float(intrinsic[1, 1])
    if not (fx > 0 and fy > 0):
        raise InputError(f"focal lengths must be positive, got fx = {fx:g}, fy = {fy:g}", path)


def check_depth_range(depth_line: Sequence[float], path: str | Path) -> None:
    """The depth line ``depth_min depth_interval [num_depth [depth_max]]`` of a cam file a plane
    sweep starts from: ``0 < depth_min < depth_max``, a positive interval, at least one plane;
    warns for a range spanning more than ``WIDE_DEPTH_RATIO``."""
    depth_min, interval = float(depth_line[0]), float(depth_line[1])
    if not depth_min > 0:
        raise InputError(
            f"depth_min is {depth_min:g}: the depth range must start in front of the camera (0 < depth_min); "
            "a range reaching 0 usually comes from background or stray points in the sparse model, so set "
            "the range by hand (etmvs reconstruct --depth-range MIN,MAX) or fix the cam file", path)
    if not interval > 0:
        raise InputError(f"the depth interval is {interval:g}; it must be positive", path)
    depth_max = depth_min + interval * float(depth_line[2]) if len(depth_line) > 2 else None
    if len(depth_line) > 2 and not depth_line[2] >= 1:
        raise InputError(f"the number of depth planes is {depth_line[2]:g}; it must be at least 1", path)
    if len(depth_line) > 3:
        depth_max = float(depth_line[3])
        if not depth_max > depth_min:
            raise InputError(f"depth_max {depth_max:g} is not above depth_min {depth_min:g}", path)
    if depth_max is not None and depth_max / depth_min > WIDE_DEPTH_RATIO:
        log.warning("%s: the depth range %g .. %g spans %.0fx; the plane sweep will be coarse, and a "
                    "range this wide is usually wrong", path, depth_min, depth_max, depth_max / depth_min)


def check_pair_entries(entries: Sequence, path: str | Path) -> None:
    """``pair.txt`` entries (:class:`~etmvs_cli.io.mvsnet.PairEntry`): each view once, no
    negative id, finite scores."""
    seen = set()
    for entry in entries:
        if entry.ref in seen:
            raise InputError(f"view {entry.ref} is listed twice", path)
        seen.add(entry.ref)
        if entry.ref < 0 or any(s < 0 for s in entry.sources):
            raise InputError(f"view {entry.ref}: view ids must not be negative", path)
        scores = np.asarray(entry.scores, dtype=np.float64)
        if not np.isfinite(scores).all():
            bad = entry.scores[int(np.flatnonzero(~np.isfinite(scores))[0])]
            raise InputError(f"view {entry.ref}: the score {bad} of a source is not a finite number", path)


def warn_far_cameras(centres: Mapping[int, np.ndarray], origin: str | Path) -> list[int]:
    """Warn about cameras much farther from the median centre than the others; returns their ids.

    ``centres``: view id -> (3,) camera centre in world coordinates.
    """
    if len(centres) < 4:
        return []
    ids = list(centres)
    points = np.stack([np.asarray(centres[v], dtype=np.float64) for v in ids])
    distance = np.linalg.norm(points - np.median(points, axis=0), axis=1)
    typical = float(np.median(distance))
    if typical <= 0:
        return []
    far = [v for v, d in zip(ids, distance) if d > FAR_CAMERA_FACTOR * typical]
    for view in far:
        log.warning("%s: camera of view %d is %.0fx farther from the others than is typical; check its "
                    "extrinsic (a wrong pose makes a wrong depth map)", origin, view,
                    distance[ids.index(view)] / typical)
    return far


def check_map_values(depth: np.ndarray, confidence: np.ndarray | None, depth_path: str | Path,
                     confidence_path: str | Path | None = None) -> None:
    """Depth (H, W) and confidence (H, W) maps: the confidence must be finite where the depth is
    valid (finite and positive), and a depth map must hold at least one finite value."""
    finite = np.isfinite(depth)
    if not finite.any():
        raise InputError("the depth map holds no finite value (was it computed from a bad depth range?)", depth_path)
    if confidence is not None:
        valid = finite & (depth > 0)
        bad = valid & ~np.isfinite(confidence)
        if bad.any():
            row, col = (int(i) for i in np.argwhere(bad)[0])
            raise InputError(f"the confidence is not finite at {int(bad.sum())} pixel(s) with a valid depth "
                             f"(first at row {row}, column {col})", confidence_path or depth_path)


def check_state_dict_finite(state_dict: Mapping, origin: str) -> None:
    """Every floating-point tensor of a checkpoint must be finite."""
    import torch

    for name, value in state_dict.items():
        if torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            count = int((~torch.isfinite(value)).sum())
            raise CheckpointError(f"{origin}: tensor {name} holds {count} non-finite value(s) (NaN or inf); "
                                  "the checkpoint is damaged or comes from a diverged training run")
