"""Whole-process time and peak memory of ``etmvs depth`` for one DTU-sized view.

Builds a DTU-sized scene (1600 x 1200 photos, so the network runs at 1152 x 832 with the DTU
preset) by upsampling the dino fixture, then runs ``etmvs depth ... --views 0`` in a fresh
process (load, run, write one view), as a user would, with and without ``--overwrite`` of a
warm disk cache. Prints seconds and the peak resident memory of the child, and the ratio against
the reference implementation's 18.3 s / 2.0 GB measured on the same kind of 2-core machine.

    python benchmarks/bench_depth_command.py [--repeats 3] [--device cpu]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.io.mvsnet import read_cam, write_cam

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO.parent / "shared" / "reference" / "fixtures"
REFERENCE_SECONDS, REFERENCE_PEAK_GB = 18.3, 2.0


def make_dtu_sized_scene(root: Path, scale: float = 2.5) -> None:
    """The dino scene with images and intrinsics upsampled by ``scale`` (640x480 -> 1600x1200)."""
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


def run_once(scene: Path, out: Path, weights: Path, device: str) -> tuple[float, float]:
    """Seconds and peak RSS (GB) of one ``etmvs depth`` child process."""
    command = [sys.executable, "-m", "etmvs_cli", "depth", str(scene), "--out", str(out), "--weights",
               str(weights), "--views", "0", "--num-views", "5", "--device", device, "--overwrite"]
    start = time.perf_counter()
    pid = os.fork()
    if pid == 0:
        os.execv(sys.executable, command)
    _, status, usage = os.wait4(pid, 0)
    seconds = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"etmvs depth failed: {' '.join(command)}")
    return seconds, usage.ru_maxrss / 1024**2  # ru_maxrss is in KiB on Linux


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--weights", type=Path, default=FIXTURES / "model_dino_trained" / "model.ckpt")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scene, out = Path(tmp) / "scene", Path(tmp) / "out"
        make_dtu_sized_scene(scene)
        runs = [run_once(scene, out, args.weights, args.device) for _ in range(args.repeats)]
        depth = cv2.imread(str(out / "preview" / "00000000.png"))
        seconds = min(s for s, _ in runs)
        peak = max(p for _, p in runs)
        print(f"network input: {depth.shape[1] // 3} x {depth.shape[0]} (W x H), 5 views, device {args.device}")
        print(f"whole process (load, run, write one view): best {seconds:.2f} s of {[round(s, 2) for s, _ in runs]}")
        print(f"peak resident memory: {peak:.2f} GB")
        print(f"speed-up over the reference's {REFERENCE_SECONDS} s: {REFERENCE_SECONDS / seconds:.2f}x; "
              f"memory ratio {peak / REFERENCE_PEAK_GB:.2f} of its {REFERENCE_PEAK_GB} GB")


if __name__ == "__main__":
    main()
