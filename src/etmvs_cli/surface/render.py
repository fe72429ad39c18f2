"""A mesh seen from a camera in its colours: a textured mesh (bilinear texture look-up) or a
vertex-coloured one (colours interpolated across each face), for comparing with a photo."""

from __future__ import annotations

import cv2
import numpy as np

from etmvs_cli.surface.raycast import MeshRaycaster
from etmvs_cli.surface.texture import TexturedMesh


def render_textured(mesh: TexturedMesh, intrinsic: np.ndarray, extrinsic: np.ndarray, height: int,
                    width: int) -> tuple[np.ndarray, np.ndarray]:
    """-> ((H, W, 3) uint8 RGB, (H, W) bool covered); black where the mesh is not seen."""
    hits = MeshRaycaster(mesh.vertices, mesh.triangles).pixels(intrinsic, extrinsic, height, width)
    corners = mesh.uvs[mesh.triangles[np.maximum(hits.face, 0)]]  # (H, W, 3, 2)
    uv = np.einsum("hwc,hwcd->hwd", hits.barycentric, corners)
    size = np.array(mesh.texture.shape[1::-1], np.float32)
    texel = (uv * size - 0.5).astype(np.float32)  # texel centres at integer coordinates for remap
    image = cv2.remap(mesh.texture, texel[..., 0], texel[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    image[~hits.covered] = 0
    return image, hits.covered


def render_vertex_colours(vertices: np.ndarray, triangles: np.ndarray, colours: np.ndarray, intrinsic: np.ndarray,
                          extrinsic: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """``colours`` (V, 3) uint8 RGB -> ((H, W, 3) uint8 RGB, (H, W) bool covered)."""
    hits = MeshRaycaster(vertices, triangles).pixels(intrinsic, extrinsic, height, width)
    corners = np.asarray(colours, np.float32)[np.asarray(triangles)[np.maximum(hits.face, 0)]]
    image = np.einsum("hwc,hwcd->hwd", hits.barycentric, corners)
    image = np.clip(image + 0.5, 0, 255).astype(np.uint8)
    image[~hits.covered] = 0
    return image, hits.covered
