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
from etmvs_cli.fusion.tiled import TiledResult, TileOptions, fuse_tiled

__all__ = [
    "FusedCloud", "FusionOptions", "FusionResult", "MeshOptions", "MeshResult", "TiledResult", "TileOptions",
    "ViewStats", "fuse_cloud", "fuse_workspace", "fuse_tiled", "mesh_from_ply", "mesh_point_cloud",
]
