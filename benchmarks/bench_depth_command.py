"""``etmvs depth`` against the authors' implementation: one view, whole process, side by side.

The dino scene upsampled 2x (1280 x 960 photos; the network runs at 1152 x 832 under the
default 1152 x 864 limit, 5 views, 192 planes), CPU. Each run is a fresh process that loads,
estimates and writes one view, as a user would run it: ``etmvs depth SCENE --out OUT --views 0``
against ``../shared/baseline/depth_once.py`` on the same scene and checkpoint. The two alternate
``--repeats`` times each; printed: every time, the median of the per-pair ratios, the peak
resident memory of both, and how many depth pixels agree (relative difference < 1e-4).

    python benchmarks/bench_depth_command.py [--repeats 3] [--device cpu]

Exits 0 with a reason when ``../shared/baseline`` is absent.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from side_by_side import BASELINE, FIXTURES, alternate, baseline_missing_reason, machine_line, summarise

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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs of each side (alternating)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--num-views", type=int, default=5)
    parser.add_argument("--max-width", type=int, default=1152)
    parser.add_argument("--max-height", type=int, default=864)
    parser.add_argument("--weights", type=Path, default=FIXTURES / "model_dino_trained" / "model.ckpt",
                        help="a checkpoint in the authors' format (both sides load it)")
    args = parser.parse_args()
    reason = baseline_missing_reason()
    if reason is not None:
        print(f"skipped: {reason}")
        return 0
    with tempfile.TemporaryDirectory(prefix="bench_depth_") as tmp:
        root = Path(tmp)
        scene, out, theirs_pfm = root / "scenes" / "dino2x", root / "out", root / "theirs.pfm"
        make_upsampled_scene(scene)
        ours = [sys.executable, "-m", "etmvs_cli", "depth", str(scene), "--out", str(out), "--weights",
                str(args.weights), "--views", "0", "--num-views", str(args.num_views), "--max-width",
                str(args.max_width), "--max-height", str(args.max_height), "--device", args.device, "--overwrite"]
        theirs = [sys.executable, str(BASELINE / "depth_once.py"), str(scene.parent), scene.name, "0",
                  str(args.num_views), str(args.max_height), str(args.max_width), str(args.weights), str(theirs_pfm)]
        print(f"machine: {machine_line()}")
        print(f"scene: dino upsampled to 1280 x 960, limit {args.max_width} x {args.max_height}, "
              f"{args.num_views} views, view 0, device {args.device}")
        ours_runs, theirs_runs = alternate(ours, theirs, args.repeats, "depth")
        ours_depth = read_pfm(out / "depth_est" / "00000000.pfm")
        theirs_depth = read_pfm(theirs_pfm)
        height, width = ours_depth.shape
        summarise(ours_runs, theirs_runs, f"etmvs depth, one view at {width} x {height} (network input), whole process")
        if ours_depth.shape == theirs_depth.shape:
            agree = np.abs(ours_depth - theirs_depth) <= 1e-4 * np.abs(theirs_depth)
            print(f"  depth within 1e-4 relative of the authors': {agree.mean() * 100:.3f} % of pixels")
        else:
            print(f"  depth maps differ in size: {ours_depth.shape} vs {theirs_depth.shape}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
