"""Source views and depth ranges from a sparse model, as MVSNet prepares its scenes.

View selection (Yao et al., "MVSNet: Depth Inference for Unstructured Multi-view Stereo",
ECCV 2018, section 4.2): the score of a view pair is the sum, over the sparse points both views
see, of a piecewise Gaussian of the point's triangulation angle ``theta`` (degrees)::

    G(theta) = exp(-(theta - theta0)^2 / (2 sigma1^2))   if theta <= theta0
             = exp(-(theta - theta0)^2 / (2 sigma2^2))   otherwise

with ``theta0 = 5``, ``sigma1 = 1``, ``sigma2 = 10``: small baselines are penalised hard,
wide ones gently. Each view keeps its best-scoring sources.

Depth range: robust percentiles of the depths of the points a view sees, widened by a margin.
"""

from __future__ import annotations

import numpy as np

from etmvs_cli.io.mvsnet import PairEntry

THETA0_DEG = 5.0
SIGMA_BELOW_DEG = 1.0
SIGMA_ABOVE_DEG = 10.0


def angle_weight(
    theta_deg: np.ndarray,
    theta0: float = THETA0_DEG,
    sigma_below: float = SIGMA_BELOW_DEG,
    sigma_above: float = SIGMA_ABOVE_DEG,
) -> np.ndarray:
    """The piecewise Gaussian ``G(theta)`` of MVSNet's view selection, elementwise (degrees in)."""
    theta = np.asarray(theta_deg, dtype=np.float64)
    sigma = np.where(theta <= theta0, sigma_below, sigma_above)
    return np.exp(-((theta - theta0) ** 2) / (2.0 * sigma**2))


def visibility_matrix(observations: list[np.ndarray], num_points: int) -> np.ndarray:
    """(V, P) bool: ``[v, p]`` is true when view ``v`` sees point ``p``."""
    visible = np.zeros((len(observations), num_points), dtype=bool)
    for view, indices in enumerate(observations):
        visible[view, np.asarray(indices, dtype=np.int64)] = True
    return visible


