"""Benchmark: vectorised epipolar pair search against a per-line loop of the same rule.

Usage: ``OMP_NUM_THREADS=1 python benchmarks/bench_epipolar.py [--repeats N]``.

Workloads are the real Middlebury dino view pairs: the reference fixture's pairs at 48 x 64,
56 x 72 and 108 x 144, and the pairs of the scene's ``pair.txt`` (4 sources per view) at 108 x 144
(1152 x 864 / 8) and 104 x 144, the 1/8 grid of a 1152 x 832 network input (the DTU preset's
1152 x 864 limit, rounded down to a multiple of 64). Each workload's labels are first asserted
identical to the baseline's.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from etmvs_cli import search_epipolar_pairs
from etmvs_cli.geometry.epipolar import relative_pose
from etmvs_cli.io.mvsnet import read_cam, read_pair

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "fixtures"


def baseline_search(rot, trans, height, width):
    """BASELINE: the rule as a straightforward loop over every distinct (k, b), one mask per line."""
    rot = np.asarray(rot, dtype=np.float64)
    t = np.asarray(trans, dtype=np.float64)
    ys, xs = np.meshgrid(
        np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij"
    )
    grid = np.stack([xs.ravel(), ys.ravel(), np.ones(height * width)])
    a = (rot @ grid).reshape(3, height, width)
    k = (a[1] * t[2] - a[2] * t[1]) / (a[0] * t[2] - a[2] * t[0] + 1e-10)
    b = t[1] / (t[2] + 1e-10) - k * (t[0] / (t[2] + 1e-10))
    steep = np.abs(k).max() >= 5
    if steep:
        k = 1 / (k + 1e-10)
        b = t[0] / (t[2] + 1e-10) - k * (t[1] / (t[2] + 1e-10))
    k = 0.1 * np.floor(10 * k)
    b = 10 * np.floor(0.1 * b)
    ref = np.zeros((height, width), np.int32)
    src = np.zeros((height, width), np.int32)
    distinct_k, distinct_b = np.unique(k), np.unique(b)
    if len(distinct_k) > 500 or len(distinct_b) > 500:
        return ref, src
    free, tested = (ys, xs) if steep else (xs, ys)
    label = 1
    for kk in distinct_k:
        for bb in distinct_b:
            on_line = (k == kk) & (b == bb)
            if not on_line.any():
                continue
            ref[on_line] = label
            src[np.abs(tested - (kk * free + bb)) < 1] = label
            label += 1
    return ref, src


def fixture_workloads():
    cases = np.load(FIXTURES / "epipolar_dino.npz")
    groups: dict[tuple[int, int], list] = {}
    for i in range(144):  # the real view pairs
        height, width = (int(v) for v in cases[f"c{i}_hw"])
        groups.setdefault((height, width), []).append((cases[f"c{i}_rot"], cases[f"c{i}_trans"]))
    return {f"fixture pairs {h}x{w}": ((h, w), poses) for (h, w), poses in sorted(groups.items())}


def scene_workload(width=1152, height=832, sources_per_view=4):
    scene = FIXTURES / "scene_dino"
    cams = {}
    poses = []
    for entry in read_pair(scene / "pair.txt"):
        for view in [entry.ref, *entry.sources[:sources_per_view]]:
            if view not in cams:
                cam = read_cam(scene / "cams" / f"{view:08d}_cam.txt")
                intrinsic = cam.intrinsic.copy()
                intrinsic[0, :] *= width / 640
                intrinsic[1, :] *= height / 480
                intrinsic[:2, :] = intrinsic[:2, :] / 8
                camera = np.zeros((2, 4, 4), np.float32)
                camera[0], camera[1, :3, :3] = cam.extrinsic, intrinsic
                cams[view] = camera
        poses += [relative_pose(cams[entry.ref], cams[src]) for src in entry.sources[:sources_per_view]]
    return {f"scene pairs {height // 8}x{width // 8}": ((height // 8, width // 8), poses)}


def time_per_pair(function, shape, poses, repeats):
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for rot, trans in poses:
            function(rot, trans, *shape)
        best = min(best, time.perf_counter() - start)
    return 1000 * best / len(poses)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--repeats", type=int, default=3, help="timing repeats per workload (the best is kept)"
    )
    args = parser.parse_args()
    workloads = {**fixture_workloads(), **scene_workload(height=864)}
    workloads.update(scene_workload(height=832))
    header = f"{'workload':<26}{'pairs':>6}{'lines/pair':>12}{'baseline ms':>13}{'ours ms':>10}"
    print(f"{header}{'ratio':>8}")
    for name, (shape, poses) in workloads.items():
        lines = []
        for rot, trans in poses:
            expected = baseline_search(rot, trans, *shape)
            got = search_epipolar_pairs(rot, trans, *shape)
            assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1]), name
            lines.append(int(expected[0].max()))
        baseline_ms = time_per_pair(baseline_search, shape, poses, args.repeats)
        ours_ms = time_per_pair(search_epipolar_pairs, shape, poses, args.repeats)
        print(
            f"{name:<26}{len(poses):>6}{np.mean(lines):>12.1f}{baseline_ms:>13.2f}{ours_ms:>10.2f}"
            f"{baseline_ms / ours_ms:>7.1f}x"
        )


if __name__ == "__main__":
    main()
