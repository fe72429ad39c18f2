"""Synthetic Tanks and Temples scenes: a scan, its crop volume, trajectories and reconstructions.

Two kinds:

- :func:`lattice_scene`: a flat scan on a lattice of spacing tau / 2 (one point per voxel of the
  final downsampling, so that the evaluated points are the points themselves) and a
  reconstruction on the same lattice with holes, a band lifted by 2 tau, noise below tau and
  floating outliers, whose precision and recall are counted by construction (below).
- :func:`box_scene`: random samples of a floor and two walls with a reconstruction sampled
  afresh, noisy, with a hole and outliers: well conditioned for registration, for comparing the
  whole pipeline with the toolbox's.

The scan is in its own frame; the reference SfM lives in another (``reference_to_scan``) and the
reconstruction in a third (``recon_to_scan``): :func:`write_scene_dir` and
:func:`write_reconstruction` write every file in the frame it belongs to.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from etmvs_cli.evaluation.tnt_data import write_crop_volume
from etmvs_cli.io.ply import write_ply
from etmvs_cli.io.trajectory import Trajectory, write_log

TAU = 0.003  # Ignatius
SCENE = "Ignatius"


def similarity(scale: float, rotvec, translation) -> np.ndarray:
    """4 x 4 matrix ``x -> scale R x + t``."""
    matrix = np.identity(4)
    matrix[:3, :3] = scale * Rotation.from_rotvec(rotvec).as_matrix()
    matrix[:3, 3] = translation
    return matrix


def apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def ring_poses(count: int, radius: float, height: float, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(count, 4, 4) camera-to-world poses on a ring, looking at ``center`` (rotation part orthonormal)."""
    poses = []
    for angle in np.linspace(0, 2 * np.pi, count, endpoint=False):
        eye = np.array(center) + [radius * np.cos(angle), radius * np.sin(angle), height * (1 + 0.2 * np.sin(3 * angle))]
        forward = (np.array(center) - eye) / np.linalg.norm(np.array(center) - eye)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        pose = np.identity(4)
        pose[:3, :3] = np.column_stack([right, down, forward])
        pose[:3, 3] = eye
        poses.append(pose)
    return np.array(poses)


def poses_in_frame(poses_scan: np.ndarray, frame_to_scan: np.ndarray) -> np.ndarray:
    """Camera-to-world poses expressed in another frame: ``inv(frame_to_scan) @ pose``. The
    rotation block then carries the frame's scale, as the benchmark's logs of SfM frames do."""
    return np.linalg.inv(frame_to_scan) @ poses_scan


def trajectory(poses: np.ndarray) -> Trajectory:
    count = len(poses)
    return Trajectory(np.column_stack([np.arange(count), np.arange(count), np.zeros(count, int)]), poses)


@dataclass
class Crop:
    axis: str
    axis_min: float
    axis_max: float
    polygon: np.ndarray  # (K, 3), the axis coordinate ignored


def write_scene_dir(root: Path, scan: np.ndarray, crop: Crop, reference_to_scan: np.ndarray,
                    poses_scan: np.ndarray, name: str = SCENE) -> Path:
    """The benchmark's files of scene ``name`` in ``root/name``."""
    scene_dir = root / name
    scene_dir.mkdir(parents=True)
    write_ply(scene_dir / f"{name}.ply", scan)
    write_crop_volume(scene_dir / f"{name}.json", crop.axis, crop.axis_min, crop.axis_max, crop.polygon)
    np.savetxt(scene_dir / f"{name}_trans.txt", reference_to_scan)
    write_log(scene_dir / f"{name}_COLMAP_SfM.log", trajectory(poses_in_frame(poses_scan, reference_to_scan)))
    count = len(poses_scan)
    lines = [str(count), str(count)] + [f"{k + 1} {k + 1}" for k in range(count)]
    (scene_dir / f"{name}_mapping_reference.txt").write_text("\n".join(lines) + "\n")
    return scene_dir


def write_reconstruction(folder: Path, points_scan: np.ndarray, recon_to_scan: np.ndarray, poses_scan: np.ndarray,
                         camera_noise: float = 0.0, seed: int = 0) -> tuple[Path, Path]:
    """``folder/recon.ply`` and ``folder/recon.log`` in the reconstruction's frame; camera centres
    jittered by ``camera_noise`` (scan units) before the change of frame."""
    poses = poses_scan.copy()
    if camera_noise:
        poses[:, :3, 3] += np.random.default_rng(seed).normal(scale=camera_noise, size=(len(poses), 3))
    folder.mkdir(parents=True, exist_ok=True)
    write_ply(folder / "recon.ply", apply(np.linalg.inv(recon_to_scan), points_scan))
    write_log(folder / "recon.log", trajectory(poses_in_frame(poses, recon_to_scan)))
    return folder / "recon.ply", folder / "recon.log"


@dataclass
class LatticeScene:
    scan: np.ndarray
    reconstruction: np.ndarray
    crop: Crop
    precision: float
    recall: float

    @property
    def fscore(self) -> float:
        return 2 * self.precision * self.recall / (self.precision + self.recall)


