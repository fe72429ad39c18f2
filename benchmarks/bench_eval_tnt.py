"""Benchmark: ``etmvs eval-tnt`` against the Tanks and Temples toolbox, on a T&T-sized pair.

Usage: ``python benchmarks/bench_eval_tnt.py [--points N] [--side M] [--repeats R]``
(default 10 M points in each cloud on a 0.5 m scene; after the tau / 2 = 1.5 mm voxels about
0.3 M points remain on each side).

The scene is tests/tnt_scene.py's box scene (a floor and two walls, Ignatius' tau = 3 mm): the
scan has N points, the reconstruction N fresh samples with tau / 3 noise, a hole, 3 % outliers,
transformed into its own frame with a 60-camera trajectory. Ours (``evaluate_tnt``) and the
toolbox (through benchmarks/tnt_toolbox_shim.py) run alternately, R times each, each in its own
process, so that its peak resident memory is its own; every time, the wall and CPU seconds,
the cores kept busy (CPU / wall), the peak memory and the P/R/F of both, then the medians of
the per-pair time ratios. Skips where ../shared/baseline or matplotlib
(which the toolbox imports) is absent.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TOOLBOX = REPO.parent / "shared" / "baseline" / "tanksandtemples_evaluation"


def make_scene(root: Path, points: int, side: float) -> tuple[Path, Path, Path]:
    sys.path.insert(0, str(REPO / "tests"))
    from tnt_scene import box_scene, ring_poses, similarity, write_reconstruction, write_scene_dir

    scan, recon, crop = box_scene(points, seed=0, side=side)
    poses = ring_poses(60, 2.5 * side, 1.2 * side, (side / 2, side / 2, side / 4))
    scene_dir = write_scene_dir(root, scan, crop, similarity(0.7, [0.1, 0.2, -0.3], [1.0, 2.0, 3.0]), poses)
    cloud, log = write_reconstruction(root / "recon", recon, similarity(2.5, [-0.4, 0.1, 0.9], [-3.0, 0.5, 1.0]), poses)
    return scene_dir, cloud, log


def generate_scene(root: Path, points: int, side: float) -> tuple[Path, Path, Path]:
    """:func:`make_scene` in a child process (so that its memory is not counted in ours):
    ``(scene_dir, cloud, log)``."""
    generate = [sys.executable, "-c", "import sys; sys.path.insert(0, sys.argv[1]); import bench_eval_tnt as b; "
                "from pathlib import Path; b.make_scene(Path(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]))",
                str(Path(__file__).parent), str(root), str(points), str(side)]
    subprocess.run(generate, check=True, env={**os.environ, "PYTHONPATH": str(REPO / "src")})
    return root / "Ignatius", root / "recon" / "recon.ply", root / "recon" / "recon.log"


def run_ours_here(scene_dir: Path, cloud: Path, log: Path) -> None:
    """The child process of one run of ours: evaluate, print one JSON line."""
    from etmvs_cli.evaluation.tnt import evaluate_tnt

    started = time.perf_counter()
    result = evaluate_tnt(cloud, scene_dir, log)
    seconds = time.perf_counter() - started
    print("OURS_RESULT " + json.dumps({
        "precision": result.precision, "recall": result.recall, "fscore": result.fscore,
        "seconds": round(seconds, 3), "stages": result.seconds,
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}), flush=True)


def _child(command: list[str], tag: str) -> dict:
    """Run one child; its result line plus its wall and CPU seconds (user + system, the figure
    that a loaded machine disturbs least)."""
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "MPLBACKEND": "Agg"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if done.returncode != 0:
        raise SystemExit(f"{tag} failed:\n{done.stderr[-3000:]}")
    result = json.loads([s for s in done.stdout.splitlines() if s.startswith(tag)][-1].split(" ", 1)[1])
    result["process_seconds"] = round(wall, 3)
    result["cpu_seconds"] = round(cpu, 3)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=10_000_000, help="points in each cloud")
    parser.add_argument("--side", type=float, default=0.5, help="edge of the scene's floor and walls (metres)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--run-ours", nargs=3, type=Path, metavar=("SCENE_DIR", "CLOUD", "LOG"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.run_ours:
        run_ours_here(*args.run_ours)
        return
    if not (TOOLBOX / "run.py").is_file():
        print(f"skipped: {TOOLBOX} is absent (../shared/baseline ships beside the checkout)")
        return
    try:
        import matplotlib  # noqa: F401  (the toolbox imports it)
    except ImportError:
        print("skipped: the toolbox needs matplotlib (pip install matplotlib)")
        return
    with tempfile.TemporaryDirectory(prefix="bench_tnt_") as tmp:
        root = Path(tmp)
        started = time.perf_counter()
        scene_dir, cloud, log = generate_scene(root, args.points, args.side)
        print(f"scene: {args.points:,} points per cloud, {args.side} m; generated in {time.perf_counter() - started:.0f} s",
              flush=True)
        ours_cmd = [sys.executable, __file__, "--run-ours", str(scene_dir), str(cloud), str(log)]
        theirs_cmd = [sys.executable, str(Path(__file__).parent / "tnt_toolbox_shim.py"), str(TOOLBOX),
                      "--dataset-dir", str(scene_dir), "--traj-path", str(log), "--ply-path", str(cloud),
                      "--out-dir", str(root / "toolbox")]
        wall_ratios, cpu_ratios = [], []
        for repeat in range(1, args.repeats + 1):
            runs = {}
            for name, command, tag in (("ours", ours_cmd, "OURS_RESULT"), ("toolbox", theirs_cmd, "TOOLBOX_RESULT")):
                run = runs[name] = _child(command, tag)
                print(f"[{repeat}] {name:7s}: {run['process_seconds']:7.1f} s wall, {run['cpu_seconds']:7.1f} s CPU "
                      f"({run['cpu_seconds'] / run['process_seconds']:.2f} cores), "
                      f"peak {run['peak_rss_mb']:6.0f} MB; P {run['precision']:.6f} R {run['recall']:.6f} "
                      f"F {run['fscore']:.6f}" + (f"; stages {run['stages']}" if "stages" in run else ""), flush=True)
            wall_ratios.append(runs["toolbox"]["process_seconds"] / runs["ours"]["process_seconds"])
            cpu_ratios.append(runs["toolbox"]["cpu_seconds"] / runs["ours"]["cpu_seconds"])
            print(f"[{repeat}] toolbox / ours: {wall_ratios[-1]:.2f}x wall, {cpu_ratios[-1]:.2f}x CPU; "
                  f"|dP| {abs(runs['ours']['precision'] - runs['toolbox']['precision']):.1e} "
                  f"|dR| {abs(runs['ours']['recall'] - runs['toolbox']['recall']):.1e} "
                  f"|dF| {abs(runs['ours']['fscore'] - runs['toolbox']['fscore']):.1e}", flush=True)
        for name, ratios in (("wall", wall_ratios), ("CPU", cpu_ratios)):
            print(f"median speed-up, {name} time (toolbox / ours, per pair): {statistics.median(ratios):.2f}x over "
                  f"{', '.join(f'{r:.2f}' for r in ratios)}")


if __name__ == "__main__":
    main()
