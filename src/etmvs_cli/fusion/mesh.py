"""A coloured triangle mesh from a fused point cloud: open3d screened Poisson reconstruction.

Poisson reconstruction closes the surface everywhere, also far from the data, where it
invents a smooth "balloon". Each vertex comes with a density (how many points supported it);
vertices below a low quantile of that density are removed, and so is anything outside the
cloud's (slightly padded) bounding box. The solve's octree spans the cloud, so a few stray
points far from the surface would make every cell coarser: points outside the box that holds
all but the outermost few of each axis (padded) are left out first. Vertex colours are
interpolated from the points' colours. After the solve, faces far from every point and small
pieces are removed (:mod:`etmvs_cli.surface.clean`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from etmvs_cli.errors import EmptyResultError, InputError
from etmvs_cli.io.atomic import atomic_path, write_failed
from etmvs_cli.io.ply import read_ply

if TYPE_CHECKING:  # open3d takes seconds to import: only the meshing functions load it
    import open3d as o3d

    from etmvs_cli.masks import MaskedView

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".gltf", ".glb")
#: the "far from every point" of the area share the mesh stage reports, in median point spacings
FAR_METRIC_SPACINGS = 4.0


@dataclass
class MeshOptions:
    """- ``depth``: octree depth of the Poisson solve (9: about 512 cells across the scene).
    - ``density_quantile``: remove vertices whose density is below this quantile (0 keeps all).
    - ``voxel_size``: thin the cloud on this grid first (scene units; None: use every point).
    - ``crop``: remove vertices outside the cloud's bounding box padded by 2 % of its size.
    - ``stray_share``: leave out the points outside the box from this quantile to 1 minus it on
      each axis, padded by 5 % of its size (0 keeps every point). In a cloud without strays
      the padding holds every point; far strays go, so they do not set the octree's extent.
    - ``far_spacings``, ``min_piece_share``: the clean-up after the solve, see
      :class:`etmvs_cli.surface.clean.CleanOptions` (0 and 0 keep the whole surface).
    """

    depth: int = 9
    density_quantile: float = 0.02
    voxel_size: float | None = None
    crop: bool = True
    stray_share: float = 0.001
    far_spacings: float = 4.0
    min_piece_share: float = 0.01

    def clean_options(self):
        from etmvs_cli.surface.clean import CleanOptions

        return CleanOptions(far_spacings=self.far_spacings, min_piece_share=self.min_piece_share)

    def validate(self) -> None:
        if not 1 <= self.depth <= 16:
            raise InputError(f"--mesh-depth must be in 1..16, got {self.depth}")
        if not 0.0 <= self.density_quantile < 1.0:
            raise InputError(f"--mesh-trim must be in [0, 1), got {self.density_quantile}")
        if self.voxel_size is not None and not self.voxel_size > 0:
            raise InputError(f"voxel size must be positive, got {self.voxel_size}")
        if not 0.0 <= self.stray_share < 0.5:
            raise InputError(f"the stray share must be in [0, 0.5), got {self.stray_share}")
        self.clean_options().validate()


@dataclass
class MeshResult:
    path: Path
    num_vertices: int
    num_triangles: int
    trimmed_vertices: int
    stray_points: int = 0
    #: what the clean-up removed (and ``trimmed_vertices``, as above) and the share of the area far
    #: from every point before and after (see :func:`clean_and_measure`)
    clean: dict | None = None
    #: the mesh written, for a caller that goes on with it (a preview) without reading it back
    mesh: o3d.geometry.TriangleMesh | None = field(default=None, repr=False)


def stray_mask(points: np.ndarray, share: float) -> np.ndarray:
    """(N, 3) points -> (N,) bool, True for the points inside the box that spans the ``share`` to
    ``1 - share`` quantiles of each axis, padded by 5 % of the box's largest side."""
    if share == 0 or len(points) == 0:
        return np.ones(len(points), dtype=bool)
    low, high = np.quantile(points, [share, 1.0 - share], axis=0)
    pad = 0.05 * float(np.max(high - low))
    return np.all((points >= low - pad) & (points <= high + pad), axis=1)


