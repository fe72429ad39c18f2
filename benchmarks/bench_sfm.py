"""``run_sfm`` against stock pycolmap on the same photos, alternating in one run.

Each round runs ``etmvs_cli.poses.sfm.run_sfm`` (our options) and then pycolmap with its
defaults (``extract_features`` at 1600 px, ``match_exhaustive``, ``incremental_mapping``), both
with the same threads, and prints the seconds and the images registered by each; at the end the
median of the per-round time ratios. Where the folder has a Middlebury ``*_par.txt`` calibration
(the dino), the registered cameras of our first round are aligned to it (Umeyama on the camera
centres) and the rotation error (degrees) and camera-centre error (relative to the scene size)
of each image are printed.

    python benchmarks/bench_sfm.py [--images DIR] [--rounds N] [--threads N] [--seed S]
        [--no-baseline] [--known-intrinsics] [--guided G] [--matcher M] [--mapper M]
        [--camera-model C] [--max-image-size PX] [--settings]

``--settings`` runs ours once with each of the settings that decide what registers (guided
matching never / auto / always, camera model auto / SIMPLE_RADIAL / SIMPLE_PINHOLE, incremental /
global mapper) and prints what each registers, its pose errors and seconds.

DIR defaults to ../shared/data/middlebury_dino beside the checkout (for the phone photos:
``--images ../shared/data/monstree/images``).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from etmvs_cli.errors import ReconstructionError
from etmvs_cli.geometry.alignment import pose_errors
from etmvs_cli.io.middlebury import read_par
from etmvs_cli.poses.colmap import colmap_logging, read_colmap_model
from etmvs_cli.poses.images import scan_images
from etmvs_cli.poses.options import SfmOptions
from etmvs_cli.poses.sfm import run_sfm

DEFAULT_IMAGES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "middlebury_dino"


def stock_pycolmap(image_dir: Path, names: list[str], work: Path, threads: int) -> tuple[int, float]:
    """Registered images of the largest model and seconds, with pycolmap's default options."""
    import pycolmap

    if work.exists():
        shutil.rmtree(work)
    (work / "stock").mkdir(parents=True)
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
        models = pycolmap.incremental_mapping(database, image_dir, work / "stock", mapping)
    best = max((m.num_reg_images() for m in models.values()), default=0)
    return best, time.perf_counter() - started


def ours(image_dir: Path, folder, work: Path, options: SfmOptions):
    """``(result or None, seconds)`` of one ``run_sfm``; ``None`` where fewer than 3 register."""
    if work.exists():
        shutil.rmtree(work)
    started = time.perf_counter()
    try:
        result = run_sfm(image_dir, work, options, folder=folder)
    except ReconstructionError as exc:
        print(f"  ours: {exc}")
        result = None
    return result, time.perf_counter() - started


def errors_against(truth: dict, result):
    model = read_colmap_model(result.model_dir, result.image_dir)
    return pose_errors(
        model.names, model.extrinsics[:, :3, :3], model.extrinsics[:, :3, 3],
        np.array([truth[n].R for n in model.names]), np.array([truth[n].t for n in model.names]),
    )


def print_pose_table(errors) -> None:
    print("| image | rotation error (deg) | centre error (% of scene size) |")
    print("|---|---:|---:|")
    for name, rot, cen in zip(errors.names, errors.rotation_deg, errors.center_error):
        print(f"| {name} | {rot:.2f} | {100 * cen:.2f} |")
    print(f"| **mean** | {errors.rotation_deg.mean():.2f} | {100 * errors.center_error.mean():.2f} |")
    print(f"| **max** | {errors.rotation_deg.max():.2f} | {100 * errors.center_error.max():.2f} |")


def describe(result, seconds: float) -> str:
    if result is None:
        return f"registered <3 in {seconds:.1f} s"
    steps = ", ".join(f"{k} {v:.1f}" for k, v in result.seconds.items())
    return (f"registered {len(result.registered)}/{len(result.images)} in {seconds:.1f} s ({steps}); "
            f"{result.matcher} {result.candidate_pairs} pairs, {result.guided_pairs} guided, "
            f"{result.matched_pairs} verified; {result.mapper} mapper, {result.camera_model}")


