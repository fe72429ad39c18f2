"""Feature extraction with and without object masks, alternating in one run.

Each round extracts SIFT from the photos into a fresh COLMAP database (``etmvs_cli.poses.features``,
the options ``etmvs sfm`` uses), once without masks and once with them (pycolmap's mask path), and
prints both times and the features kept; at the end the median ratio of the times. The masks are
made from the dino's black background (:func:`etmvs_cli.masks.dark_background_mask`), as the
tests make them.

    python benchmarks/bench_masks.py [--images DIR] [--rounds N] [--threads N]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.masks import dark_background_mask
from etmvs_cli.poses.colmap import colmap_logging
from etmvs_cli.poses.features import extract_features
from etmvs_cli.poses.images import scan_images
from etmvs_cli.poses.options import SfmOptions
from etmvs_cli.poses.sfm import read_photo_masks, write_extraction_masks

REPO = Path(__file__).resolve().parents[1]


def dark_background_masks(photos: Path, out: Path) -> Path:
    """``STEM.png`` masks of an object on a dark background, one per photo in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    for photo in sorted(photos.glob("*.png")):
        cv2.imwrite(str(out / photo.name), dark_background_mask(cv2.imread(str(photo))).astype(np.uint8) * 255)
    return out


def keypoints(database: Path) -> int:
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        return int(sum(db.num_keypoints_for_image(image.image_id) for image in db.read_all_images()))
    finally:
        db.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=Path, default=REPO / "examples" / "dino")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=-1)
    args = parser.parse_args(argv)
    folder = scan_images(args.images)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        options = SfmOptions(masks=dark_background_masks(args.images, tmp / "user_masks"), num_threads=args.threads)
        masks = read_photo_masks(folder, options)
        mask_dir = write_extraction_masks(masks, folder, tmp / "colmap_masks")
        kept = np.mean([m.mean() for m in masks.values()])
        print(f"{len(folder.names)} photos, the masks keep {kept:.1%} of their pixels")
        ratios = []
        for round_ in range(args.rounds):
            times, counts = {}, {}
            for name, masked in (("without", None), ("with", mask_dir)):
                database = tmp / f"{name}.db"
                started = time.perf_counter()
                with colmap_logging(False):
                    extract_features(folder, database, options, masked)
                times[name] = time.perf_counter() - started
                counts[name] = keypoints(database)
            ratios.append(times["with"] / times["without"])
            print(f"round {round_}: without masks {times['without']:.2f} s ({counts['without']} features), "
                  f"with masks {times['with']:.2f} s ({counts['with']} features), ratio {ratios[-1]:.3f}")
        print(f"median ratio with / without masks: {statistics.median(ratios):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
