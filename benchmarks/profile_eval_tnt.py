"""Profile: where ``etmvs eval-tnt`` spends wall and CPU time, stage by stage, on a generated pair.

Usage: ``python benchmarks/profile_eval_tnt.py [--points N] [--side M] [--workers W] [--icp-iterations K]``
(default 1 M points in each cloud; the scene of benchmarks/bench_eval_tnt.py, generated in a
child process, so that the peak memory printed is the evaluation's). ``--icp-iterations``
stops every ICP pass after K iterations: the same clouds and steps in a fraction of the time,
to measure the memory of a large pair (its times and P/R/F are then not the full run's).

Runs ``evaluate_tnt`` once with timers around its parts (crops, open3d's voxel downsampling,
transforms, KD-tree builds and queries, the spatial sort, the Umeyama fits) and prints, per
stage, each part's calls, wall seconds, CPU seconds (of all threads) and the cores it kept busy
(CPU / wall; a part's CPU time includes what its worker threads did, and a part nested in
another, as the queries' own spatial sort in the distances, is counted in both). ``other``
is what a stage's parts leave: Python, the fitness and RMSE of the ICP iterations, the
scatter of the queries' results. Not a comparison: see bench_eval_tnt.py for that.

Then the first query set of the first ICP pass again, in spatial order, cut in halves and in 32
chunks, each chunk's CPU seconds on one thread: scipy's own ``workers=2`` gives each thread one
half, so that the larger half bounds the wall time.
"""

from __future__ import annotations

import argparse
import collections
import functools
import resource
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import bench_eval_tnt
import numpy as np

from etmvs_cli.evaluation import neighbours, tnt

PARTS = ("_crop", "voxel_downsample", "uniform_downsample", "transform_points", "trajectory_alignment", "build_tree",
         "nearest_neighbours", "nearest_distances", "spatial_order", "umeyama")
NAMES = {"_crop": "crop", "nearest_neighbours": "KD-tree queries", "nearest_distances": "KD-tree queries",
         "spatial_order": "spatial sort", "umeyama": "Umeyama fit", "build_tree": "KD-tree build"}


class Timers:
    """Wall and CPU seconds per (stage, part); the stage is the one ``evaluate_tnt`` last announced.
    Only calls from the main thread are timed (the scan's crop, read beside the reconstruction on
    another thread, counts in its stage's ``other``)."""

    def __init__(self) -> None:
        self.parts: dict[tuple[str, str], list[float]] = collections.defaultdict(lambda: [0, 0.0, 0.0])
        self.outer: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0])
        self.stages: dict[str, list[float]] = {}
        self.stage, self.since, self.depth = "setup", (time.perf_counter(), time.process_time()), 0
        self.first_queries: tuple | None = None

    def on_stage(self, name: str) -> None:
        now = (time.perf_counter(), time.process_time())
        totals = self.stages.setdefault(self.stage, [0.0, 0.0])
        totals[0] += now[0] - self.since[0]
        totals[1] += now[1] - self.since[1]
        self.stage, self.since = name, now

    def wrap(self, part: str, function):
        @functools.wraps(function)
        def timed(*args, **kwargs):
            if threading.current_thread() is not threading.main_thread():
                return function(*args, **kwargs)
            if function.__name__ == "nearest_neighbours" and self.stage.startswith("ICP pass 1"):
                self.first_queries = self.first_queries or (args, kwargs)
            wall, cpu = time.perf_counter(), time.process_time()
            self.depth += 1
            try:
                return function(*args, **kwargs)
            finally:
                self.depth -= 1
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                record = self.parts[(self.stage, part)]
                record[0] += 1
                record[1] += wall
                record[2] += cpu
                if self.depth == 0:
                    self.outer[self.stage][0] += wall
                    self.outer[self.stage][1] += cpu
        return timed


def instrument(timers: Timers) -> None:
    for name in PARTS:
        wrapped = timers.wrap(NAMES.get(name, name), getattr(neighbours if name == "spatial_order" else tnt, name))
        setattr(tnt, name, wrapped)
        if name == "spatial_order":
            neighbours.spatial_order = wrapped


def _line(name: str, wall: float, cpu: float, calls: int | None = None) -> str:
    return (f"{name:30s} {wall:8.2f} s wall {cpu:8.2f} s CPU  {cpu / max(wall, 1e-9):4.2f} cores"
            + (f"  {calls:4d} calls" if calls is not None else ""))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000, help="points in each cloud")
    parser.add_argument("--side", type=float, default=0.5, help="edge of the scene's floor and walls (metres)")
    parser.add_argument("--workers", type=int, default=-1, help="threads (-1: all cores)")
    parser.add_argument("--icp-iterations", type=int, default=None,
                        help="stop every ICP pass after this many iterations (for the memory of a large pair)")
    args = parser.parse_args()
    if args.icp_iterations is not None:
        tnt.icp_pass = functools.partial(tnt.icp_pass, max_iterations=args.icp_iterations)
    with tempfile.TemporaryDirectory(prefix="profile_tnt_") as tmp:
        scene_dir, cloud, log = bench_eval_tnt.generate_scene(Path(tmp), args.points, args.side)
        timers = Timers()
        instrument(timers)
        wall, cpu = time.perf_counter(), time.process_time()
        result = tnt.evaluate_tnt(cloud, scene_dir, log, tnt.TNTEvalOptions(workers=args.workers),
                                  on_stage=timers.on_stage)
        timers.on_stage("end")
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(f"{args.points:,} points per cloud: {wall:.2f} s wall, {cpu:.2f} s CPU ({cpu / wall:.2f} cores), peak "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; P {result.precision:.6f} "
          f"R {result.recall:.6f} F {result.fscore:.6f}; ICP iterations "
          f"{', '.join(str(r['iterations']) for r in result.registration)}")
    for stage, (stage_wall, stage_cpu) in timers.stages.items():
        if stage_wall < 0.005:
            continue
        print(_line(stage, stage_wall, stage_cpu))
        parts = sorted(((part, r) for (s, part), r in timers.parts.items() if s == stage), key=lambda x: -x[1][1])
        for part, (calls, part_wall, part_cpu) in parts:
            print("  " + _line(part[:28], part_wall, part_cpu, int(calls)))
        outer_wall, outer_cpu = timers.outer[stage]
        if parts:
            print("  " + _line("other"[:28], stage_wall - outer_wall, stage_cpu - outer_cpu))
    if timers.first_queries:
        print_query_balance(*timers.first_queries)


def print_query_balance(args: tuple, kwargs: dict) -> None:
    """The CPU seconds of the halves and of 32 chunks of one query set, in spatial order."""
    queries, tree, max_distance = args[:3]
    order = kwargs.get("order")
    if order is None:
        order = neighbours.spatial_order(queries, kwargs.get("order_cell", max_distance / 8))
    ordered = queries[order]
    for parts in (2, 32):
        costs = []
        for chunk in np.array_split(ordered, parts):
            started = time.thread_time()
            tree.query(chunk, k=1, distance_upper_bound=max_distance, workers=1)
            costs.append(time.thread_time() - started)
        print(f"first query set of ICP pass 1 ({len(queries):,} queries) in {parts} chunks: CPU s "
              + " ".join(f"{c:.3f}" for c in costs)
              + (f"; two threads with one half each keep {sum(costs) / max(costs):.2f} cores busy" if parts == 2 else ""))


if __name__ == "__main__":
    main()
