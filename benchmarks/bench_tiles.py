"""``etmvs fuse`` with and without tiles on aerial captures of growing size: time and peak memory.

A survey-like workspace generated in a temporary folder: cameras on a grid 10 units above a
gently rolling ground (height 0.4 sin(x / 3) cos(y / 2)), looking straight down, each seeing
about 20 others' ground; depth maps ray-cast from the ground with 0.02 % noise, confidence 1,
images coloured by a pattern on the ground; pair.txt: the 10 nearest cameras. The ground grows
with the views, as a real survey does, so the fused cloud grows linearly with them
(about 19,000 points a view at the default 160 x 120).

At each size, ``etmvs fuse WS --out c.ply`` (the whole cloud in one process) and the same with
``--tile-points N`` (default 2,000,000; the merged cloud still written, streaming) run as fresh
processes, alternately, ``--repeats`` times each. Printed per size: every time, the median ratio,
the peak resident memory of both, and the point counts (equal: the tiles hold the same points).

    python benchmarks/bench_tiles.py                          # 250, 500, 1000, 2000 views
    python benchmarks/bench_tiles.py --sizes 100,200 --repeats 1 --plot scale.png
    python benchmarks/bench_tiles.py --tiled-args "--cluster ray --ray-actors 2"   # tiles on Ray
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from side_by_side import machine_line, run_child

from etmvs_cli.io.mvsnet import CamFile, PairEntry, write_cam, write_pair, write_pfm

HEIGHT_ABOVE_GROUND, SPACING, SOURCES = 10.0, 2.0, 10


def ground_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 0.4 * np.sin(x / 3.0) * np.cos(y / 2.0)


def ground_colour(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 BGR: stripes and checks on the ground, so every view's colours differ."""
    a = 0.5 + 0.5 * np.sin(x * 2.1) * np.cos(y * 1.3)
    b = 0.5 + 0.5 * np.cos(x * 0.37 + y * 0.53)
    return np.stack([40 + 180 * a, 60 + 150 * b, 200 - 120 * a * b], axis=-1).astype(np.uint8)