def poisson_mesh(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None = None,
                 options: MeshOptions | None = None) -> tuple[o3d.geometry.TriangleMesh, int, int]:
    """Screened Poisson mesh of ``points`` (N, 3) with ``normals`` (N, 3) and optional ``colors``
    (N, 3) uint8 -> (mesh with per-vertex colours when given, number of vertices trimmed, number
    of stray points left out, see :func:`stray_mask`)."""
    import open3d as o3d

    options = options or MeshOptions()
    options.validate()
    points = np.asarray(points)
    keep = stray_mask(points, options.stray_share)
    if not keep.all():
        points, normals = points[keep], np.asarray(normals)[keep]
        colors = None if colors is None else np.asarray(colors)[keep]
    if len(points) < 4:
        raise EmptyResultError(f"cannot mesh {len(points)} points (Poisson needs at least 4)")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    if colors is not None:
        cloud.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255.0)
    if options.voxel_size is not None:
        cloud = cloud.voxel_down_sample(options.voxel_size)
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        cloud, depth=options.depth, scale=1.1, linear_fit=False)
    densities = np.asarray(densities)
    before = len(mesh.vertices)
    if options.density_quantile > 0 and len(densities):
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, options.density_quantile))
    if options.crop:
        box = cloud.get_axis_aligned_bounding_box()
        pad = 0.02 * np.max(box.get_extent())
        mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(box.min_bound - pad, box.max_bound + pad))
    mesh.remove_unreferenced_vertices()
    mesh.remove_degenerate_triangles()
    if len(mesh.triangles) == 0:
        raise EmptyResultError("Poisson reconstruction left no triangle after trimming; try a lower --mesh-trim")
    return mesh, before - len(mesh.vertices), int((~keep).sum())


def write_mesh(path: str | Path, mesh: o3d.geometry.TriangleMesh) -> None:
    """Write ``mesh`` atomically; the format follows the suffix (binary for PLY)."""
    import open3d as o3d

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"mesh format must be one of {', '.join(MESH_SUFFIXES)}", path)
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False,
                                          print_progress=False):
            raise write_failed(path)


def clean_and_measure(mesh: o3d.geometry.TriangleMesh, points: np.ndarray,
                      options: MeshOptions) -> tuple[o3d.geometry.TriangleMesh, dict]:
    """Clean a Poisson mesh of ``points`` (N, 3) (:func:`etmvs_cli.surface.clean.clean_mesh`);
    the record says what each rule removed and the share of the surface area farther than
    :data:`FAR_METRIC_SPACINGS` median point spacings from every point, before and after."""
    from etmvs_cli.surface.clean import PointIndex, clean_mesh, far_area_share

    index = PointIndex(points)

    def far_share(spacing: float) -> float:
        return round(far_area_share(np.asarray(mesh.vertices), np.asarray(mesh.triangles), index,
                                    FAR_METRIC_SPACINGS * spacing), 5)

    spacing = index.median_spacing()
    before = far_share(spacing)
    mesh, report = clean_mesh(mesh, index, options.clean_options(), spacing)
    return mesh, report.as_dict() | {"far_area_share_before": before, "far_area_share_after": far_share(spacing)}


def remove_outside_masks(mesh: o3d.geometry.TriangleMesh, views: Sequence[MaskedView]) -> int:
    """Remove, in place, the faces whose centroid a view sees on a masked pixel
    (:func:`etmvs_cli.masks.carve`); returns how many."""
    from etmvs_cli.masks import carve

    vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    outside = ~carve(vertices[triangles].mean(axis=1), views)
    if outside.any():
        mesh.remove_triangles_by_mask(outside)
        mesh.remove_unreferenced_vertices()
    return int(outside.sum())


def mesh_point_cloud(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None,
                     out_path: str | Path, options: MeshOptions | None = None,
                     masks: Sequence[MaskedView] = ()) -> MeshResult:
    """Poisson-mesh points (see :func:`poisson_mesh`), clean the mesh (:func:`clean_and_measure`),
    remove what the views' ``masks`` leave out (:func:`remove_outside_masks`) and write it to
    ``out_path``."""
    out_path = Path(out_path)
    if out_path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"mesh format must be one of {', '.join(MESH_SUFFIXES)}", out_path)
    options = options or MeshOptions()
    mesh, trimmed, strays = poisson_mesh(points, normals, colors, options)
    mesh, clean = clean_and_measure(mesh, points, options)
    clean = {"trimmed_vertices": trimmed, **clean}
    if masks:
        clean["outside_mask_faces"] = remove_outside_masks(mesh, masks)
        if len(mesh.triangles) == 0:
            raise EmptyResultError("every face of the mesh falls outside the masks")
    write_mesh(out_path, mesh)
    return MeshResult(path=out_path, num_vertices=len(mesh.vertices), num_triangles=len(mesh.triangles),
                      trimmed_vertices=trimmed, stray_points=strays, clean=clean, mesh=mesh)


def mesh_from_ply(cloud_path: str | Path, out_path: str | Path, options: MeshOptions | None = None,
                  masks: Sequence[MaskedView] = ()) -> MeshResult:
    """Mesh a fused PLY (it must have normals, as ``etmvs fuse`` writes them); see
    :func:`mesh_point_cloud` for ``masks``."""
    cloud = read_ply(cloud_path)
    if "normals" not in cloud:
        raise InputError("point cloud has no normals (fuse with normals to mesh it)", cloud_path)
    return mesh_point_cloud(cloud["points"], cloud["normals"], cloud.get("colors"), out_path, options, masks)
