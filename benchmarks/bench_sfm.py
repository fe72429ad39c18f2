"""``run_sfm`` against stock pycolmap on the same photos, alternating in one run.

Each round runs ``etmvs_cli.poses.sfm.run_sfm`` (our options) and then pycolmap with its
defaults (``extract_features`` at the same ``--max-image-size``, 1600 px, ``match_exhaustive``,
``incremental_mapping``), both with the same threads, and prints the seconds and the images
registered by each; at the end the median of the per-round time ratios. Where there are
ground-truth cameras, each tool's cameras of each round are aligned to them (Umeyama on the camera
centres) and its median and maximum centre error and median rotation error printed, then the
medians over the rounds side by side, and the per-image table of our first round. Ground truth:
a Middlebury ``*_par.txt`` beside the photos (the dino; centre errors in % of the scene size), or
Strecha's ``gt_dense_cameras/NAME.camera`` files beside the ``images/`` folder (castle-P19;
metric, centre errors in cm), or ``--gt`` naming such a file or folder.

Ours runs as ``etmvs reconstruct`` runs it: the pinhole model is written but not the undistorted
photos, which the views stage makes as it writes each view (stock pycolmap does not undistort
either); ``--undistort-images`` adds them, as ``etmvs sfm`` writes them.

    python benchmarks/bench_sfm.py [--images DIR] [--gt PATH] [--rounds N] [--threads N] [--seed S]
        [--no-baseline] [--known-intrinsics] [--guided G] [--matcher M] [--mapper M]
        [--camera-model C] [--max-image-size PX] [--settings] [--undistort-images]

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
from dataclasses import dataclass, replace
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


@dataclass(frozen=True)
class TrueCamera:
    """A ground-truth camera: world-to-camera ``R`` (3, 3) and ``t`` (3,)."""

    R: np.ndarray
    t: np.ndarray


def read_strecha(folder: Path) -> dict[str, TrueCamera]:
    """Strecha et al.'s ``NAME.camera`` files: K (3 rows), distortion, R (3 rows, camera to world),
    the centre C, the size; a world point projects as ``K R^T (X - C)``."""
    cameras = {}
    for path in sorted(folder.glob("*.camera")):
        rows = [[float(v) for v in line.split()] for line in path.read_text().splitlines() if line.strip()]
        to_world, centre = np.array(rows[4:7]), np.array(rows[7])
        cameras[path.stem] = TrueCamera(to_world.T, -to_world.T @ centre)
    return cameras


def ground_truth(images: Path, given: Path | None) -> tuple[dict[str, TrueCamera], bool]:
    """The ground-truth cameras by photo name and whether they are metric ({} where none)."""
    candidates = [given] if given else [next(images.glob("*_par.txt"), None), images.parent / "gt_dense_cameras"]
    for path in candidates:
        if path is None or not path.exists():
            continue
        if path.is_dir():
            return read_strecha(path), True
        return {c.name: TrueCamera(c.R, c.t) for c in read_par(path)}, False
    return {}, False


def stock_pycolmap(image_dir: Path, names: list[str], work: Path, threads: int, max_image_size: int):
    """The largest model (a ``pycolmap.Reconstruction``, or None) and seconds, with pycolmap's
    default options but for the extraction's image size."""
    import pycolmap

    if work.exists():
        shutil.rmtree(work)
    (work / "stock").mkdir(parents=True)
    started = time.perf_counter()
    database = work / "stock.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.max_image_size = max_image_size
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = threads
    steps = {}
    with colmap_logging(verbose=False):
        pycolmap.extract_features(database, image_dir, image_names=names, extraction_options=extraction,
                                  device=pycolmap.Device.cpu)
        steps["features"] = time.perf_counter() - started
        pycolmap.match_exhaustive(database, matching_options=matching, device=pycolmap.Device.cpu)
        steps["matching"] = time.perf_counter() - started - sum(steps.values())
        models = pycolmap.incremental_mapping(database, image_dir, work / "stock", mapping)
        steps["mapping"] = time.perf_counter() - started - sum(steps.values())
    best = max(models.values(), key=lambda m: m.num_reg_images(), default=None)
    return best, time.perf_counter() - started, steps


def ours(image_dir: Path, folder, work: Path, options: SfmOptions, undistort_images: bool = False):
    """``(result or None, seconds)`` of one ``run_sfm``; ``None`` where fewer than 3 register."""
    if work.exists():
        shutil.rmtree(work)
    started = time.perf_counter()
    try:
        result = run_sfm(image_dir, work, options, folder=folder, undistort_images=undistort_images)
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