def settings_sweep(args, folder, truth, work: Path, base: SfmOptions) -> None:
    variants = [
        ("guided auto (default)", {}),
        ("guided never", {"guided": "never"}),
        ("guided always", {"guided": "always"}),
        ("camera model SIMPLE_RADIAL only", {"camera_model": "SIMPLE_RADIAL"}),
        ("camera model SIMPLE_PINHOLE only", {"camera_model": "SIMPLE_PINHOLE"}),
        ("global mapper", {"mapper": "global"}),
    ]
    print("| setting | registered | rotation error mean / max (deg) | centre error mean / max (%) | seconds |")
    print("|---|---:|---:|---:|---:|")
    for label, change in variants:
        result, seconds = ours(args.images, folder, work / "sweep", replace(base, **change))
        registered = "<3" if result is None else f"{len(result.registered)}/{len(result.images)}"
        rot = cen = "-"
        if result is not None and truth:
            errors = errors_against(truth, result)
            rot = f"{errors.rotation_deg.mean():.2f} / {errors.rotation_deg.max():.2f}"
            cen = f"{100 * errors.center_error.mean():.2f} / {100 * errors.center_error.max():.2f}"
        print(f"| {label} | {registered} | {rot} | {cen} | {seconds:.1f} |", flush=True)
        if result is not None:
            print(f"  {describe(result, seconds)}", file=sys.stderr, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=Path, default=DEFAULT_IMAGES)
    parser.add_argument("--rounds", type=int, default=3, help="ours and stock pycolmap alternately, this many times")
    parser.add_argument("--threads", type=int, default=1, help="1 makes the run exactly reproducible")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-image-size", type=int, default=1600)
    parser.add_argument("--guided", default="auto")
    parser.add_argument("--matcher", default="auto")
    parser.add_argument("--mapper", default="auto")
    parser.add_argument("--camera-model", default="auto")
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--known-intrinsics", action="store_true", help="give the mapper the calibrated K")
    parser.add_argument("--settings", action="store_true", help="what each registration setting buys")
    args = parser.parse_args()

    if not args.images.is_dir():
        raise SystemExit(f"skipped: {args.images} is absent (../shared ships beside the checkout)")
    calibration = next(args.images.glob("*_par.txt"), None)
    truth = {camera.name: camera for camera in read_par(calibration)} if calibration else {}
    folder = scan_images(args.images)
    work = Path(tempfile.mkdtemp(prefix="bench_sfm_"))
    try:
        intrinsics = None
        if args.known_intrinsics:
            if not truth:
                raise SystemExit("--known-intrinsics needs a *_par.txt calibration beside the photos")
            k = truth[folder.names[0]].K
            intrinsics = (k[0, 0], k[1, 1], k[0, 2], k[1, 2])
        options = SfmOptions(num_threads=args.threads, seed=args.seed, max_image_size=args.max_image_size,
                             intrinsics=intrinsics, guided=args.guided, matcher=args.matcher, mapper=args.mapper,
                             camera_model=args.camera_model)
        print(f"{len(folder.names)} photos in {args.images}, {args.threads} thread(s)")
        if args.settings:
            settings_sweep(args, folder, truth, work, options)
            return
        ratios, first = [], None
        for round_index in range(args.rounds):
            result, seconds = ours(args.images, folder, work / "ours", options)
            print(f"round {round_index + 1} etmvs:    {describe(result, seconds)}", flush=True)
            if round_index == 0 and result is not None and truth:
                first = errors_against(truth, result)
            if not args.no_baseline:
                registered, stock = stock_pycolmap(args.images, folder.names, work / "stock", args.threads)
                print(f"round {round_index + 1} pycolmap: registered {registered}/{len(folder.names)} in {stock:.1f} s;"
                      f" etmvs / pycolmap time {seconds / stock:.2f}x", flush=True)
                ratios.append(seconds / stock)
        if ratios:
            print(f"median time ratio etmvs / pycolmap over {len(ratios)} rounds: {statistics.median(ratios):.2f}x"
                  f" ({', '.join(f'{r:.2f}' for r in ratios)})")
        if first is not None:
            print()
            print_pose_table(first)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
