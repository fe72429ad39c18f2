"""Benchmark: ``evaluate_dtu`` on a DTU-sized synthetic scan, against straightforward ports.

Usage: ``python benchmarks/bench_eval.py [--scale S] [--skip-baselines]`` (about 4 minutes at
scale 1 on two cores, most of it in the baselines).

The scan is generated: a wavy 350 x 350 mm height field (DTU objects are seen from about 600 mm);
the stl cloud is a jittered 0.2 mm grid on it (about 3.06 M points at scale 1); the prediction is
5 M points: samples of the surface with 0.2 mm normal noise, 4 % of them floating up to 25 mm
above it, and a 20 mm hole. The SampleSet files are written to a temporary folder, then:

1. the full evaluation (reading the files, thinning, distances, masks) is timed (wall and CPU
   time: on a shared machine the wall time grows with the load, the CPU time much less), with the
   process's peak memory after it (the files are generated in a child process, so the peak is
   the evaluation's); then three copies of the scan are evaluated in one call, to show that the
   peak does not grow with the number of scans;
2. BASELINE thinning: reducePts_haa.m ported literally (KD-tree range search, then a Python loop
   over the points in random order), on the same points and order; the keep masks must be equal;
3. BASELINE distances: MaxDistCP.m ported literally (for each 60 mm cell, a KD-tree over the
   targets of the grown cell); the distances below 20 mm (those the metric counts) must be equal;
4. BASELINE query order: the same global KD-tree queried in the prediction's order instead of
   spatial order.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.io
from scipy.spatial import cKDTree

from etmvs_cli.evaluation.dtu import evaluate_dtu, grid_distances, in_cell_grid
from etmvs_cli.evaluation.dtu_data import DTUScanFiles, load_ground_truth, read_cloud
from etmvs_cli.evaluation.neighbours import build_tree, nearest_distances
from etmvs_cli.evaluation.thinning import random_order, thin_points
from etmvs_cli.io.ply import write_ply

SCAN = 1
HALF_SIDE = 175.0


def height(xy: np.ndarray) -> np.ndarray:
    return 600.0 + 25.0 * np.sin(xy[:, 0] / 30.0) * np.cos(xy[:, 1] / 24.0) + 0.001 * xy[:, 0] ** 2 / 2


def make_scan(root: Path, scale: float, rng: np.random.Generator) -> tuple[Path, Path]:
    """Write ``root/MVS Data`` (stl, ObsMask, Plane of scan 1) and ``root/pred/mvsnet001_l3.ply``."""
    step = 0.2 / np.sqrt(scale)
    axis = np.arange(-HALF_SIDE, HALF_SIDE, step)
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    xy = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-0.02, 0.02, size=(gx.size, 2)) * step / 0.2
    stl = np.column_stack([xy, height(xy)])
    num_pred = int(5_000_000 * scale)
    xy = rng.uniform(-HALF_SIDE, HALF_SIDE, size=(num_pred, 2))
    xy = xy[np.hypot(xy[:, 0] - 60, xy[:, 1] + 40) > 20]  # a hole in the reconstruction
    z = height(xy) + rng.normal(0, 0.2, len(xy))
    floating = rng.random(len(xy)) < 0.04
    z[floating] += rng.uniform(0, 25, floating.sum())
    pred = np.column_stack([xy, z])
    bb = np.array([[-HALF_SIDE - 5, -HALF_SIDE - 5, 560.0], [HALF_SIDE + 5, HALF_SIDE + 5, 660.0]])
    res = 1.0
    shape = tuple(int(v) for v in np.floor((bb[1] - bb[0]) / res) + 1)
    obs_mask = np.ones(shape, dtype=bool)
    obs_mask[:, :, -15:] = False  # nothing observed above z = 645
    dtu = root / "MVS Data"
    write_ply(dtu / "Points" / "stl" / f"stl{SCAN:03d}_total.ply", stl)
    (dtu / "ObsMask").mkdir()
    scipy.io.savemat(dtu / "ObsMask" / f"ObsMask{SCAN}_10.mat", {"ObsMask": obs_mask, "BB": bb, "Res": res}, do_compression=True)
    scipy.io.savemat(dtu / "ObsMask" / f"Plane{SCAN}.mat", {"P": np.array([[0.0], [0.0], [1.0], [-565.0]])})
    write_ply(root / "pred" / f"mvsnet{SCAN:03d}_l3.ply", pred)
    return dtu, root / "pred"


def baseline_thinning(points: np.ndarray, radius: float, order: np.ndarray, chunk: int = 1_000_000) -> np.ndarray:
    """BASELINE: reducePts_haa.m as written: range search per chunk, then a loop over points."""
    tree = cKDTree(points)
    keep = np.ones(len(points), dtype=bool)
    for start in range(0, len(points), chunk):
        visit = order[start:start + chunk]
        neighbours = tree.query_ball_point(points[visit], radius, workers=-1)
        for index, near in zip(visit, neighbours):
            if keep[index]:
                keep[near] = False
                keep[index] = True
    return keep


def baseline_distances(queries: np.ndarray, targets: np.ndarray, bb: np.ndarray, max_dist: float) -> np.ndarray:
    """BASELINE: MaxDistCP.m as written: one KD-tree per 60 mm cell over its grown box."""
    distances = np.full(len(queries), max_dist)
    cells = np.floor((bb[1] - bb[0]) / max_dist).astype(int)
    for x in range(cells[0] + 1):
        for y in range(cells[1] + 1):
            for z in range(cells[2] + 1):
                low = bb[0] + np.array([x, y, z]) * max_dist
                high = low + max_dist
                inside = np.flatnonzero(np.all((queries >= low) & (queries < high), axis=1))
                if len(inside) == 0:
                    continue
                near = np.all((targets >= low - max_dist) & (targets < high + max_dist), axis=1)
                if near.any():
                    distances[inside], _ = cKDTree(targets[near]).query(queries[inside], workers=-1)
    return distances


def timed(function, *args, **kwargs):
    """(result, wall seconds); the process's CPU seconds (all threads) go to ``timed.cpu``."""
    start, cpu = time.perf_counter(), time.process_time()
    result = function(*args, **kwargs)
    timed.cpu = time.process_time() - cpu
    return result, time.perf_counter() - start


