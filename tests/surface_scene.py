"""A scene with exact geometry for the texture tests: a finely tessellated, gently curved sheet
with a high-frequency colour pattern painted on it, photographed by pinhole cameras (ray cast:
each pixel takes the pattern's colour at the surface point it sees)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.surface.raycast import MeshRaycaster
from etmvs_cli.surface.texture import TextureView

WIDTH, HEIGHT = 400, 300
INTRINSIC = np.array([[310.0, 0.0, 201.3], [0.0, 305.0, 148.7], [0.0, 0.0, 1.0]])


def sheet(cells: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (F, 3) triangles of the sheet z = 0.1 (x^2 + y^2) over [-1, 1]^2."""
    xs = np.linspace(-1.0, 1.0, cells + 1)
    x, y = np.meshgrid(xs, xs)
    vertices = np.column_stack([x.ravel(), y.ravel(), 0.1 * (x.ravel() ** 2 + y.ravel() ** 2)])
    index = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
    lower = np.stack([index[:-1, :-1], index[1:, :-1], index[:-1, 1:]], axis=-1).reshape(-1, 3)
    upper = np.stack([index[1:, :-1], index[1:, 1:], index[:-1, 1:]], axis=-1).reshape(-1, 3)
    return vertices, np.concatenate([lower, upper])


def pattern(points: np.ndarray) -> np.ndarray:
    """(N, 3) surface points -> (N, 3) float RGB in 0..255 (stripes a few pixels wide)."""
    x, y = points[:, 0], points[:, 1]
    return np.stack([128 + 100 * np.sin(47 * x) * np.cos(31 * y), 128 + 90 * np.cos(41 * x + 17 * y),
                     128 + 80 * np.sin(53 * y)], axis=-1)


def look_at(centre: np.ndarray, target=(0.0, 0.0, 0.0), down=(0.0, 1.0, 0.0)) -> np.ndarray:
    """(4, 4) world-to-camera extrinsic of a camera at ``centre`` looking at ``target``."""
    forward = np.asarray(target, float) - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(down, float))
    right /= np.linalg.norm(right)
    rotation = np.stack([right, np.cross(forward, right), forward])
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = rotation
    extrinsic[:3, 3] = -rotation @ centre
    return extrinsic


#: camera centres: four to texture from, the last one held back
CENTRES = [(0.05, 0.02, -3.0), (0.63, 0.17, -2.9), (-0.52, 0.41, -3.1), (0.31, -0.58, -2.8), (-0.21, -0.13, -3.05)]


@dataclass
class SurfaceScene:
    vertices: np.ndarray
    triangles: np.ndarray
    views: list[TextureView]


def photograph(vertices: np.ndarray, triangles: np.ndarray, extrinsic: np.ndarray, path: Path,
               exposure: float = 1.0, intrinsic: np.ndarray = INTRINSIC) -> TextureView:
    """Write the photo a camera takes of the painted sheet (black where it misses) to ``path``."""
    hits = MeshRaycaster(vertices, triangles).pixels(intrinsic, extrinsic, HEIGHT, WIDTH)
    points = np.einsum("hwc,hwcd->hwd", hits.barycentric, vertices[triangles[np.maximum(hits.face, 0)]])
    colours = pattern(points.reshape(-1, 3)).reshape(HEIGHT, WIDTH, 3) * exposure
    image = np.clip(colours + 0.5, 0, 255).astype(np.uint8)
    image[~hits.covered] = 0
    cv2.imwrite(str(path), image[:, :, ::-1])
    return TextureView(path, intrinsic, extrinsic, WIDTH, HEIGHT)


def make_scene(folder: Path, exposures: list[float] | None = None) -> SurfaceScene:
    """The sheet and its photos from :data:`CENTRES` (``exposures``: a gain per photo)."""
    folder.mkdir(parents=True, exist_ok=True)
    vertices, triangles = sheet()
    exposures = exposures or [1.0] * len(CENTRES)
    views = [photograph(vertices, triangles, look_at(np.array(centre)), folder / f"{i:08d}.png", exposure)
             for i, (centre, exposure) in enumerate(zip(CENTRES, exposures))]
    return SurfaceScene(vertices, triangles, views)
