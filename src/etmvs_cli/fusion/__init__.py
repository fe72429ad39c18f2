"""Depth maps to a coloured point cloud (dynamic-check or fixed-threshold fusion), and a mesh."""

from etmvs_cli.fusion.fuse import (
    FusedCloud,
    FusionOptions,
    FusionResult,
    ViewStats,
    fuse_cloud,
    fuse_workspace,
)
from etmvs_cli.fusion.mesh import MeshOptions, MeshResult, mesh_from_ply, mesh_point_cloud

__all__ = [
    "FusedCloud", "FusionOptions", "FusionResult", "MeshOptions", "MeshResult", "ViewStats",
    "fuse_cloud", "fuse_workspace", "mesh_from_ply", "mesh_point_cloud",
]
