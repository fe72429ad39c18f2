"""Voxel de-duplication of a fused cloud: one point per occupied cell of a regular grid.

The grid is anchored at the world origin (cell ``floor(p / size)``), so the same points give the
same cells wherever they are processed: a cloud cut into tiles along cell boundaries and merged
tile by tile gives exactly the points of the whole cloud merged at once (see
:mod:`etmvs_cli.fusion.tiles`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def voxel_keys(points: np.ndarray, size: float) -> np.ndarray:
    """(N, 3) float64: the grid cell of each of ``points`` (N, 3), as whole numbers."""
    return np.floor(np.asarray(points, dtype=np.float64) / size)


@dataclass
class VoxelMerged:
    """The merged cloud: ``points`` (M, 3) float32, ``colors`` (M, 3) uint8, ``normals`` (M, 3)
    float32 or None, and ``first`` (M,) int64, the index of each cell's first input point
    (for what the merge does not average, such as the viewpoint)."""

    points: np.ndarray
    colors: np.ndarray | None
    normals: np.ndarray | None
    first: np.ndarray


def voxel_merge(points: np.ndarray, colors: np.ndarray | None, normals: np.ndarray | None,
                size: float) -> VoxelMerged:
    """Merge the points (N, 3) that share a grid cell of edge ``size`` into their mean.

    Colours (N, 3) uint8 are averaged and rounded, normals (N, 3) averaged and made unit again
    (the first point's where they cancel). Cells come out in lexicographic order of their
    (x, y, z) index; sums run in input order, so the result does not depend on how the input was
    split as long as each cell's points keep their order.
    """
    keys = voxel_keys(points, size)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse, minlength=len(first)).astype(np.float64)

    def mean(values: np.ndarray) -> np.ndarray:
        values = np.asarray(values, dtype=np.float64)
        return np.stack([np.bincount(inverse, weights=values[:, axis], minlength=len(first))
                         for axis in range(values.shape[1])], axis=1) / counts[:, None]

    merged_points = mean(points).astype(np.float32)
    merged_colors = None if colors is None else np.clip(np.rint(mean(colors)), 0, 255).astype(np.uint8)
    merged_normals = None
    if normals is not None:
        summed = mean(normals)
        length = np.linalg.norm(summed, axis=1, keepdims=True)
        fallback = np.asarray(normals, dtype=np.float64)[first]
        merged_normals = np.where(length > 1e-6, summed / np.maximum(length, 1e-12), fallback).astype(np.float32)
    return VoxelMerged(points=merged_points, colors=merged_colors, normals=merged_normals, first=first)