def reconstruction_errors(truth: dict, reconstruction):
    """:func:`pose_errors` of a ``pycolmap.Reconstruction``'s registered images."""
    images = sorted((i for i in reconstruction.images.values() if i.has_pose), key=lambda i: i.name)
    poses = np.stack([image.cam_from_world().matrix() for image in images])
    names = [image.name for image in images]
    return pose_errors(names, poses[:, :, :3], poses[:, :, 3], np.array([truth[n].R for n in names]),
                       np.array([truth[n].t for n in names]))


def figures(errors, metric: bool) -> dict[str, float]:
    """Median and maximum centre error (cm where metric, else % of the scene size), median rotation."""
    centre = errors.center_error * (100 * errors.scene_size if metric else 100)
    return {"centre_median": float(np.median(centre)), "centre_max": float(centre.max()),
            "rotation_median": float(np.median(errors.rotation_deg))}


def describe_figures(values: dict[str, float], metric: bool) -> str:
    unit = "cm" if metric else "%"
    return (f"centre {values['centre_median']:.2f} {unit} median, {values['centre_max']:.2f} {unit} max, "
            f"rotation {values['rotation_median']:.3f} deg median")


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
    parser.add_argument("--gt", type=Path, default=None, help="a *_par.txt file or a folder of Strecha .camera files")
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
    parser.add_argument("--undistort-images", action="store_true", help="ours writes the undistorted photos too")
    args = parser.parse_args()

    if not args.images.is_dir():
        raise SystemExit(f"skipped: {args.images} is absent (../shared ships beside the checkout)")
    truth, metric = ground_truth(args.images, args.gt)
    folder = scan_images(args.images)
    work = Path(tempfile.mkdtemp(prefix="bench_sfm_"))
    try:
        intrinsics = None
        if args.known_intrinsics:
            calibration = next(args.images.glob("*_par.txt"), None)
            if calibration is None:
                raise SystemExit("--known-intrinsics needs a *_par.txt calibration beside the photos")
            k = read_par(calibration)[0].K
            intrinsics = (k[0, 0], k[1, 1], k[0, 2], k[1, 2])
        options = SfmOptions(num_threads=args.threads, seed=args.seed, max_image_size=args.max_image_size,
                             intrinsics=intrinsics, guided=args.guided, matcher=args.matcher, mapper=args.mapper,
                             camera_model=args.camera_model)
        print(f"{len(folder.names)} photos in {args.images}, {args.threads} thread(s)")
        if args.settings:
            settings_sweep(args, folder, truth, work, options)
            return
        ratios, first, ours_figures, stock_figures = [], None, [], []
        for round_index in range(args.rounds):
            result, seconds = ours(args.images, folder, work / "ours", options, args.undistort_images)
            print(f"round {round_index + 1} etmvs:    {describe(result, seconds)}", flush=True)
            if result is not None and truth:
                errors = errors_against(truth, result)
                first = first or errors
                ours_figures.append(figures(errors, metric) | {"registered": len(errors.names), "seconds": seconds})
                print(f"  {describe_figures(ours_figures[-1], metric)}", flush=True)
            if not args.no_baseline:
                model, stock, steps = stock_pycolmap(args.images, folder.names, work / "stock", args.threads,
                                                     args.max_image_size)
                registered = 0 if model is None else model.num_reg_images()
                print(f"round {round_index + 1} pycolmap: registered {registered}/{len(folder.names)} in {stock:.1f} s"
                      f" ({', '.join(f'{k} {v:.1f}' for k, v in steps.items())});"
                      f" etmvs / pycolmap time {seconds / stock:.2f}x", flush=True)
                ratios.append(seconds / stock)
                if registered >= 3 and truth:
                    stock_figures.append(figures(reconstruction_errors(truth, model), metric)
                                         | {"registered": registered, "seconds": stock})
                    print(f"  {describe_figures(stock_figures[-1], metric)}", flush=True)
        if ratios:
            print(f"median time ratio etmvs / pycolmap over {len(ratios)} rounds: {statistics.median(ratios):.2f}x"
                  f" ({', '.join(f'{r:.2f}' for r in ratios)})")
        if ours_figures:
            unit = "cm" if metric else "% of the scene"
            print(f"\n| tool | registered | centre error median / max ({unit}) | rotation error median (deg) "
                  "| seconds | (medians over the rounds)")
            print("|---|---|---|---|---|")
            for tool, rows in (("etmvs", ours_figures), ("stock pycolmap", stock_figures)):
                if rows:
                    med = {key: statistics.median(row[key] for row in rows) for key in rows[0]}
                    print(f"| {tool} | {int(med['registered'])}/{len(folder.names)} | {med['centre_median']:.2f} / "
                          f"{med['centre_max']:.2f} | {med['rotation_median']:.3f} | {med['seconds']:.1f} |")
        if first is not None:
            print()
            print_pose_table(first)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
