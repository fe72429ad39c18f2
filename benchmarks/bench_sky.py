"""The halo of sky points in a fused cloud, before and after the sky is carved (``--sky``).

A point that a view sees on its sky (:mod:`etmvs_cli.sky`) cannot be on the surface: the sky's
rays meet nothing. The figure is the share of fused points that at least one view sees on its
sky. So that the carving is not judged by the masks it used, the views are split: the carving
uses every view but every ``--every``-th, and the halo is counted on the views held back.

    python benchmarks/bench_sky.py WS [--every 4] [--picture sky_halo.png]

``WS``: a workspace of ``etmvs reconstruct`` run without ``--sky`` (``WS/depth`` and
``WS/fused.ply``). The sky masks are those ``--sky`` would use (with the surface check of
:func:`etmvs_cli.sky.leave_out_surfaces` against this cloud).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.io.ply import read_ply
from etmvs_cli.masks import carve, seen_pixels
from etmvs_cli.sky import sky_mask_views


def on_sky(points: np.ndarray, views) -> np.ndarray:
    """(N,) bool: which points some view in ``views`` sees on its sky."""
    return ~carve(points, views) if views else np.zeros(len(points), bool)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("workspace", type=Path)
    parser.add_argument("--every", type=int, default=4, help="hold back views 0, N, 2N, ... for counting")
    parser.add_argument("--picture", type=Path, help="write the first held-back view with the points it sees on its "
                                                     "sky in red, before and after the carving")
    args = parser.parse_args()
    depth_dir = args.workspace / "depth"
    cloud = read_ply(args.workspace / "fused.ply")
    points = cloud["points"]
    started = time.perf_counter()
    by_ref = sky_mask_views(depth_dir, points)
    from etmvs_cli.io.mvsnet import read_pair

    refs = [entry.ref for entry in read_pair(depth_dir / "pair.txt")]
    views = list(by_ref.values())
    held = {ref for index, ref in enumerate(refs) if index % args.every == 0}
    carving = [view for ref, view in by_ref.items() if ref not in held]
    counting = [view for ref, view in by_ref.items() if ref in held]
    seconds = time.perf_counter() - started
    print(f"{args.workspace}: {len(points):,} fused points, {len(refs)} views, {len(views)} with sky "
          f"(masks in {seconds:.1f} s); counting on {len(counting)} held-back views with sky")
    everywhere = on_sky(points, views)
    print(f"on the sky of some view (all views): {everywhere.sum():,} = {100 * everywhere.mean():.2f} %")
    before = on_sky(points, counting)
    kept = carve(points, carving) if carving else np.ones(len(points), bool)
    after = before & kept
    print(f"on the sky of a held-back view: before {before.sum():,} = {100 * before.mean():.2f} % of the points; "
          f"after carving with the other {len(carving)} views' sky: {after.sum():,} = "
          f"{100 * after.sum() / max(kept.sum(), 1):.2f} % of the {kept.sum():,} points kept")
    if args.picture and counting:
        first = min(held & set(by_ref))
        _picture(depth_dir, first, ~by_ref[first].keep, points, kept, args.picture)
        print(f"picture: {args.picture}")


def _picture(depth_dir: Path, ref: int, sky: np.ndarray, points: np.ndarray, kept: np.ndarray, path: Path) -> None:
    """View ``ref`` with its ``sky`` (H, W) tinted and the points it sees there in red: all
    ``points``, then those ``kept``."""
    from etmvs_cli.io.mvsnet import read_cam

    image = cv2.imread(str(sorted((depth_dir / "images").glob(f"{ref:08d}.*"))[0]))
    cam = read_cam(depth_dir / "cams" / f"{ref:08d}_cam.txt", dtype=np.float64)
    panels = []
    for selection in (np.ones(len(points), bool), kept):
        panel = image.copy()
        panel[sky] = (0.6 * panel[sky] + 0.4 * np.array([255, 160, 60])).astype(np.uint8)
        _, row, col = seen_pixels(points[selection], cam.intrinsic, cam.extrinsic, *sky.shape)
        hit = sky[row, col]
        panel[row[hit], col[hit]] = (0, 0, 255)
        panels.append(panel)
    cv2.imwrite(str(path), np.concatenate(panels, axis=1))


if __name__ == "__main__":
    main()
