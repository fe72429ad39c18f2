"""Source-view ranking for synthetic scenes, with the score of MVSNet's view selection.

For a reference view, 3-D points are sampled from its depth map; a source scores
``sum over the points it sees of G(theta)``, where ``theta`` is the triangulation angle of the
point between the two cameras and ``G`` is MVSNet's piecewise Gaussian (peak at 5 degrees,
sigma 1 below and 10 above). A point counts as seen when it projects inside the source image
in front of it and, when the source's depth map is given, agrees with it within 1%.
"""

from __future__ import annotations

import numpy as np

from etmvs_cli.io.mvsnet import PairEntry
from etmvs_cli.training.synth.rigs import Camera

THETA0_DEG, SIGMA_LOW, SIGMA_HIGH = 5.0, 1.0, 10.0


def angle_score(theta_deg: np.ndarray) -> np.ndarray:
    """MVSNet's view-selection kernel of triangulation angles in degrees (same shape)."""
    sigma = np.where(theta_deg <= THETA0_DEG, SIGMA_LOW, SIGMA_HIGH)
    return np.exp(-((theta_deg - THETA0_DEG) ** 2) / (2.0 * sigma**2))


def back_project(camera: Camera, depth: np.ndarray, max_points: int) -> np.ndarray:
    """(N, 3) world points of up to ``max_points`` pixels with depth > 0, on an even stride."""
    ys, xs = np.nonzero(depth > 0)
    if len(xs) == 0:
        return np.zeros((0, 3))
    step = max(1, len(xs) // max_points)
    xs, ys = xs[::step], ys[::step]
    z = depth[ys, xs].astype(np.float64)
    cam_points = np.linalg.inv(camera.intrinsic) @ np.stack([xs * z, ys * z, z])
    rot, trans = camera.extrinsic[:3, :3], camera.extrinsic[:3, 3]
    return (rot.T @ (cam_points - trans[:, None])).T


def visible(camera: Camera, points: np.ndarray, depth: np.ndarray | None) -> np.ndarray:
    """(N,) bool: ``points`` (N, 3) project inside ``camera``'s image, in front, and (if
    ``depth`` (H, W) is given) within 1% of the depth it sees there."""
    cam = points @ camera.extrinsic[:3, :3].T + camera.extrinsic[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pix = cam @ camera.intrinsic.T
        x, y = pix[:, 0] / z, pix[:, 1] / z
    inside = (z > 0) & (x >= 0) & (x <= camera.width - 1) & (y >= 0) & (y <= camera.height - 1)
    if depth is None:
        return inside
    seen = np.zeros(len(points), dtype=bool)
    xi, yi = np.round(x[inside]).astype(int), np.round(y[inside]).astype(int)
    there = depth[yi, xi]
    seen[inside] = np.abs(there - z[inside]) < 0.01 * z[inside]
    return seen


def rank_sources(cameras: list[Camera], points: list[np.ndarray], depths: list[np.ndarray] | None = None,
                 max_sources: int = 10) -> list[PairEntry]:
    """A ``pair.txt`` entry per view: the best ``max_sources`` other views, best first.

    ``points[i]`` (N_i, 3) are world points seen by view ``i``; ``depths[i]`` (H, W) that view's
    depth map for the occlusion test (or ``None`` to test the frustum only). Views scoring 0
    are left out, so a line can be shorter than ``max_sources``.
    """
    centres = np.stack([c.centre for c in cameras])
    entries = []
    for ref, ref_points in enumerate(points):
        scores = np.zeros(len(cameras))
        if len(ref_points):
            to_ref = centres[ref] - ref_points
            to_ref /= np.linalg.norm(to_ref, axis=1, keepdims=True)
            for src, camera in enumerate(cameras):
                if src == ref:
                    continue
                seen = visible(camera, ref_points, None if depths is None else depths[src])
                if not seen.any():
                    continue
                to_src = centres[src] - ref_points[seen]
                to_src /= np.linalg.norm(to_src, axis=1, keepdims=True)
                cosine = np.clip(np.sum(to_ref[seen] * to_src, axis=1), -1.0, 1.0)
                scores[src] = angle_score(np.degrees(np.arccos(cosine))).sum()
        order = [int(v) for v in np.argsort(-scores, kind="stable") if v != ref and scores[v] > 0][:max_sources]
        entries.append(PairEntry(ref=ref, sources=order, scores=[float(scores[v]) for v in order]))
    return entries