def lattice_scene(size: int = 120, seed: int = 0, lifted: bool = True, near_outliers: bool = True) -> LatticeScene:
    """A ``size`` x ``size`` lattice of spacing h = tau / 2 on z = 0 inside the crop, more outside.

    The reconstruction has one point per lattice column except in a hole (columns 20..29 of x
    and a square), and in a band lifted to 2 tau (columns 50..55, if ``lifted``); columns at
    lattice distance 2 or less from those sit at 0.3 tau (so that no distance falls on tau
    itself), columns 80 on carry noise uniform in (-0.9, 0.9) tau, the rest sit on the scan; plus
    outliers at 5 tau (if ``near_outliers``, close enough to pull an ICP) and 0.3 m above, and
    points outside the crop. Then, counting without any distance computation:

    - precision: every point of a column kept (distance to the scan = its height, below tau) is
      counted, lifted points and outliers are not;
    - recall: a scan point counts where its column is kept, or where one of its 8 neighbouring
      columns is (distance at most sqrt(2 h^2 + (0.3 tau)^2) < tau, the next lattice distance,
      sqrt(4 h^2 + (0.3 tau)^2), being above tau).
    """
    rng = np.random.default_rng(seed)
    h = TAU / 2
    i, j = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    hole = ((i >= 20) & (i < 30)) | ((i >= 60) & (i < 70) & (j >= 30) & (j < 40))
    band = ((i >= 50) & (i < 56)) if lifted else np.zeros_like(hole)
    missing = hole | band
    kept = ~missing
    # lattice distance <= 2 to a missing column: a 5 x 5 neighbourhood less its four corners
    near = np.zeros_like(missing)
    padded = np.pad(missing, 2)
    for di in range(-2, 3):
        for dj in range(-2, 3):
            if di * di + dj * dj <= 4:
                near |= padded[2 + di:2 + di + size, 2 + dj:2 + dj + size]
    heights = np.zeros((size, size))
    noisy = (i >= 80) & kept & ~near
    heights[noisy] = rng.uniform(-0.9, 0.9, noisy.sum()) * TAU
    heights[near & kept] = 0.3 * TAU
    heights[band] = 2 * TAU
    xy = np.stack([i * h, j * h], axis=-1)
    scan_inside = np.column_stack([xy.reshape(-1, 2), np.zeros(size * size)])
    recon_surface = np.column_stack([xy[~hole], heights[~hole]])
    outlier_cols = rng.choice(np.flatnonzero(kept & ~near), size=200, replace=False)
    far = np.column_stack([xy.reshape(-1, 2)[outlier_cols[100:]], np.full(100, 0.3)])
    near_points = np.column_stack([xy.reshape(-1, 2)[outlier_cols[:100]], np.full(100, 5 * TAU)])
    outliers = np.concatenate([far, near_points]) if near_outliers else far
    # outside the crop: a patch beyond the polygon (both clouds) and points above axis_max (reconstruction)
    beyond = scan_inside[: size * 10] + [size * h + 0.05, 0.0, 0.0]
    above = scan_inside[rng.choice(size * size, 300, replace=False)] + [0.0, 0.0, 0.6]
    scan = np.concatenate([scan_inside, beyond])
    reconstruction = np.concatenate([recon_surface, outliers, beyond, above])
    # the polygon's edges half a step outside the lattice; axis Z from -0.5 m to 0.5 m
    lo, hi = -h / 2, (size - 0.5) * h
    crop = Crop("Z", -0.5, 0.5, np.array([[lo, lo, 0], [hi, lo, 0], [hi, hi, 0], [lo, hi, 0]]))
    kept_count = int(kept.sum())
    precision = kept_count / (kept_count + int(band.sum()) + len(outliers))
    padded = np.pad(kept, 1)
    recalled = np.zeros_like(kept)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            recalled |= padded[1 + di:1 + di + size, 1 + dj:1 + dj + size]
    recall = int(recalled.sum()) / (size * size)
    return LatticeScene(scan, reconstruction, crop, precision, recall)


def box_scene(points: int = 60_000, seed: int = 0, side: float = 0.4) -> tuple[np.ndarray, np.ndarray, Crop]:
    """A floor and two walls of edge ``side`` (metres), scanned densely; a reconstruction sampled
    afresh with normal noise of tau / 3, a hole of 0.15 ``side`` in the floor, 3 % outliers, and
    points outside the crop. Returns ``(scan, reconstruction, crop)``; the crop is a pentagon across Z."""
    rng = np.random.default_rng(seed)
    k = side / 0.4

    def sample(count: int) -> np.ndarray:
        u, v = rng.uniform(0, side, (2, count))
        face = rng.integers(0, 3, count)
        return np.where(face[:, None] == 0, np.column_stack([u, v, np.zeros(count)]),
                        np.where(face[:, None] == 1, np.column_stack([u, np.zeros(count), v]),
                                 np.column_stack([np.zeros(count), u, v])))

    scan = sample(points)
    recon = sample(points)
    recon += rng.normal(scale=TAU / 3, size=(points, 3))
    in_hole = (np.abs(recon[:, 0] - 0.25 * k) < 0.03 * k) & (np.abs(recon[:, 1] - 0.25 * k) < 0.03 * k) & (recon[:, 2] < 0.01 * k)
    recon = recon[~in_hole]
    outliers = rng.uniform(0, side, (points * 3 // 100, 3))
    outside = sample(2000) + [1.5 * side, 0.0, 0.0]
    recon = np.concatenate([recon, outliers, outside])
    scan = np.concatenate([scan, sample(2000) + [1.5 * side, 0.0, 0.0]])
    polygon = k * np.array([[-0.01, -0.01, 0], [0.41, -0.01, 0], [0.43, 0.2, 0], [0.41, 0.41, 0], [-0.01, 0.41, 0]])
    return scan, recon, Crop("Z", -0.02 * k, 0.38 * k, polygon)
