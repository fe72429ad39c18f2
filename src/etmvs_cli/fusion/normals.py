"""Point normals for a fused cloud, oriented towards the cameras (Poisson meshing needs them).

Two ways:

- :func:`estimate_normals`: open3d's plane fit to the nearest fused points, its sign then
  chosen so that the normal faces the camera of the view the point came from. Uses every view's
  points together; costs a nearest-neighbour search (a few microseconds per point).
- :func:`depth_map_normals` (the default of ``etmvs fuse``): from the view's own depth map, the
  cross product of the surface's tangents along the image rows and columns (one-sided
  differences over ``step`` pixels, on the side with the smaller depth jump, so that a depth
  edge does not bend the normal). Oriented by construction, and about as cheap as the
  back-projection itself.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def estimate_normals(points: np.ndarray, viewpoints: np.ndarray, neighbours: int = 20) -> np.ndarray:
    """Unit normals of ``points`` (N, 3), each facing its ``viewpoints`` row (N, 3) -> (N, 3) float32.

    ``neighbours`` nearest points define each local plane (scale-free, so no radius to choose).
    """
    import open3d as o3d  # imported here: only this way of estimating normals needs it

    points = np.asarray(points)
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=max(int(neighbours), 3)))
    normals = np.asarray(cloud.normals, dtype=np.float32)
    towards_camera = np.einsum("ij,ij->i", np.asarray(viewpoints, np.float32) - points, normals)
    normals[towards_camera < 0] *= -1.0
    return normals


def depth_map_normals(depth: Tensor, intrinsic: Tensor, extrinsic: Tensor, index: Tensor, step: int = 2) -> Tensor:
    """World-space unit normals at some pixels of a depth map, facing the camera.

    ``depth`` (H, W), ``intrinsic`` (3, 3), ``extrinsic`` (4, 4) world-to-camera, ``index`` (M,)
    flat pixel indices -> (M, 3) float32. Pixels without a usable neighbour pair get the viewing
    direction reversed (facing the camera).
    """
    height, width = depth.shape
    dtype = torch.float32
    flat = depth.reshape(-1).to(dtype)
    rows, cols = torch.meshgrid(torch.arange(height, device=depth.device, dtype=dtype),
                                torch.arange(width, device=depth.device, dtype=dtype), indexing="ij")
    lift = torch.linalg.inv(intrinsic.to(torch.float64)).to(dtype)
    cloud = lift @ torch.stack((cols.reshape(-1) * flat, rows.reshape(-1) * flat, flat))  # (3, H W)
    row = torch.div(index, width, rounding_mode="floor")
    col = index % width

    def point(r: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        """Camera-space point (3, M) at pixel (r, c) and whether it exists (M,)."""
        inside = (r >= 0) & (r < height) & (c >= 0) & (c < width)
        at = r.clamp(0, height - 1) * width + c.clamp(0, width - 1)
        return cloud[:, at], inside & (flat[at] > 0)

    centre = cloud[:, index]
    d0 = centre[2]

    def tangent(dr: int, dc: int) -> tuple[Tensor, Tensor]:
        """Tangent (3, M) towards the neighbour with the smaller depth jump; (M,) whether one exists."""
        ahead, ok_ahead = point(row + dr, col + dc)
        behind, ok_behind = point(row - dr, col - dc)
        jump_ahead = torch.where(ok_ahead, (ahead[2] - d0).abs(), torch.inf)
        jump_behind = torch.where(ok_behind, (behind[2] - d0).abs(), torch.inf)
        use_ahead = jump_ahead <= jump_behind
        return torch.where(use_ahead, ahead - centre, centre - behind), ok_ahead | ok_behind

    along_row, ok_row = tangent(0, step)
    along_col, ok_col = tangent(step, 0)
    normal = torch.linalg.cross(along_row, along_col, dim=0)  # (3, M), camera frame
    length = _length(normal)
    usable = ok_row & ok_col & (length > 0) & torch.isfinite(length)
    normal = torch.where(usable, normal, -centre)
    facing_away = (normal[0] * centre[0] + normal[1] * centre[1] + normal[2] * centre[2]) > 0
    normal = torch.where(facing_away, -normal, normal)  # face the camera (the origin)
    normal = normal / _length(normal).clamp_min(1e-12)
    rotation = extrinsic[:3, :3].to(dtype)
    return (rotation.T @ normal).T.contiguous()


def _length(vectors: Tensor) -> Tensor:
    """(3, M) -> (M,) Euclidean lengths (written out: a reduction over the short first axis is slow)."""
    return torch.sqrt(vectors[0] * vectors[0] + vectors[1] * vectors[1] + vectors[2] * vectors[2])
