"""Ray-cast rendering of a :class:`SynthScene`: exact depth, Lambertian plus highlight shading.

Rays go through the integer pixel coordinates ``(x, y)`` (the MVSNet convention, no half-pixel
offset) with directions ``R^T K^-1 (x, y, 1)``, whose camera ``z`` is 1, so open3d's hit
distance ``t_hit`` *is* the depth along the optical axis: the ground truth is the ray caster's
answer, not an interpolation. Colour is averaged over ``supersample^2`` rays per pixel (spread
symmetrically around the pixel's point, so the image stays centred on it); shadows come from a
second cast towards the light. Every view gets its own light direction, intensity, exposure,
white balance, vignetting and sensor noise, drawn by the caller (:func:`draw_lighting`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from etmvs_cli.training.synth.rigs import Camera
from etmvs_cli.training.synth.scene import Surface, SynthScene

_REMAP_COLUMNS = 4096  # cv2.remap maps must stay well below 32767 per side


@dataclass
class Lighting:
    """One view's light and camera response.

    ``direction`` (3,) unit vector towards the light; ``intensity`` of that light, ``ambient``
    level; ``exposure`` gain, ``white_balance`` (3,) per-channel gains, ``vignetting`` fall-off
    at the corners (0 = none), ``noise`` standard deviation after the 1/2.2 gamma.
    """

    direction: np.ndarray
    intensity: float
    ambient: float
    exposure: float
    white_balance: np.ndarray
    vignetting: float
    noise: float


def draw_lighting(rng: np.random.Generator, scene: SynthScene, jitter: float) -> Lighting:
    """A view's lighting: the scene's light moved by about ``jitter`` radians, with an exposure
    change of about ``jitter`` stops and small white-balance and noise changes."""
    direction = scene.light_direction + rng.normal(0.0, jitter, 3)
    direction /= np.linalg.norm(direction)
    return Lighting(
        direction=direction,
        intensity=float(rng.uniform(0.8, 1.1)),
        ambient=float(scene.ambient * rng.uniform(0.85, 1.15)),
        exposure=float(np.exp(rng.normal(0.0, jitter))),
        white_balance=rng.uniform(0.95, 1.05, 3),
        vignetting=float(rng.uniform(0.0, 0.3)),
        noise=float(rng.uniform(0.002, 0.015)),
    )


@dataclass
class Hits:
    """What a set of rays hit. ``t`` (N,) distance (inf for a miss), ``surface`` (N,) index into
    the scene's surfaces (-1 for a miss), ``points`` (N, 3) and ``normals`` (N, 3) in world
    coordinates (normals face the ray), ``directions`` (N, 3) the rays' directions."""

    t: np.ndarray
    surface: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    directions: np.ndarray

    def groups(self) -> list[tuple[int, np.ndarray]]:
        """``(surface index, ray indices)`` for every surface hit at least once."""
        order = np.argsort(self.surface, kind="stable")
        ids = self.surface[order]
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
        ends = np.r_[starts[1:], len(ids)]
        return [(int(ids[a]), order[a:b]) for a, b in zip(starts, ends) if ids[a] >= 0]