def make_aerial_workspace(root: Path, views: int, width: int, height: int, seed: int = 0) -> None:
    """Write the test-output layout of a downward-looking survey of ``views`` cameras."""
    rng = np.random.default_rng(seed)
    columns = max(1, round(math.sqrt(views * 4 / 3)))
    centres = np.array([[SPACING * (v % columns), SPACING * (v // columns), HEIGHT_ABOVE_GROUND]
                        for v in range(views)])
    focal = float(width)  # a footprint of 10 x 7.5 units at 10 units: overlap with ~20 neighbours
    intrinsic = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    rotation = np.diag([1.0, -1.0, -1.0])  # x right, y down the image = -y world, looking down -z
    distances = np.linalg.norm(centres[:, None, :2] - centres[None, :, :2], axis=-1)
    entries = []
    for v in range(views):
        order = [int(s) for s in np.argsort(distances[v], kind="stable") if s != v][:SOURCES]
        entries.append(PairEntry(ref=v, sources=order, scores=[float(100 - distances[v, s]) for s in order]))
    write_pair(root / "pair.txt", entries)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = rotation.T @ np.stack([(xs.ravel() - width / 2) / focal, (ys.ravel() - height / 2) / focal,
                                  np.ones(xs.size)])  # world directions with camera z = 1
    (root / "images").mkdir(parents=True, exist_ok=True)
    for v, centre in enumerate(centres):
        extrinsic = np.eye(4)
        extrinsic[:3, :3], extrinsic[:3, 3] = rotation, -rotation @ centre
        write_cam(root / "cams" / f"{v:08d}_cam.txt",
                  CamFile(extrinsic=extrinsic.astype(np.float32), intrinsic=intrinsic.astype(np.float32),
                          depth_min=8.0, depth_interval=0.02))
        depth = np.full(xs.size, HEIGHT_ABOVE_GROUND)
        for _ in range(8):  # fixed point of depth = (ground(x(depth), y(depth)) - camera z) / ray z
            ground = centre[:, None] + rays * depth
            depth = (ground_height(ground[0], ground[1]) - centre[2]) / rays[2]
        ground = centre[:, None] + rays * depth
        noisy = depth * (1 + rng.normal(0, 2e-4, depth.shape))
        write_pfm(root / "depth_est" / f"{v:08d}.pfm", noisy.reshape(height, width).astype(np.float32))
        write_pfm(root / "confidence" / f"{v:08d}.pfm", np.ones((height, width), np.float32))
        cv2.imwrite(str(root / "images" / f"{v:08d}.jpg"),
                    ground_colour(ground[0], ground[1]).reshape(height, width, 3), [cv2.IMWRITE_JPEG_QUALITY, 95])


def measure(views: int, args: argparse.Namespace, tmp: Path) -> dict:
    workspace = tmp / f"ws{views}"
    started = time.perf_counter()
    make_aerial_workspace(workspace, views, args.width, args.height)
    print(f"\n{views} views ({time.perf_counter() - started:.1f} s to generate)", flush=True)
    whole, tiled = tmp / "whole.ply", tmp / "tiled.ply"
    base = [sys.executable, "-m", "etmvs_cli", "fuse", str(workspace)]
    commands = {"whole": base + ["--out", str(whole)],
                "tiled": base + ["--out", str(tiled), "--tile-points", str(args.tile_points), *args.tiled_args.split()]}
    runs = {"whole": [], "tiled": []}
    for index in range(args.repeats):
        for side, command in commands.items():
            shutil.rmtree(tmp / "tiled_tiles", ignore_errors=True)  # a fresh run each time, never a resumed one
            run = run_child(command)
            runs[side].append(run)
            print(f"  pair {index + 1}: {side:5s} {run.seconds:7.2f} s (CPU {run.cpu_seconds:7.2f} s)  "
                  f"peak {run.peak_gb:5.2f} GB", flush=True)
    points = {side: json.loads(path.with_suffix(".stats.json").read_text())["num_points"]
              for side, path in (("whole", whole), ("tiled", tiled))}
    tiles = json.loads((tmp / "tiled_tiles" / "index.json").read_text())
    stages = json.loads(tiled.with_suffix(".stats.json").read_text())["seconds"]  # of the last tiled run
    ratios = [t.seconds / w.seconds for w, t in zip(runs["whole"], runs["tiled"])]
    row = {"views": views, "points": points["whole"], "tiled_points": points["tiled"],
           "tiles": sum(1 for t in tiles["tiles"] if t["points"]),
           "whole_s": statistics.median(r.seconds for r in runs["whole"]),
           "tiled_s": statistics.median(r.seconds for r in runs["tiled"]),
           "ratio": statistics.median(ratios), "stages": stages,
           "whole_gb": max(r.peak_gb for r in runs["whole"]), "tiled_gb": max(r.peak_gb for r in runs["tiled"])}
    print(f"  points: whole {row['points']:,}, tiled {row['tiled_points']:,} in {row['tiles']} tiles; "
          f"median time ratio tiled / whole {row['ratio']:.2f}; peak RSS whole {row['whole_gb']:.2f} GB, "
          f"tiled {row['tiled_gb']:.2f} GB", flush=True)
    print("  last tiled run by stage: " + ", ".join(f"{k} {v:.1f} s" for k, v in stages.items()), flush=True)
    shutil.rmtree(workspace)
    return row


def plot(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (memory, seconds) = plt.subplots(1, 2, figsize=(10, 4))
    views = [r["views"] for r in rows]
    memory.plot(views, [r["whole_gb"] for r in rows], "o-", label="whole cloud in one process")
    memory.plot(views, [r["tiled_gb"] for r in rows], "s-", label="--tile-points")
    memory.set(xlabel="views", ylabel="peak resident memory (GB)", title="etmvs fuse: memory")
    seconds.plot(views, [r["whole_s"] for r in rows], "o-", label="whole cloud in one process")
    seconds.plot(views, [r["tiled_s"] for r in rows], "s-", label="--tile-points")
    seconds.set(xlabel="views", ylabel="seconds (median)", title="etmvs fuse: time")
    for axes in (memory, seconds):
        axes.grid(alpha=0.3)
        axes.legend()
    figure.tight_layout()
    figure.savefig(out, dpi=110)
    print(f"plot: {out}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="250,500,1000,2000", help="comma-separated view counts")
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--tile-points", type=int, default=2_000_000)
    parser.add_argument("--tiled-args", default="", help='more options of the tiled run, e.g. "--cluster ray"')
    parser.add_argument("--repeats", type=int, default=2, help="runs of each side (alternating)")
    parser.add_argument("--plot", type=Path, help="write the memory and time curves here (PNG)")
    parser.add_argument("--json", type=Path, help="write the rows here")
    args = parser.parse_args()
    print(f"machine: {machine_line()}")
    print(f"aerial survey at {args.width} x {args.height}, {SOURCES} sources a view; etmvs fuse defaults, "
          f"tiled with --tile-points {args.tile_points:,} {args.tiled_args}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_tiles_") as tmp:
        for views in (int(v) for v in args.sizes.split(",")):
            rows.append(measure(views, args, Path(tmp)))
    print("\n| views | points | tiles | whole: s | tiled: s | tiled / whole | whole: peak GB | tiled: peak GB |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['views']} | {r['points']:,} | {r['tiles']} | {r['whole_s']:.1f} | {r['tiled_s']:.1f} | "
              f"{r['ratio']:.2f} | {r['whole_gb']:.2f} | {r['tiled_gb']:.2f} |")
    if args.plot:
        plot(rows, args.plot)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
