"""``etmvs depth`` against the authors' implementation: one view, whole process, side by side.

The dino scene upsampled 2x (1280 x 960 photos; the network runs at 1152 x 832 under the
default 1152 x 864 limit, 5 views, 192 planes), CPU. Each run is a fresh process that loads,
estimates and writes one view, as a user would run it: ``etmvs depth SCENE --out OUT --views 0
--backend B`` for every backend of ``--backends`` against ``../shared/baseline/depth_once.py`` on
the same scene and checkpoint, alternating ``--repeats`` times. Before those, the forward pass
alone of each backend, alternating in this process (the ONNX graphs are exported first, into a
temporary cache, outside every timing). Printed: every time, the median of the per-pair ratios,
CPU seconds, the peak resident memory, and how many depth pixels agree with the authors'
(relative difference < 1e-4).

    python benchmarks/bench_depth_command.py [--repeats 3] [--device cpu] [--backends torch,onnxruntime,openvino]
    python benchmarks/bench_depth_command.py --scale 1 --max-height 480 --backends ...   (640 x 448)

Exits 0 with a reason when ``../shared/baseline`` is absent.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from side_by_side import BASELINE, FIXTURES, baseline_missing_reason, machine_line, run_child

from etmvs_cli.io.mvsnet import read_cam, read_pfm, write_cam


def make_upsampled_scene(root: Path, scale: float = 2.0) -> None:
    """The dino scene with images and intrinsics upsampled by ``scale`` (640 x 480 -> 1280 x 960)."""
    source = FIXTURES / "scene_dino"
    (root / "images").mkdir(parents=True)
    (root / "cams").mkdir()
    shutil.copyfile(source / "pair.txt", root / "pair.txt")
    for image_path in sorted((source / "images").glob("*.jpg")):
        image = cv2.imread(str(image_path))
        big = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(root / "images" / image_path.name), big)
    for cam_path in sorted((source / "cams").glob("*_cam.txt")):
        cam = read_cam(cam_path, dtype=np.float64)
        cam.intrinsic[:2] *= scale
        write_cam(root / "cams" / cam_path.name, cam)


def forward_seconds(scene: Path, weights: Path, backends: list[str], args, repeats: int) -> dict[str, list[float]]:
    """Seconds of the network alone (inputs made, outputs in numpy) per backend, in this process,
    the backends alternating ``repeats`` times after one warm-up each."""
    import time

    from etmvs_cli.depth import DepthOptions, load_model, predict, resolve_graph
    from etmvs_cli.device import resolve_device
    from etmvs_cli.geometry.cameras import ETMVSNET_LAYOUT
    from etmvs_cli.scene import Scene
    from etmvs_cli.weights.record import Hypotheses

    device = resolve_device(args.device)
    views = Scene(scene).load_views(0, args.num_views, args.max_width, args.max_height, 192, 1.06, ETMVSNET_LAYOUT)
    models = {}
    for backend in backends:
        options = resolve_graph(DepthOptions(weights=weights, backend=backend, device=args.device), weights,
                                "etmvsnet", Hypotheses())
        models[backend] = load_model(options, device)
        predict(models[backend], views, device)
    times = {backend: [] for backend in backends}
    for index in range(repeats):
        for backend in backends:
            start = time.perf_counter()
            predict(models[backend], views, device)
            times[backend].append(time.perf_counter() - start)
            print(f"  forward pass {index + 1}: {backend:12s} {times[backend][-1]:6.2f} s", flush=True)
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs of each side (alternating)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--num-views", type=int, default=5)
    parser.add_argument("--max-width", type=int, default=1152)
    parser.add_argument("--max-height", type=int, default=864)
    parser.add_argument("--scale", type=float, default=2.0,
                        help="upsampling of the dino's 640 x 480 photos (1: as they are; 640 x 448 under --max-height 480)")
    parser.add_argument("--backends", default="torch",
                        help="comma-separated backends of ours, each beside the authors' (torch,onnxruntime,openvino)")
    parser.add_argument("--weights", type=Path, default=FIXTURES / "model_dino_trained" / "model.ckpt",
                        help="a checkpoint in the authors' format (both sides load it)")
    args = parser.parse_args()
    reason = baseline_missing_reason()
    if reason is not None:
        print(f"skipped: {reason}")
        return 0
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    with tempfile.TemporaryDirectory(prefix="bench_depth_") as tmp:
        root = Path(tmp)
        scene, theirs_pfm = root / "scenes" / "dino", root / "theirs.pfm"
        make_upsampled_scene(scene, args.scale)
        # the graphs are exported here by the forward-pass runs, before any whole-process timing;
        # the children inherit it
        os.environ["ETMVS_CACHE"] = str(root / "cache")

        def ours(backend: str) -> list[str]:
            return [sys.executable, "-m", "etmvs_cli", "depth", str(scene), "--out", str(root / backend),
                    "--weights", str(args.weights), "--views", "0", "--num-views", str(args.num_views),
                    "--max-width", str(args.max_width), "--max-height", str(args.max_height),
                    "--device", args.device, "--backend", backend, "--overwrite"]

        theirs = [sys.executable, str(BASELINE / "depth_once.py"), str(scene.parent), scene.name, "0",
                  str(args.num_views), str(args.max_height), str(args.max_width), str(args.weights), str(theirs_pfm)]
        print(f"machine: {machine_line()}")
        print(f"scene: dino upsampled {args.scale:g}x, limit {args.max_width} x {args.max_height}, "
              f"{args.num_views} views, view 0, device {args.device}")
        forward = forward_seconds(scene, args.weights, backends, args, args.repeats)
        runs = {backend: [] for backend in ["authors", *backends]}
        for index in range(args.repeats):
            for backend in ["authors", *backends]:
                command = theirs if backend == "authors" else ours(backend)
                run = run_child(command)
                runs[backend].append(run)
                print(f"  whole process {index + 1}: {backend:12s} {run.seconds:7.2f} s  (CPU {run.cpu_seconds:6.2f} s)"
                      f"  peak {run.peak_gb:5.2f} GB", flush=True)
        theirs_depth = read_pfm(theirs_pfm)
        height, width = theirs_depth.shape
        print(f"\none view at {width} x {height} (network input), {args.num_views} views:")
        print("| | whole process, s (median) | authors / ours, median per-pair | CPU s | peak RSS GB "
              "| forward pass, s (median) | depth within 1e-4 of the authors' |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for backend, backend_runs in runs.items():
            median = statistics.median(r.seconds for r in backend_runs)
            cpu = statistics.median(r.cpu_seconds for r in backend_runs)
            peak = max(r.peak_gb for r in backend_runs)
            if backend == "authors":
                print(f"| authors | {median:.2f} | 1.00x | {cpu:.2f} | {peak:.2f} | | |")
                continue
            ratio = statistics.median(t.seconds / o.seconds for o, t in zip(backend_runs, runs["authors"]))
            depth = read_pfm(root / backend / "depth_est" / "00000000.pfm")
            agree = (np.abs(depth - theirs_depth) <= 1e-4 * np.abs(theirs_depth)).mean() * 100 \
                if depth.shape == theirs_depth.shape else float("nan")
            print(f"| {backend} | {median:.2f} | {ratio:.2f}x | {cpu:.2f} | {peak:.2f} "
                  f"| {statistics.median(forward[backend]):.2f} | {agree:.3f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