def triplanar(texture: np.ndarray, frame: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N, 3) albedo of ``points`` (N, 3) with ``normals`` (N, 3) from a tiling (T, T, 3) texture.

    ``frame`` (3, 4) maps world points to texture space (one unit = one tile). The three axis
    projections are blended with weights ``|n|^4``, so a surface takes its texture from the axis
    it faces; look-ups are bilinear and wrap around.
    """
    size = texture.shape[0]
    padded = np.pad(texture, ((0, 1), (0, 1), (0, 0)), mode="wrap")
    coords = np.mod((points @ frame[:, :3].T + frame[:, 3]) * size, size).astype(np.float32)
    weights = np.square(np.square(normals @ frame[:, :3].T))
    weights /= weights.sum(axis=1, keepdims=True) + 1e-12
    colour = np.zeros((len(points), 3), dtype=np.float32)
    for axis in range(3):
        use = np.flatnonzero(weights[:, axis] > 1e-3)
        if not len(use):
            continue
        others = [a for a in range(3) if a != axis]
        uv = coords[use][:, others]
        count = len(uv)
        rows = -(-count // _REMAP_COLUMNS)
        maps = np.zeros((rows * _REMAP_COLUMNS, 2), dtype=np.float32)
        maps[:count] = uv
        maps = maps.reshape(rows, _REMAP_COLUMNS, 2)
        looked = cv2.remap(padded, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        colour[use] += weights[use, axis, None] * looked.reshape(-1, 3)[:count]
    return colour


class Renderer:
    """Casts rays against one scene. ``threads`` for open3d (0 = all cores)."""

    def __init__(self, scene: SynthScene, threads: int = 1):
        self.scene = scene
        self.threads = threads
        self._caster = o3d.t.geometry.RaycastingScene()
        for surface in scene.surfaces:
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(surface.vertices)
            mesh.triangle.indices = o3d.core.Tensor(surface.triangles)
            self._caster.add_triangles(mesh)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Cast rays ``origins + t directions`` ((N, 3) each, any length) and shade-ready results."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        result = self._caster.cast_rays(o3d.core.Tensor(rays), nthreads=self.threads)
        t = result["t_hit"].numpy()
        hit = np.isfinite(t)
        surface = np.where(hit, result["geometry_ids"].numpy().astype(np.int64), -1)
        points = origins + np.where(hit, t, 0.0)[:, None] * directions
        normals = result["primitive_normals"].numpy().astype(np.float64)
        primitive = result["primitive_ids"].numpy().astype(np.int64)
        uvs = result["primitive_uvs"].numpy().astype(np.float64)
        hits = Hits(t=t, surface=surface, points=points, normals=normals, directions=directions)
        for index, sel in hits.groups():
            surf = self.scene.surfaces[index]
            if surf.vertex_normals is None:
                continue
            corners = surf.vertex_normals[surf.triangles[primitive[sel]]]  # (n, 3, 3)
            u, v = uvs[sel, 0:1], uvs[sel, 1:2]
            smooth = (1.0 - u - v) * corners[:, 0] + u * corners[:, 1] + v * corners[:, 2]
            normals[sel] = smooth / (np.linalg.norm(smooth, axis=1, keepdims=True) + 1e-12)
        facing = np.sum(normals * directions, axis=1) > 0
        normals[facing] *= -1.0
        return hits

    def shadowed(self, hits: Hits, light: np.ndarray) -> np.ndarray:
        """(N,) bool: the hit point cannot see the light (misses count as lit)."""
        hit = hits.surface >= 0
        scale = np.maximum(np.abs(hits.points).max(axis=1), 1.0)
        origins = hits.points + hits.normals * (1e-4 * scale)[:, None]
        rays = np.concatenate([origins, np.broadcast_to(light, origins.shape)], axis=1).astype(np.float32)
        occluded = self._caster.test_occlusions(o3d.core.Tensor(rays), nthreads=self.threads).numpy()
        return occluded & hit

    def albedo(self, hits: Hits) -> np.ndarray:
        """(N, 3) surface colour of every hit (0 for misses)."""
        colour = np.zeros((len(hits.t), 3), dtype=np.float32)
        for index, sel in hits.groups():
            surf = self.scene.surfaces[index]
            colour[sel] = triplanar(surf.texture, surf.texture_frame, hits.points[sel], hits.normals[sel])
        return colour

    def radiance(self, hits: Hits, albedo: np.ndarray, lighting: Lighting) -> np.ndarray:
        """(N, 3) linear radiance under ``lighting``; misses get the scene's background."""
        light = lighting.direction
        lit = ~self.shadowed(hits, light)
        diffuse = np.clip(hits.normals @ light, 0.0, None) * lit
        view = -hits.directions / np.linalg.norm(hits.directions, axis=1, keepdims=True)
        half = view + light
        half /= np.linalg.norm(half, axis=1, keepdims=True) + 1e-12
        specular_strength = np.array([s.specular for s in self.scene.surfaces] + [0.0])[hits.surface]
        shininess = np.array([s.shininess for s in self.scene.surfaces] + [1.0])[hits.surface]
        highlight = specular_strength * np.clip(np.sum(hits.normals * half, axis=1), 0.0, None) ** shininess * lit
        out = albedo * (lighting.ambient + lighting.intensity * diffuse)[:, None]
        out += (lighting.intensity * highlight)[:, None]
        miss = hits.surface < 0
        out[miss] = self.scene.background
        return out

    def camera_rays(self, camera: Camera, offset: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
        """Origins and directions ((H*W, 3) each, row-major) through pixel points ``(x, y) + offset``;
        each direction has camera ``z`` = 1."""
        ys, xs = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
        pixels = np.stack([xs.ravel() + offset[0], ys.ravel() + offset[1], np.ones(xs.size)], axis=1)
        rot = camera.extrinsic[:3, :3]
        directions = pixels @ (rot.T @ np.linalg.inv(camera.intrinsic)).T
        origins = np.broadcast_to(camera.centre, directions.shape)
        return np.ascontiguousarray(origins), directions

    def depth(self, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Exact depth (H, W) float32 (0 where nothing is hit) and the hit surface index (H, W)."""
        hits = self.cast(*self.camera_rays(camera))
        depth = np.where(hits.surface >= 0, hits.t, 0.0).astype(np.float32)
        return depth.reshape(camera.height, camera.width), hits.surface.reshape(camera.height, camera.width)

    def images(self, camera: Camera, lightings: list[Lighting], rng: np.random.Generator,
               supersample: int = 2) -> list[np.ndarray]:
        """One (H, W, 3) float32 image in [0, 1] per lighting, anti-aliased over ``supersample^2``
        rays per pixel; the camera response (exposure, white balance, vignetting, gamma, noise)
        is applied per image."""
        steps = (np.arange(supersample) + 0.5) / supersample - 0.5
        sums = [np.zeros((camera.height * camera.width, 3)) for _ in lightings]
        for dy in steps:
            for dx in steps:
                hits = self.cast(*self.camera_rays(camera, (dx, dy)))
                albedo = self.albedo(hits)
                for total, lighting in zip(sums, lightings):
                    total += self.radiance(hits, albedo, lighting)
        ys, xs = np.mgrid[0 : camera.height, 0 : camera.width]
        corner = np.hypot((xs - camera.width / 2) / (camera.width / 2), (ys - camera.height / 2) / (camera.height / 2))
        images = []
        for total, lighting in zip(sums, lightings):
            linear = total.reshape(camera.height, camera.width, 3) / supersample**2
            linear = linear * lighting.exposure * lighting.white_balance
            linear *= (1.0 - lighting.vignetting * (corner**2) / 2.0)[..., None]
            image = np.clip(linear, 0.0, None) ** (1.0 / 2.2)
            image += rng.normal(0.0, lighting.noise, image.shape)
            images.append(np.clip(image, 0.0, 1.0).astype(np.float32))
        return images


def surface_is_foreground(scene: SynthScene, surface_index: np.ndarray) -> np.ndarray:
    """Bool array like ``surface_index``: the pixel shows a foreground surface."""
    flags = np.array([s.foreground for s in scene.surfaces] + [False])
    return flags[surface_index]


__all__ = ["Hits", "Lighting", "Renderer", "Surface", "draw_lighting", "surface_is_foreground", "triplanar"]
