"""Per-view overhead of the Ray cluster path against one process, at 640 x 480.

Depth: the same views of the dino scene (640 x 480 photos; network input 640 x 448, 5 views per
estimate, the bundled weights) run by ``run_depth`` in a fresh process (as an ``etmvs depth``
command runs) and by one fresh Ray worker with as many PyTorch threads, alternately,
``--repeats`` times each. A view's time is taken between
consecutive results ((t_last - t_first) / (N - 1)), so each side's fixed start-up (loading the
network; starting a worker process) is measured on its own. The ratio is the median of the
per-pair ratios.

Fusion: the same for the fixture workspace's 16 views upsampled to 640 x 480 (10 sources each),
one view at a time on both sides.

Dispatch: what the cluster path adds per item, from a job that does nothing (as a depth view
returns, only its id) and from one that returns a fusion view's points (110,000 points, 15 bytes
each), pushed through two workers: the per-view overhead without the noise of the views' own
time, and the most views per second one driver can hand out, however many workers it has.

From these it prints the scaling they imply for N workers, and the bytes read and written per
view (to size the shared storage).

    python benchmarks/bench_cluster.py                  # 3 repeats of 4 views each
    python benchmarks/bench_cluster.py --repeats 5 --views 6 --threads 2 --device cpu

Needs Ray (pip install "etmvs[cluster]") and ../shared/reference/fixtures beside the checkout.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO.parent / "shared" / "reference" / "fixtures"


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs of each side (alternating)")
    parser.add_argument("--views", type=int, default=4, help="depth views per run (at least 2)")
    parser.add_argument("--threads", type=int, default=2, help="PyTorch threads of each side")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (then the worker takes one GPU)")
    parser.add_argument("--dispatch-items", type=int, default=400)
    parser.add_argument("--skip-depth", action="store_true")
    parser.add_argument("--skip-fusion", action="store_true")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)  # the one-process side
    return parser.parse_args()


def _nothing() -> None:
    return None


def _same(state: None, item: int) -> int:
    return item


def _points(state: None, item: int):
    import numpy as np

    return np.full((FUSION_POINTS, 3), item, np.float32), np.full((FUSION_POINTS, 3), item % 256, np.uint8)


#: about the points one 640 x 480 view gives in fusion (a third of its pixels)
FUSION_POINTS = 110_000


def time_depth(scene: Path, out: Path, views: list[int], device: str, cluster) -> tuple[float, float]:
    """``(seconds to the first view, seconds per later view)`` of one ``run_depth`` call."""
    from etmvs_cli.depth import DepthOptions, run_depth

    stamps = []
    options = DepthOptions(views=views, max_width=640, max_height=480, num_views=5, device=device,
                           overwrite=True, cluster=cluster)
    started = time.perf_counter()
    run_depth(scene, out, options, on_view=lambda view, skipped: stamps.append(time.perf_counter()))
    return stamps[0] - started, (stamps[-1] - stamps[0]) / (len(stamps) - 1)


def time_fusion(workspace: Path, device: str, cluster) -> tuple[float, float]:
    """``(seconds to the first view, seconds per later view)`` of one ``fuse_cloud`` call."""
    from etmvs_cli.fusion import FusionOptions
    from etmvs_cli.fusion.fuse import fuse_cloud

    stamps = []
    options = FusionOptions(device=device, workers=1, normals="none", cluster=cluster)
    started = time.perf_counter()
    fuse_cloud(workspace, options, progress=lambda done, total, stats: stamps.append(time.perf_counter()))
    return stamps[0] - started, (stamps[-1] - stamps[0]) / (len(stamps) - 1)


def upsampled_workspace(source: Path, root: Path, scale: int = 2) -> Path:
    """The fusion fixture (320 x 240) with depth, confidence, images and intrinsics scaled up."""
    import cv2
    import numpy as np

    from etmvs_cli.io.mvsnet import read_cam, read_pfm, write_cam, write_pfm

    for name in ("depth_est", "confidence", "cams", "images"):
        (root / name).mkdir(parents=True)
    shutil.copyfile(source / "pair.txt", root / "pair.txt")
    size = lambda a: (a.shape[1] * scale, a.shape[0] * scale)  # noqa: E731
    for path in sorted((source / "depth_est").glob("*.pfm")):
        depth = read_pfm(path)
        write_pfm(root / "depth_est" / path.name, cv2.resize(depth, size(depth), interpolation=cv2.INTER_LINEAR))
        confidence = read_pfm(source / "confidence" / path.name)
        write_pfm(root / "confidence" / path.name,
                  cv2.resize(confidence, size(confidence), interpolation=cv2.INTER_LINEAR).astype(np.float32))
    for path in sorted((source / "images").iterdir()):
        image = cv2.imread(str(path))
        cv2.imwrite(str(root / "images" / path.name), cv2.resize(image, size(image), interpolation=cv2.INTER_CUBIC))
    for path in sorted((source / "cams").glob("*_cam.txt")):
        cam = read_cam(path, dtype=np.float64)
        cam.intrinsic[:2] *= scale
        write_cam(root / "cams" / path.name, cam)
    return root


def in_fresh_process(args: argparse.Namespace, kind: str, path: Path, views: list[int]) -> tuple[float, float]:
    """``time_depth`` or ``time_fusion`` in this process only, in a new Python process."""
    command = [sys.executable, __file__, "--threads", str(args.threads), "--device", args.device,
               "--child", kind, str(path), ",".join(map(str, views))]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"the one-process run failed: {done.stderr[-2000:]}")
    first, per_view = done.stdout.split()[-2:]
    return float(first), float(per_view)


def child(args: argparse.Namespace) -> None:
    """The one-process side: the command-line start-up (heap, threads), one run, two numbers."""
    import torch

    from etmvs_cli.heap import reuse_freed_memory
    from etmvs_cli.run import ClusterOptions

    reuse_freed_memory()
    torch.set_num_threads(args.threads)
    kind, path, views = args.child
    with tempfile.TemporaryDirectory() as tmp:
        if kind == "depth":
            timed = time_depth(Path(path), Path(tmp), [int(v) for v in views.split(",")], args.device,
                               ClusterOptions())
        else:
            timed = time_fusion(Path(path), args.device, ClusterOptions())
    print(*timed)


def alternate(name: str, repeats: int, one_process, on_cluster) -> dict:
    """Both sides ``repeats`` times, alternating; prints every run; returns the medians."""
    pairs = []
    for repeat in range(repeats):
        first_local, per_local = one_process()
        first_ray, per_ray = on_cluster()
        pairs.append((first_local, per_local, first_ray, per_ray))
        print(f"  {name} run {repeat + 1}: one process {per_local:.3f} s/view (first view after "
              f"{first_local:.2f} s) | Ray worker {per_ray:.3f} s/view (first after {first_ray:.2f} s) | "
              f"ratio {per_ray / per_local:.3f}", flush=True)
    ratios = [p[3] / p[1] for p in pairs]
    summary = {"per_view": statistics.median(p[1] for p in pairs), "ratio": statistics.median(ratios),
               "start_extra": statistics.median(p[2] - p[0] for p in pairs)}
    print(f"  {name}: median ratio {summary['ratio']:.3f} (per-view overhead "
          f"{(summary['ratio'] - 1) * 100:+.1f} % of {summary['per_view']:.3f} s), start-up "
          f"{summary['start_extra']:+.2f} s once per worker, ratios {[round(r, 3) for r in ratios]}")
    return summary


def dispatch_seconds(work, items: int) -> float:
    """Seconds per item of ``work`` through two Ray workers, their start-up left out."""
    from etmvs_cli.run import ClusterOptions, ViewJob, map_views

    job = ViewJob(setup=_nothing, work=work)
    cluster = ClusterOptions(backend="ray", actors=2, cpus_per_actor=1)
    stamps = []
    for _ in map_views(job, range(items), cluster):
        stamps.append(time.perf_counter())
    skip = min(10, items // 4)  # the first results wait for the workers to start
    return (stamps[-1] - stamps[skip]) / (len(stamps) - 1 - skip)


def storage_per_view(out: Path, scene: Path, view: int, num_views: int) -> tuple[int, int]:
    """Bytes one depth view reads (its images and cams) and writes (its five outputs)."""
    from etmvs_cli.depth import output_paths
    from etmvs_cli.io.mvsnet import read_pair

    pairs = {entry.ref: entry for entry in read_pair(scene / "pair.txt")}
    used = [view, *pairs[view].sources[: num_views - 1]]
    read = sum((scene / "images" / f"{v:08d}.jpg").stat().st_size + (scene / "cams" / f"{v:08d}_cam.txt").stat().st_size
               for v in used)
    written = sum(path.stat().st_size for path in output_paths(out, view).values())
    return read, written


def main() -> None:
    args = _parse()
    if args.child:
        return child(args)
    if not FIXTURES.is_dir():
        sys.exit("skipped: ../shared/reference/fixtures is absent (the dino scene comes from there)")
    try:
        from etmvs_cli.run.ray_cluster import import_ray

        ray = import_ray(local=True)
    except Exception as exc:  # ClusterError: not installed
        sys.exit(f"skipped: {exc}")
    import torch

    from etmvs_cli.run import ClusterOptions

    ray.init(num_cpus=max(args.threads, 2), include_dashboard=False, _node_ip_address="127.0.0.1",
             logging_level="WARNING", log_to_driver=False)
    cluster = ClusterOptions(backend="ray", actors=1, cpus_per_actor=args.threads)
    views = list(range(args.views))
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; torch {torch.__version__}, "
          f"ray {ray.__version__}; {args.threads} PyTorch threads per side, device {args.device}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = FIXTURES / "scene_dino"
        depth = None
        if not args.skip_depth:
            print(f"depth: {len(views)} views of {scene.name} at 640 x 480 (network input 640 x 448, 5 views)")
            depth = alternate("depth", args.repeats,
                              lambda: in_fresh_process(args, "depth", scene, views),
                              lambda: time_depth(scene, tmp / "ray", views, args.device, cluster))
            read, written = storage_per_view(tmp / "ray", scene, views[0], 5)
            print(f"depth storage per view: reads {read / 1e6:.2f} MB (5 images and cams), writes "
                  f"{written / 1e6:.2f} MB (depth, confidence, cam, image, preview)")
        if not args.skip_fusion:
            workspace = upsampled_workspace(FIXTURES / "fusion_dino", tmp / "fusion")
            print("fusion: the fixture's 16 views upsampled to 640 x 480, 10 sources each, dynamic check")
            alternate("fusion", args.repeats, lambda: in_fresh_process(args, "fusion", workspace, []),
                      lambda: time_fusion(workspace, args.device, cluster))
    dispatch = dispatch_seconds(_same, args.dispatch_items)
    print(f"dispatch, nothing returned: {dispatch * 1e3:.2f} ms per item ({1 / dispatch:.0f} items/s at most)")
    payload = dispatch_seconds(_points, max(args.dispatch_items // 4, 40))
    print(f"dispatch, a fusion view's points returned: {payload * 1e3:.2f} ms per item "
          f"({1 / payload:.0f} items/s at most)")
    ray.shutdown()
    if depth is None:
        return
    # two workers share the measured time per item: a view on one worker costs at most twice it
    print(f"per-view overhead from dispatch: at most {2 * dispatch / depth['per_view'] * 100:.3f} % of a "
          f"depth view ({2 * dispatch * 1e3:.2f} ms of {depth['per_view']:.2f} s here)")
    per_view = depth["per_view"] + 2 * dispatch
    print(f"implied depth scaling (one worker = {depth['per_view']:.2f} s/view here, driver "
          f"{dispatch * 1e3:.2f} ms per view):")
    for workers in (1, 2, 4, 8, 16, 64, 256, 1024, 4096):
        rate = min(workers / per_view, 1 / dispatch)
        print(f"  {workers:5d} workers: {rate:8.2f} views/s, {rate * depth['per_view'] / workers * 100:5.1f} % "
              f"of {workers} ideal one-process workers; 10,000 views in {10_000 / rate / 3600:6.2f} h")


if __name__ == "__main__":
    main()
