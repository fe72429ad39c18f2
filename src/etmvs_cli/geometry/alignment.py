"""Similarity alignment of camera sets, and pose errors against a reference calibration.

Conventions: a pose is world-to-camera, ``x_cam = R @ x_world + t``; its centre is
``C = -R.T @ t``. A similarity ``(s, R, t)`` maps ``x -> s * R @ x + t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """``x -> scale * rotation @ x + translation``; ``rotation`` (3, 3), ``translation`` (3,)."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3)."""
        return self.scale * np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def transform_pose(self, rotation: np.ndarray, translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A world-to-camera pose ``(R (3, 3), t (3,))`` of the old world, expressed in the new one.

        The camera frame is scaled with the world, so the camera keeps its place relative to
        the transformed scene: ``R' = R S^T``, ``t' = s t - R' T``.
        """
        new_rotation = np.asarray(rotation, np.float64) @ self.rotation.T
        return new_rotation, self.scale * np.asarray(translation, np.float64) - new_rotation @ self.translation


def umeyama(source: np.ndarray, target: np.ndarray) -> Similarity:
    """The least-squares similarity taking ``source`` (N, 3) onto ``target`` (N, 3), N >= 3.

    Umeyama (1991), "Least-squares estimation of transformation parameters between two point
    patterns": minimises ``sum |target_i - (s R source_i + t)|^2`` with ``det(R) = +1``.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"umeyama needs two (N, 3) arrays of the same shape, got {source.shape} and {target.shape}")
    if len(source) < 3:
        raise ValueError("umeyama needs at least 3 point pairs")
    mean_s, mean_t = source.mean(axis=0), target.mean(axis=0)
    src, tgt = source - mean_s, target - mean_t
    var_s = (src**2).sum() / len(src)
    if var_s <= 0:
        raise ValueError("umeyama: the source points all coincide")
    cov = tgt.T @ src / len(src)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / var_s)
    return Similarity(scale, rotation, mean_t - scale * rotation @ mean_s)


def rotation_angle_deg(rotation: np.ndarray) -> np.ndarray:
    """Angle in degrees of rotation matrices (..., 3, 3) (0 for the identity)."""
    rotation = np.asarray(rotation, dtype=np.float64)
    cos = (np.trace(rotation, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = rotation - np.swapaxes(rotation, -1, -2)
    sin = np.linalg.norm(np.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], axis=-1), axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))  # stable near 0 and 180 degrees, unlike arccos


def mean_rotation(rotations: np.ndarray) -> np.ndarray:
    """Chordal L2 mean of rotations (N, 3, 3): the rotation nearest to their sum."""
    u, _, vt = np.linalg.svd(np.asarray(rotations, dtype=np.float64).sum(axis=0))
    sign = np.eye(3)
    sign[2, 2] = np.sign(np.linalg.det(u @ vt))
    return u @ sign @ vt


def camera_centers(rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """World-to-camera ``R`` (N, 3, 3) and ``t`` (N, 3) -> centres (N, 3) ``-R^T t``."""
    return -np.einsum("nji,nj->ni", np.asarray(rotations, np.float64), np.asarray(translations, np.float64))


def similarity_from_poses(
    rotations_src: np.ndarray,
    centers_src: np.ndarray,
    rotations_dst: np.ndarray,
    centers_dst: np.ndarray,
    scale: float | None = None,
) -> Similarity:
    """The similarity taking the world of a camera set onto the world of the same cameras
    elsewhere, from the N cameras seen in both.

    The rotation averages the per-camera estimates ``R_dst_i^T R_src_i``, so it needs no more
    than one camera, unlike a fit to centres alone. The scale is ``scale`` when given (e.g. from
    shared points), else the ratio of the centres' spreads about their means (N >= 2). The
    translation matches the centres' means.

    Args:
        rotations_src, rotations_dst: (N, 3, 3) world-to-camera rotations.
        centers_src, centers_dst: (N, 3) camera centres.
    """
    centers_src = np.asarray(centers_src, dtype=np.float64).reshape(-1, 3)
    centers_dst = np.asarray(centers_dst, dtype=np.float64).reshape(-1, 3)
    if len(centers_src) == 0:
        raise ValueError("similarity_from_poses needs at least one shared camera")
    per_camera = np.einsum("nji,njk->nik", np.asarray(rotations_dst, np.float64), np.asarray(rotations_src, np.float64))
    rotation = mean_rotation(per_camera)
    if scale is None:
        spread_src = np.linalg.norm(centers_src - centers_src.mean(axis=0), axis=1).mean()
        spread_dst = np.linalg.norm(centers_dst - centers_dst.mean(axis=0), axis=1).mean()
        if spread_src <= 0:
            raise ValueError("similarity_from_poses: without a scale it needs two cameras with distinct centres")
        scale = spread_dst / spread_src
    translation = centers_dst.mean(axis=0) - scale * rotation @ centers_src.mean(axis=0)
    return Similarity(float(scale), rotation, translation)


@dataclass
class PoseErrors:
    """Per-camera errors of estimated poses against reference poses after a similarity fit.

    ``rotation_deg`` (N,): angle of ``R_ref @ (R_est @ R_align^T)^T``; ``center_error`` (N,):
    distance between the aligned estimated centre and the reference centre, divided by
    ``scene_size`` (the mean distance of the reference centres from their centroid).
    """

    names: list[str]
    rotation_deg: np.ndarray
    center_error: np.ndarray
    scene_size: float
    alignment: Similarity


def pose_errors(
    names: list[str],
    rotations_est: np.ndarray,
    translations_est: np.ndarray,
    rotations_ref: np.ndarray,
    translations_ref: np.ndarray,
) -> PoseErrors:
    """Align estimated cameras to reference cameras (Umeyama on centres) and measure each.

    All arrays are world-to-camera: rotations (N, 3, 3), translations (N, 3), N >= 3, row i of
    every array being the camera ``names[i]``.
    """
    rotations_est = np.asarray(rotations_est, dtype=np.float64)
    rotations_ref = np.asarray(rotations_ref, dtype=np.float64)
    centers_est = camera_centers(rotations_est, translations_est)
    centers_ref = camera_centers(rotations_ref, translations_ref)
    alignment = umeyama(centers_est, centers_ref)
    aligned_rot = rotations_est @ alignment.rotation.T
    rotation_deg = rotation_angle_deg(rotations_ref @ np.swapaxes(aligned_rot, -1, -2))
    scene_size = float(np.linalg.norm(centers_ref - centers_ref.mean(axis=0), axis=1).mean())
    center_error = np.linalg.norm(alignment.apply(centers_est) - centers_ref, axis=1) / scene_size
    return PoseErrors(list(names), rotation_deg, center_error, scene_size, alignment)
