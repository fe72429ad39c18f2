"""Structure from motion on the Middlebury dino ring against the data set's calibration.

Runs ``etmvs_cli.poses.sfm.run_sfm`` on the photos, aligns the registered cameras to the calibrated
ones (Umeyama on the camera centres) and prints, per image, the rotation error in degrees and
the camera-centre error relative to the scene size (mean distance of the calibrated centres
from their centroid), then the time of each step. As a baseline, in the same process, it runs
pycolmap with its default options (extract_features, match_exhaustive, incremental_mapping)
on the same photos and prints how many images that registers, and the time ratio.

    python benchmarks/bench_sfm.py [--images DIR] [--threads N] [--seed S] [--no-baseline] [--known-intrinsics]

With ``--known-intrinsics`` the calibration's K of the first image is given to the mapper
(``SfmOptions.intrinsics``, as ``--intrinsics`` does): only poses and points are estimated.

DIR defaults to ../shared/data/middlebury_dino beside the checkout.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from etmvs_cli.geometry.alignment import pose_errors
from etmvs_cli.poses.colmap import read_colmap_model
from etmvs_cli.io.middlebury import read_par
from etmvs_cli.poses.colmap import colmap_logging
from etmvs_cli.poses.images import scan_images
from etmvs_cli.poses.options import SfmOptions
from etmvs_cli.poses.sfm import run_sfm

DEFAULT_IMAGES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "middlebury_dino"


def stock_pycolmap(image_dir: Path, names: list[str], work: Path, threads: int) -> tuple[int, float]:
    """Registered images of the largest model and seconds, with pycolmap's default options."""
    import pycolmap

    started = time.perf_counter()
    database = work / "stock.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = threads
    with colmap_logging(verbose=False):
        pycolmap.extract_features(database, image_dir, image_names=names, extraction_options=extraction,
                                  device=pycolmap.Device.cpu)
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
        (work / "stock").mkdir()
        models = pycolmap.incremental_mapping(database, image_dir, work / "stock", mapping)
    best = max((m.num_reg_images() for m in models.values()), default=0)
    return best, time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=Path, default=DEFAULT_IMAGES)
    parser.add_argument("--threads", type=int, default=1, help="1 makes the run exactly reproducible")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-image-size", type=int, default=1600)
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--known-intrinsics", action="store_true", help="give the mapper the calibrated K")
    args = parser.parse_args()

    calibration = next(args.images.glob("*_par.txt"), None)
    if calibration is None:
        raise SystemExit(f"no *_par.txt calibration in {args.images}")
    truth = {camera.name: camera for camera in read_par(calibration)}
    folder = scan_images(args.images)
    work = Path(tempfile.mkdtemp(prefix="bench_sfm_"))
    try:
        k = truth[folder.names[0]].K
        intrinsics = (k[0, 0], k[1, 1], k[0, 2], k[1, 2]) if args.known_intrinsics else None
        options = SfmOptions(num_threads=args.threads, seed=args.seed, max_image_size=args.max_image_size,
                             intrinsics=intrinsics)
        started = time.perf_counter()
        result = run_sfm(args.images, work / "sfm", options, folder=folder)
        ours = time.perf_counter() - started
        model = read_colmap_model(result.model_dir, result.image_dir)
        errors = pose_errors(
            model.names, model.extrinsics[:, :3, :3], model.extrinsics[:, :3, 3],
            np.array([truth[n].R for n in model.names]), np.array([truth[n].t for n in model.names]),
        )
        print(f"images {len(result.images)}, registered {len(result.registered)}, left out {result.left_out or 'none'}")
        print(f"camera model {result.camera_model}, focal {', '.join(f'{f:.1f}' for f in result.focal_lengths)} px"
              f" (calibrated: {truth[model.names[0]].K[0, 0]:.1f} x {truth[model.names[0]].K[1, 1]:.1f}),"
              f" {result.models} model(s), {result.merged} merged in, {result.points} sparse points")
        print()
        print("| image | rotation error (deg) | centre error (% of scene size) |")
        print("|---|---:|---:|")
        for name, rot, cen in zip(errors.names, errors.rotation_deg, errors.center_error):
            print(f"| {name} | {rot:.2f} | {100 * cen:.2f} |")
        print(f"| **mean** | {errors.rotation_deg.mean():.2f} | {100 * errors.center_error.mean():.2f} |")
        print(f"| **max** | {errors.rotation_deg.max():.2f} | {100 * errors.center_error.max():.2f} |")
        print()
        print("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in result.seconds.items()) + f"; total {ours:.1f}")
        if not args.no_baseline:
            registered, stock = stock_pycolmap(args.images, folder.names, work, args.threads)
            print(f"baseline (pycolmap defaults): registered {registered} of {len(folder.names)} in {stock:.1f} s;"
                  f" etmvs / baseline: registered {len(result.registered) / max(registered, 1):.2f}x,"
                  f" time {ours / stock:.2f}x")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
