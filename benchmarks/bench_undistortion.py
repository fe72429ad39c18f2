"""The views stage's images with pycolmap's undistortion first, against ours in the views stage.

One ``run_sfm`` poses the photos; then, alternating for ``--rounds`` rounds:

- **pycolmap**: ``pycolmap.undistort_images`` writes the undistorted photos, and ``write_scene``
  re-encodes them as the scene's JPEGs (how the views stage got its images before);
- **etmvs**: ``write_scene`` on the photos as mapped, each undistorted through its camera's remap
  table as it is written (:mod:`etmvs_cli.poses.undistortion`);

and prints the seconds of each, the median ratio, and how far the two scenes' images are apart.

    python benchmarks/bench_undistortion.py [--images DIR] [--rounds N] [--threads N]

DIR defaults to ../shared/data/strecha_castle_p19/images beside the checkout.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.poses.colmap import colmap_logging, read_colmap_model
from etmvs_cli.poses.options import SfmOptions
from etmvs_cli.poses.scene_writer import write_scene
from etmvs_cli.poses.sfm import run_sfm

DEFAULT_IMAGES = Path(__file__).resolve().parents[2] / "shared" / "data" / "strecha_castle_p19" / "images"


def with_pycolmap(sfm_dir: Path, photos: Path, out: Path, threads: int) -> float:
    import pycolmap

    out.mkdir(parents=True)
    started = time.perf_counter()
    with colmap_logging(verbose=False):
        pycolmap.undistort_images(out / "undistorted", sfm_dir / "sparse", photos, num_threads=threads)
    model = read_colmap_model(out / "undistorted" / "sparse", out / "undistorted" / "images")
    write_scene(model, out / "scene")
    return time.perf_counter() - started


def with_ours(sfm_dir: Path, photos: Path, out: Path) -> float:
    started = time.perf_counter()
    model = read_colmap_model(sfm_dir / "undistorted" / "sparse", photos)
    model.lens_model = sfm_dir / "sparse"
    write_scene(model, out / "scene")
    return time.perf_counter() - started


def image_difference(first: Path, second: Path) -> tuple[float, float]:
    """Mean and 99.9th percentile absolute difference (grey levels) over the scenes' images."""
    means, tails = [], []
    for image in sorted((first / "images").glob("*.jpg")):
        a = cv2.imread(str(image)).astype(np.int16)
        b = cv2.imread(str(second / "images" / image.name)).astype(np.int16)
        difference = np.abs(a - b)
        means.append(float(difference.mean()))
        tails.append(float(np.percentile(difference, 99.9)))
    return float(np.mean(means)), float(np.max(tails))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=Path, default=DEFAULT_IMAGES)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if not args.images.is_dir():
        raise SystemExit(f"skipped: {args.images} is absent (../shared ships beside the checkout)")
    work = Path(tempfile.mkdtemp(prefix="bench_undistortion_"))
    try:
        result = run_sfm(args.images, work / "sfm", SfmOptions(num_threads=args.threads), undistort_images=False)
        photos = result.image_dir
        print(f"{len(result.registered)} photos posed, camera model {result.camera_model}")
        ratios = []
        for round_index in range(args.rounds):
            shutil.rmtree(work / "theirs", ignore_errors=True)
            shutil.rmtree(work / "ours", ignore_errors=True)
            theirs = with_pycolmap(work / "sfm", photos, work / "theirs", args.threads)
            ours = with_ours(work / "sfm", photos, work / "ours")
            ratios.append(ours / theirs)
            print(f"round {round_index + 1}: pycolmap undistortion + scene {theirs:.1f} s, "
                  f"scene undistorted as written {ours:.1f} s: {ours / theirs:.2f}x", flush=True)
        mean, tail = image_difference(work / "ours" / "scene", work / "theirs" / "scene")
        print(f"median ratio over {len(ratios)} rounds: {statistics.median(ratios):.2f}x "
              f"({', '.join(f'{r:.2f}' for r in ratios)})")
        print(f"scene images, ours against pycolmap's: mean difference {mean:.3f} grey levels, "
              f"99.9th percentile at most {tail:.0f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
