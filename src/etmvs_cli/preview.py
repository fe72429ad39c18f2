"""Pictures for people: coloured depth and confidence previews, contact sheets, a cloud and a mesh
seen from a camera."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.io.atomic import atomic_path, write_failed


def colorize_depth(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8 BGR, near = warm, far = cool, robust to outliers.

    The colour scale spans the 2nd to 98th percentile of the valid depths; invalid pixels
    (non-finite, non-positive or outside ``valid``) are black.
    """
    depth = np.asarray(depth, dtype=np.float32)
    ok = np.isfinite(depth) & (depth > 0)
    if valid is not None:
        ok &= valid
    out = np.zeros((*depth.shape, 3), dtype=np.uint8)
    if not ok.any():
        return out
    lo, hi = np.percentile(depth[ok], [2, 98])
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-12), 0, 1)
    colored = cv2.applyColorMap(((1 - scaled) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[ok] = colored[ok]
    return out


def colorize_confidence(confidence: np.ndarray) -> np.ndarray:
    """(H, W) confidence in [0, 1] -> (H, W, 3) uint8 BGR (viridis: dark = unsure)."""
    scaled = np.clip(np.nan_to_num(confidence, nan=0.0), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)


def depth_preview(image_rgb: np.ndarray, depth: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """Image | depth | confidence side by side, (H, 3W, 3) uint8 BGR, all at the depth's size."""
    height, width = depth.shape
    image = np.asarray(image_rgb)
    if image.dtype != np.uint8:
        image = np.clip(image * 255 + 0.5, 0, 255).astype(np.uint8)
    image = cv2.resize(image[:, :, ::-1], (width, height), interpolation=cv2.INTER_AREA)
    return np.concatenate([image, colorize_depth(depth), colorize_confidence(confidence)], axis=1)


def draw_label(image_bgr: np.ndarray, text: str, origin: tuple[int, int] = (8, 24)) -> None:
    """Write ``text`` in white on a darkened box at ``origin`` (the text's baseline start), in
    place, so that it reads on bright skies and walls as well as on dark backgrounds."""
    font, scale, thickness = cv2.FONT_HERSHEY_SIMPLEX, 0.7, 2
    (width, height), baseline = cv2.getTextSize(text, font, scale, thickness)
    x, y = origin
    top, bottom = max(y - height - 6, 0), min(y + baseline + 4, image_bgr.shape[0])
    left, right = max(x - 6, 0), min(x + width + 6, image_bgr.shape[1])
    box = image_bgr[top:bottom, left:right]
    box[:] = (box.astype(np.float32) * 0.35).astype(np.uint8)
    cv2.putText(image_bgr, text, origin, font, scale, (255, 255, 255), thickness, cv2.LINE_AA)


def contact_sheet(paths: Sequence[Path], columns: int = 2, tile_width: int = 960) -> np.ndarray:
    """Tile the pictures at ``paths`` into one (rows x columns) BGR image, labelled by file stem."""
    tiles = []
    for path in paths:
        tile = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if tile is None:
            continue
        scale = tile_width / tile.shape[1]
        tile = cv2.resize(tile, (tile_width, max(1, round(tile.shape[0] * scale))), interpolation=cv2.INTER_AREA)
        draw_label(tile, path.stem)
        tiles.append(tile)
    if not tiles:
        return np.zeros((64, tile_width, 3), dtype=np.uint8)
    tile_height = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, tile_height - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % columns)
    rows = [np.concatenate(tiles[i : i + columns], axis=1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)


def write_image(path: str | Path, image_bgr: np.ndarray) -> None:
    """Write a PNG or JPEG atomically (the suffix picks the format)."""
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), image_bgr):
            raise write_failed(path)


def render_points(
    points: np.ndarray,
    colors: np.ndarray,
    intrinsic: np.ndarray,
    extrinsic: np.ndarray,
    height: int,
    width: int,
    radius: int = 1,
) -> np.ndarray:
    """Splat a coloured cloud into a camera, nearest point wins: (H, W, 3) uint8 BGR.

    Args:
        points: (N, 3) world coordinates. colors: (N, 3) uint8 RGB.
        intrinsic: (3, 3) for an image of ``height x width``. extrinsic: (4, 4) world-to-camera.
        radius: half size in pixels of the square each point covers.
    """
    cam = np.asarray(points, np.float64) @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    front = cam[:, 2] > 1e-9
    cam, rgb = cam[front], np.asarray(colors, np.uint8)[front]
    pix = cam @ np.asarray(intrinsic, np.float64).T
    x = np.round(pix[:, 0] / pix[:, 2]).astype(np.int64)
    y = np.round(pix[:, 1] / pix[:, 2]).astype(np.int64)
    image = np.zeros((height, width, 3), np.uint8)
    zbuffer = np.full((height, width), np.inf)
    order = np.argsort(-cam[:, 2])  # far first, so nearer points overwrite them
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            px, py = x[order] + dx, y[order] + dy
            inside = (px >= 0) & (px < width) & (py >= 0) & (py < height)
            px, py, depth, color = px[inside], py[inside], cam[order, 2][inside], rgb[order][inside]
            nearer = depth < zbuffer[py, px]
            zbuffer[py[nearer], px[nearer]] = depth[nearer]
            image[py[nearer], px[nearer]] = color[nearer][:, ::-1]
    return image


def render_mesh(
    vertices: np.ndarray,
    triangles: np.ndarray,
    intrinsic: np.ndarray,
    extrinsic: np.ndarray,
    height: int,
    width: int,
) -> np.ndarray:
    """Shade a triangle mesh as a camera sees it, in clay grey: (H, W, 3) uint8 BGR.

    Each pixel's ray is cast against the mesh (open3d's ray casting on the CPU); a hit is lit by
    a light at the camera, both faces alike (``40 + 215 |cos|`` of the angle between the ray and
    the face normal), so the shape reads without the colours; a miss stays black.

    Args:
        vertices: (V, 3) world coordinates. triangles: (F, 3) vertex indices.
        intrinsic: (3, 3) for an image of ``height x width``. extrinsic: (4, 4) world-to-camera.
    """
    from etmvs_cli.surface.raycast import MeshRaycaster

    hits = MeshRaycaster(vertices, triangles).pixels(intrinsic, extrinsic, height, width)
    cosine = np.abs(np.einsum("hwc,hwc->hw", hits.direction, hits.normal))
    shade = np.where(hits.covered, 40 + 215 * cosine, 0)
    return np.repeat(np.round(shade).astype(np.uint8)[..., None], 3, axis=2)
