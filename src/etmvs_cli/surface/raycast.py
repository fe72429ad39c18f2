"""Ray casting against a triangle mesh (open3d's embree scene, CPU): the face and barycentric
coordinates behind each pixel of a pinhole camera, and the first hit along arbitrary rays."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PixelHits:
    """What a camera sees of a mesh, per pixel of an ``(H, W)`` image.

    - ``face``: (H, W) int64 face index, -1 where the ray misses.
    - ``barycentric``: (H, W, 3) float32 weights of the face's three corners (zero on a miss).
    - ``depth``: (H, W) float32 distance along the ray (inf on a miss).
    - ``normal``: (H, W, 3) float32 face normal of the hit.
    - ``direction``: (H, W, 3) float32 unit direction of each pixel's ray, in world coordinates.
    """

    face: np.ndarray
    barycentric: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    direction: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        """(H, W) bool: the pixels whose ray hits the mesh."""
        return self.face >= 0


class MeshRaycaster:
    """One mesh, cast against many times. ``vertices`` (V, 3), ``triangles`` (F, 3)."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                                 o3d.core.Tensor(np.ascontiguousarray(triangles, np.uint32)))

    def first_hits(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays ``origins`` (N, 3) + t ``directions`` (N, 3) -> (face (N,) int64 with -1 for a miss,
        t (N,) float32, inf for a miss; in units of ``directions``' length)."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        hits = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        face = hits["primitive_ids"].numpy().astype(np.int64)
        t = hits["t_hit"].numpy()
        face[~np.isfinite(t)] = -1
        return face, t

    def pixels(self, intrinsic: np.ndarray, extrinsic: np.ndarray, height: int, width: int) -> PixelHits:
        """The mesh as a camera sees it: ``intrinsic`` (3, 3) for ``height x width`` pixels,
        ``extrinsic`` (4, 4) world-to-camera; pixel (r, c) is the ray through
        (x, y) = (c + 0.5, r + 0.5), COLMAP's convention, which the workspace's cams follow."""
        o3d = self._o3d
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(np.asarray(intrinsic, np.float64)), o3d.core.Tensor(np.asarray(extrinsic, np.float64)),
            width, height)
        hits = self.scene.cast_rays(rays)
        t = hits["t_hit"].numpy()
        hit = np.isfinite(t)
        face = np.where(hit, hits["primitive_ids"].numpy().astype(np.int64), -1)
        uv = hits["primitive_uvs"].numpy()
        barycentric = np.stack([1.0 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], axis=-1)
        barycentric = np.where(hit[..., None], barycentric, 0.0).astype(np.float32)
        directions = rays.numpy()[..., 3:]
        length = np.linalg.norm(directions, axis=-1, keepdims=True)
        return PixelHits(face=face, barycentric=barycentric, depth=(t * length[..., 0]).astype(np.float32),
                         normal=hits["primitive_normals"].numpy(), direction=directions / length)
