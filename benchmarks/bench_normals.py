"""Normals from the depth maps (the default) against open3d's plane fit: time and mesh quality.

On the sphere-on-a-disc scan of ``bench_fusion.py`` (a known surface), the cloud is fused once
per normal method, then meshed by screened Poisson (``etmvs fuse --mesh`` settings). Printed per
method: seconds of the normals, the median / 90th-percentile angle between the estimated and
the true normals, and for the mesh the distance of its vertices to the true surface (accuracy)
and of points sampled on the visible true surface to the mesh (completeness), as median and
90th percentile in units of the sphere's radius.

    python benchmarks/bench_normals.py [--views 16 --width 576 --height 432 --mesh-depth 9]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_fusion import DISC_RADIUS, SPHERE_CENTRE, SPHERE_RADIUS, make_synthetic_workspace

from etmvs_cli.fusion import FusionOptions, fuse_cloud
from etmvs_cli.fusion.mesh import MeshOptions, poisson_mesh
from etmvs_cli.fusion.normals import estimate_normals


def distance_to_surface(points: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N,) distance to the sphere or the disc, whichever is nearer."""
    sphere = np.abs(np.linalg.norm(points - SPHERE_CENTRE, axis=1) - SPHERE_RADIUS)
    radial = np.hypot(points[:, 0], points[:, 1])
    beyond = np.maximum(radial - DISC_RADIUS, 0.0)
    disc = np.hypot(beyond, points[:, 2])
    return np.minimum(sphere, disc)


def true_normals(points: np.ndarray) -> np.ndarray:
    """(N, 3) points near the surface -> (N, 3) the normal of the nearer part, pointing outwards."""
    on_sphere = np.abs(np.linalg.norm(points - SPHERE_CENTRE, axis=1) - SPHERE_RADIUS) < np.abs(points[:, 2])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    outward = points - SPHERE_CENTRE
    normals[on_sphere] = outward[on_sphere] / np.linalg.norm(outward[on_sphere], axis=1, keepdims=True)
    return normals


def angle_degrees(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Unsigned angle between lines (the orientation is checked separately)."""
    cosine = np.abs(np.einsum("ij,ij->i", estimated, truth)) / np.linalg.norm(estimated, axis=1)
    return np.degrees(np.arccos(np.clip(cosine, 0.0, 1.0)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=16)
    parser.add_argument("--width", type=int, default=576)
    parser.add_argument("--height", type=int, default=432)
    parser.add_argument("--sources", type=int, default=10)
    parser.add_argument("--mesh-depth", type=int, default=9)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_normals_") as tmp:
        workspace = Path(tmp)
        make_synthetic_workspace(workspace, args.views, args.width, args.height, args.sources)
        print(f"sphere-on-a-disc scan, {args.views} views at {args.width} x {args.height}, Poisson depth {args.mesh_depth}")
        print("method   normals s   angle median / p90   facing the camera   mesh accuracy median / p90   "
              "completeness median / p90   triangles")
        for method in ("depth", "open3d"):
            started = time.perf_counter()
            cloud = fuse_cloud(workspace, FusionOptions(device="cpu", normals="depth" if method == "depth" else "none"))
            fused = time.perf_counter() - started
            if method == "open3d":
                started = time.perf_counter()
                normals = estimate_normals(cloud.points, cloud.viewpoints)
                seconds = time.perf_counter() - started
            else:
                normals = cloud.normals
                seconds = float("nan")  # computed inside the fusion
            truth = true_normals(cloud.points.astype(np.float64))
            angles = angle_degrees(normals.astype(np.float64), truth)
            towards = np.einsum("ij,ij->i", cloud.viewpoints - cloud.points, normals) > 0
            mesh, *_ = poisson_mesh(cloud.points, normals, cloud.colors, MeshOptions(depth=args.mesh_depth))
            vertices = np.asarray(mesh.vertices)
            accuracy = distance_to_surface(vertices) / SPHERE_RADIUS
            # completeness: the fused points projected onto the true surface stand for its seen part
            seen = cloud.points[distance_to_surface(cloud.points.astype(np.float64)) < 0.01 * SPHERE_RADIUS]
            completeness = cKDTree(vertices).query(seen[:: max(1, len(seen) // 200_000)])[0] / SPHERE_RADIUS
            timing = f"{seconds:9.2f}" if method == "open3d" else f"{'(in fusion)':>9s}"
            print(f"{method:7s}  {timing}   {np.median(angles):6.2f} / {np.percentile(angles, 90):6.2f} deg   "
                  f"{towards.mean() * 100:8.2f} %          {np.median(accuracy):.5f} / {np.percentile(accuracy, 90):.5f}"
                  f"            {np.median(completeness):.5f} / {np.percentile(completeness, 90):.5f}          "
                  f"{len(mesh.triangles):,}   (fusion {fused:.2f} s, {cloud.num_points:,} points)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