def pair_scores(centers: np.ndarray, points: np.ndarray, observations: list[np.ndarray]) -> np.ndarray:
    """(V, V) symmetric view-pair scores, zero on the diagonal.

    ``scores[i, j] = sum of G(theta_p)`` over the points ``p`` seen by both views, ``theta_p``
    being the angle at ``p`` between the rays to the two camera centres.

    Args:
        centers: (V, 3) camera centres.
        points: (P, 3) sparse points.
        observations: V integer arrays, the indices of the points each view sees.
    """
    centers = np.asarray(centers, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    visible = visibility_matrix(observations, len(points))
    scores = np.zeros((len(centers), len(centers)), dtype=np.float64)
    for ref, indices in enumerate(observations):
        indices = np.unique(np.asarray(indices, dtype=np.int64))
        if indices.size == 0:
            continue
        rays = centers[None, :, :] - points[indices, None, :]  # (p, V, 3), point -> camera
        rays /= np.maximum(np.linalg.norm(rays, axis=2, keepdims=True), 1e-12)
        cosines = np.einsum("pk,pvk->pv", rays[:, ref], rays)  # (p, V)
        theta = np.degrees(np.arccos(np.clip(cosines, -1.0, 1.0)))
        scores[ref] = (angle_weight(theta) * visible[:, indices].T).sum(axis=0)
    np.fill_diagonal(scores, 0.0)
    return scores


def select_sources(scores: np.ndarray, num_sources: int = 10) -> list[PairEntry]:
    """Per view, the ``num_sources`` best-scoring other views with a positive score, best first.

    Ties keep the lower view id first, so the result does not depend on sort stability.
    """
    scores = np.asarray(scores, dtype=np.float64)
    entries = []
    for ref in range(len(scores)):
        row = scores[ref].copy()
        row[ref] = -np.inf
        order = sorted(range(len(row)), key=lambda v: (-row[v], v))
        chosen = [v for v in order if row[v] > 0][:num_sources]
        entries.append(PairEntry(ref=ref, sources=chosen, scores=[float(row[v]) for v in chosen]))
    return entries


def point_depths(extrinsic: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Depths (P,) of world points (P, 3) in the camera of a (4, 4) world-to-camera matrix."""
    extrinsic = np.asarray(extrinsic, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ extrinsic[2, :3] + extrinsic[2, 3]


def depth_range_from_depths(
    depths: np.ndarray,
    percentiles: tuple[float, float] = (1.0, 99.0),
    margin: float = 0.5,
    min_extent: float = 0.1,
) -> tuple[float, float]:
    """``(d_min, d_max)`` from point depths: robust percentiles widened by a margin.

    With ``lo, hi`` the percentiles of the positive depths and
    ``extent = max(hi - lo, min_extent * median)``, the range is
    ``[max(lo - margin * extent, lo / 2), hi + margin * extent]``: sparse points miss parts of
    the surface, so the range reaches past them, but it never comes closer than half the
    nearest depth. Raises ``ValueError`` when no depth is positive.
    """
    depths = np.asarray(depths, dtype=np.float64)
    depths = depths[np.isfinite(depths) & (depths > 0)]
    if depths.size == 0:
        raise ValueError("no point in front of the camera")
    lo, hi = np.percentile(depths, percentiles)
    extent = max(hi - lo, min_extent * float(np.median(depths)))
    return float(max(lo - margin * extent, lo / 2.0)), float(hi + margin * extent)


def depth_range_from_box(extrinsic: np.ndarray, box_min: np.ndarray, box_max: np.ndarray) -> tuple[float, float]:
    """``(d_min, d_max)``: the depths of an axis-aligned box's 8 corners in a camera.

    Raises ``ValueError`` when the whole box is behind the camera; a box the camera sits in
    starts at 1/1000 of its far depth.
    """
    box_min, box_max = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    corners = np.array([[x, y, z] for x in (box_min[0], box_max[0]) for y in (box_min[1], box_max[1])
                        for z in (box_min[2], box_max[2])])
    depths = point_depths(extrinsic, corners)
    far = float(depths.max())
    if far <= 0:
        raise ValueError("the bounding box is behind the camera")
    return max(float(depths.min()), far * 1e-3), far


def project(intrinsic: np.ndarray, extrinsic: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (P, 2) and depths (P,) of world points (P, 3) in a pinhole camera."""
    extrinsic = np.asarray(extrinsic, dtype=np.float64)
    cam = np.asarray(points, dtype=np.float64) @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    depth = cam[:, 2]
    pix = cam @ np.asarray(intrinsic, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        pix = pix[:, :2] / pix[:, 2:3]
    return pix, depth


def in_view(
    intrinsic: np.ndarray,
    extrinsic: np.ndarray,
    size: tuple[int, int],
    points: np.ndarray,
    depth_range: tuple[float, float] | None = None,
) -> np.ndarray:
    """(P,) bool: the points project inside an image of ``size = (width, height)`` in front of
    the camera (and within ``depth_range`` when given)."""
    pix, depth = project(intrinsic, extrinsic, points)
    width, height = size
    inside = (depth > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < width) & (pix[:, 1] >= 0) & (pix[:, 1] < height)
    if depth_range is not None:
        inside &= (depth >= depth_range[0]) & (depth <= depth_range[1])
    return inside


def frustum_samples(
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    sizes: np.ndarray,
    depth_ranges: np.ndarray,
    grid: int = 8,
    depth_steps: int = 5,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Stand-in sparse points for posed images that come without any: samples of each view's
    viewing volume, seen by every view into whose image and depth range they fall.

    Each view contributes ``grid x grid`` pixels times ``depth_steps`` depths spread over its
    depth range. Args: ``intrinsics`` (V, 3, 3), ``extrinsics`` (V, 4, 4), ``sizes`` (V, 2)
    ``(width, height)``, ``depth_ranges`` (V, 2). Returns points (V * grid^2 * depth_steps, 3)
    and per-view observation index arrays, for :func:`pair_scores`.
    """
    samples = []
    fractions = (np.arange(grid) + 0.5) / grid
    for K, E, (width, height), (d_min, d_max) in zip(intrinsics, extrinsics, sizes, depth_ranges):
        u, v = np.meshgrid(fractions * width, fractions * height)
        pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
        rays = pixels @ np.linalg.inv(K).T  # z = 1
        for depth in np.linspace(d_min, d_max, depth_steps):
            cam = rays * depth
            world = (cam - E[:3, 3]) @ E[:3, :3]
            samples.append(world)
    points = np.concatenate(samples, axis=0)
    observations = [
        np.flatnonzero(in_view(K, E, tuple(size), points, tuple(rng)))
        for K, E, size, rng in zip(intrinsics, extrinsics, sizes, depth_ranges)
    ]
    return points, observations
