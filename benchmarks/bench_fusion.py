"""``etmvs fuse`` against the authors' fusion: whole process, default options, side by side.

A DTU-sized workspace (16 views at 1152 x 864, 10 sources each by default) generated in a
temporary folder: a sphere on a disc seen by a ring of cameras, ray-cast depth maps with noise,
2 % outliers and wrong depths off the object, random confidences (higher on the object). Each
run is a fresh process, as a user runs it: ``etmvs fuse WS --out c.ply`` with its default
options against ``../shared/baseline/fuse_once.py WS out.ply``, alternating ``--repeats`` times
each. Printed: every time, the median of the per-pair ratios, the peak resident memory of both,
and how far the two clouds agree (point counts; share of points within 1e-5 of the other cloud).

    python benchmarks/bench_fusion.py                  # 16 views at 1152 x 864, 3 runs each
    python benchmarks/bench_fusion.py --views 8 --width 576 --height 432 --repeats 2   # quicker

Exits 0 with a reason when ``../shared/baseline`` is absent.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from side_by_side import BASELINE, alternate, baseline_missing_reason, machine_line, summarise

from etmvs_cli.io.mvsnet import CamFile, PairEntry, write_cam, write_pair, write_pfm
from etmvs_cli.io.ply import read_ply

SPHERE_CENTRE, SPHERE_RADIUS, DISC_RADIUS = np.array([0.0, 0.0, 0.6]), 0.6, 1.5


def make_synthetic_workspace(root: Path, views: int, width: int, height: int, sources: int,
                             seed: int = 0) -> None:
    """Write the test-output layout (cams/, images/, depth_est/, confidence/, pair.txt) of the
    sphere-on-a-disc scan under ``root``: ``views`` cameras on a ring, ``sources`` each."""
    rng = np.random.default_rng(seed)
    focal = 1.2 * width
    intrinsic = np.array([[focal, 0, width / 2 - 0.3], [0, focal, height / 2 + 0.2], [0, 0, 1]])
    centres, extrinsics = [], []
    for v in range(views):
        azimuth = 2 * math.pi * v / views
        elevation = math.radians(25 + 15 * math.sin(3 * azimuth))
        centre = 3.0 * np.array([math.cos(azimuth) * math.cos(elevation),
                                 math.sin(azimuth) * math.cos(elevation), math.sin(elevation)])
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        rotation = np.stack([right, down, forward])
        extrinsic = np.eye(4)
        extrinsic[:3, :3], extrinsic[:3, 3] = rotation, -rotation @ centre
        centres.append(centre)
        extrinsics.append(extrinsic)
    entries = []
    for v in range(views):
        angles = [math.degrees(math.acos(np.clip(np.dot(centres[v], centres[s]) /
                                                 (np.linalg.norm(centres[v]) * np.linalg.norm(centres[s])), -1, 1)))
                  for s in range(views)]
        order = [s for s in np.argsort(angles) if s != v][:sources]
        entries.append(PairEntry(ref=v, sources=[int(s) for s in order],
                                 scores=[float(100 - angles[s]) for s in order]))
    write_pair(root / "pair.txt", entries)

    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    for v in range(views):
        extrinsic = extrinsics[v]
        write_cam(root / "cams" / f"{v:08d}_cam.txt",
                  CamFile(extrinsic=extrinsic.astype(np.float32), intrinsic=intrinsic.astype(np.float32),
                          depth_min=1.0, depth_interval=0.01))
        rays_cam = np.stack([(xs - intrinsic[0, 2]) / focal, (ys - intrinsic[1, 2]) / focal, np.ones_like(xs)])
        rays = np.einsum("ij,jhw->ihw", extrinsic[:3, :3].T, rays_cam)  # world directions, z_cam = 1
        centre = centres[v]
        depth = np.full((height, width), np.inf)
        # sphere of radius 0.6 at (0, 0, 0.6)
        oc = centre - SPHERE_CENTRE
        a = np.einsum("ihw,ihw->hw", rays, rays)
        b = 2 * np.einsum("i,ihw->hw", oc, rays)
        c = oc @ oc - SPHERE_RADIUS**2
        disc = b * b - 4 * a * c
        hit = disc > 0
        t_sphere = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0))) / (2 * a), np.inf)
        depth = np.minimum(depth, np.where(t_sphere > 0, t_sphere, np.inf))
        # ground disc z = 0 of radius 1.5
        t_plane = -centre[2] / rays[2]
        on_disc = (t_plane > 0) & (np.hypot(centre[0] + t_plane * rays[0], centre[1] + t_plane * rays[1]) < DISC_RADIUS)
        depth = np.minimum(depth, np.where(on_disc, t_plane, np.inf))
        surface = np.isfinite(depth)
        depth = np.where(surface, depth * (1 + rng.normal(0, 2e-4, depth.shape)), rng.uniform(2.0, 4.0, depth.shape))
        outliers = rng.random(depth.shape) < 0.02
        depth[outliers] *= rng.uniform(0.9, 1.1, int(outliers.sum()))
        confidence = np.where(surface, rng.uniform(0.4, 1.0, depth.shape), rng.uniform(0.0, 0.7, depth.shape))
        write_pfm(root / "depth_est" / f"{v:08d}.pfm", depth.astype(np.float32))
        write_pfm(root / "confidence" / f"{v:08d}.pfm", confidence.astype(np.float32))
        shade = (80 + 150 * np.clip(np.abs(np.sin(xs / 37.0) * np.cos(ys / 23.0)), 0, 1)).astype(np.uint8)
        image = np.stack([shade, np.full_like(shade, 120 + v), 255 - shade], axis=-1)
        (root / "images").mkdir(exist_ok=True)
        cv2.imwrite(str(root / "images" / f"{v:08d}.jpg"), image)


def cloud_agreement(ours: np.ndarray, theirs: np.ndarray, tolerance: float = 1e-5) -> tuple[float, float]:
    """Share of each cloud's points within ``tolerance`` of a point of the other."""
    near_ours = cKDTree(theirs).query(ours, distance_upper_bound=tolerance)[0] < tolerance
    near_theirs = cKDTree(ours).query(theirs, distance_upper_bound=tolerance)[0] < tolerance
    return float(near_ours.mean()), float(near_theirs.mean())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=16)
    parser.add_argument("--width", type=int, default=1152)
    parser.add_argument("--height", type=int, default=864)
    parser.add_argument("--sources", type=int, default=10, help="pair.txt sources per view")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each side (alternating)")
    parser.add_argument("--keep", type=Path, help="generate the workspace here and keep it")
    args = parser.parse_args()
    reason = baseline_missing_reason()
    if reason is not None:
        print(f"skipped: {reason}")
        return 0
    with tempfile.TemporaryDirectory(prefix="bench_fusion_") as tmp:
        workspace = args.keep or Path(tmp) / "ws"
        if not (workspace / "pair.txt").is_file():
            started = time.perf_counter()
            make_synthetic_workspace(workspace, args.views, args.width, args.height, args.sources)
            print(f"(workspace generated in {time.perf_counter() - started:.1f} s)")
        ours_ply, theirs_ply = Path(tmp) / "ours.ply", Path(tmp) / "theirs.ply"
        ours = [sys.executable, "-m", "etmvs_cli", "fuse", str(workspace), "--out", str(ours_ply)]
        theirs = [sys.executable, str(BASELINE / "fuse_once.py"), str(workspace), str(theirs_ply)]
        print(f"machine: {machine_line()}")
        print(f"workspace: {args.views} views at {args.width} x {args.height}, {args.sources} sources each; "
              f"etmvs fuse with its default options")
        ours_runs, theirs_runs = alternate(ours, theirs, args.repeats, "fuse")
        summarise(ours_runs, theirs_runs, "etmvs fuse (default options) vs the authors' fusion, whole process")
        ours_points = read_ply(ours_ply)["points"].astype(np.float64)
        theirs_points = read_ply(theirs_ply)["points"].astype(np.float64)
        share_ours, share_theirs = cloud_agreement(ours_points, theirs_points)
        print(f"  points: etmvs {len(ours_points):,}, authors {len(theirs_points):,}; within 1e-5 of the other cloud: "
              f"{share_ours * 100:.3f} % of ours, {share_theirs * 100:.3f} % of theirs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