def peak_memory_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="point counts relative to the DTU-sized scan")
    parser.add_argument("--skip-baselines", action="store_true", help="time the evaluation only")
    parser.add_argument("--generate", type=Path, help=argparse.SUPPRESS)  # child process: write the files
    args = parser.parse_args()
    if args.generate is not None:
        make_scan(args.generate, args.scale, np.random.default_rng(0))
        return
    with tempfile.TemporaryDirectory(prefix="bench_eval_") as tmp:
        subprocess.run([sys.executable, __file__, "--generate", tmp, "--scale", str(args.scale)], check=True)
        dtu, pred_dir = Path(tmp) / "MVS Data", Path(tmp) / "pred"
        stages: dict[str, float] = {}
        result, total = timed(evaluate_dtu, pred_dir, dtu, [SCAN],
                              on_progress=lambda scan, stage: stages.setdefault(stage, time.perf_counter()))
        peak_one = peak_memory_gib()
        m = result.scans[0]
        print(f"scan: {m.num_points:,} predicted points ({m.num_thinned:,} after thinning), {m.num_stl:,} stl points")
        print(f"metric: accuracy {m.accuracy:.4f}  completeness {m.completeness:.4f}  overall {m.overall:.4f} mm")
        print(f"evaluate_dtu: {total:.1f} s in all ({timed.cpu:.1f} s of CPU time): reading {stages['thinning'] - stages['loading']:.1f} s, "
              f"thinning {stages['distances'] - stages['thinning']:.1f} s, distances and masks "
              f"{stages['done'] - stages['distances']:.1f} s; peak memory {peak_one:.2f} GiB")
        copies = (4, 9)
        for scan in copies:  # the same scan under other ids, hard-linked
            for name in ("Points/stl/stl{:03d}_total.ply", "ObsMask/ObsMask{}_10.mat", "ObsMask/Plane{}.mat"):
                os.link(dtu / name.format(SCAN), dtu / name.format(scan))
            os.link(pred_dir / f"mvsnet{SCAN:03d}_l3.ply", pred_dir / f"mvsnet{scan:03d}_l3.ply")
        three, total3 = timed(evaluate_dtu, pred_dir, dtu, [SCAN, *copies])
        spread = max(s.overall for s in three.scans) - min(s.overall for s in three.scans)
        print(f"evaluate_dtu of 3 scans: {total3:.1f} s; peak memory {peak_memory_gib():.2f} GiB; overall "
              f"varies by {spread:.1e} mm between the copies (each scan id seeds its own thinning order)")
        if args.skip_baselines:
            return
        pred = read_cloud(pred_dir / f"mvsnet{SCAN:03d}_l3.ply")
        truth = load_ground_truth(DTUScanFiles.locate(dtu, SCAN))
        order = random_order(len(pred), (0, SCAN))
        ours, t_ours = timed(thin_points, pred, 0.2, order)
        naive, t_naive = timed(baseline_thinning, pred, 0.2, order)
        assert np.array_equal(ours, naive), "thinning differs from the literal port"
        print(f"thinning: ours {t_ours:.1f} s, BASELINE literal reducePts_haa {t_naive:.1f} s: "
              f"{t_naive / t_ours:.1f}x, same kept points ({ours.sum():,})")
        thinned = pred[ours]
        bb = truth.bounding_box
        d_ours, t_grid = timed(lambda: (grid_distances(thinned, truth.stl_points, bb, 60.0, 20.0),
                                        grid_distances(truth.stl_points, thinned, bb, 60.0, 20.0)))
        d_cells, t_cells = timed(lambda: (baseline_distances(thinned, truth.stl_points, bb, 60.0),
                                          baseline_distances(truth.stl_points, thinned, bb, 60.0)))
        for ours_d, cells_d in zip(d_ours, d_cells):
            counted = cells_d < 20.0
            assert np.array_equal(ours_d[counted], cells_d[counted]), "distances differ from the literal port"
            assert np.all(np.isinf(ours_d[~counted]))
        print(f"distances (both ways): ours {t_grid:.1f} s, BASELINE literal MaxDistCP {t_cells:.1f} s: "
              f"{t_cells / t_grid:.1f}x, equal below 20 mm (the distances that count)")
        queries = thinned[in_cell_grid(thinned, bb, 60.0)]
        tree = build_tree(truth.stl_points, leafsize=64)
        _, t_sorted = timed(nearest_distances, queries, tree, 20.0)
        _, t_unsorted = timed(tree.query, queries, k=1, distance_upper_bound=20.0, workers=-1)
        print(f"prediction -> stl query: spatial order {t_sorted:.1f} s, BASELINE cloud order {t_unsorted:.1f} s: "
              f"{t_unsorted / t_sorted:.1f}x")

if __name__ == "__main__":
    main()
