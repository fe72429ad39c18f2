"""The DTU training layout of MVSNet's preprocessed set ("mvs_training/dtu").

``Cameras/train/%08d_cam.txt`` (shared by all scans; intrinsics for a quarter of the
512 x 640 rectified images), ``Cameras/pair.txt``,
``Rectified/scan{n}_train/rect_{view+1:03d}_{light}_r5000.png`` (7 lights),
``Depths_raw/scan{n}/depth_map_{view:04d}.pfm`` and mask ``depth_visual_{view:04d}.png``
(valid where > 10), both at 1200 x 1600: halved with nearest neighbour and centre-cropped to the
image size. The training range is ``[d_min, d_min + 192 * interval * 1.06]``. Every view of
every scan under every light is one sample.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.mvsnet import CamFile, read_cam, read_pair, read_pfm
from etmvs_cli.scene import read_image_rgb
from etmvs_cli.training.datasets.core import (
    Layout,
    ReferenceDepth,
    SampleSpec,
    read_list_file,
    require_file,
    specs_from_pairs,
)

DTU_LIGHTS = tuple(range(7))
#: The training cams describe images this many times smaller than the rectified ones.
CAMERA_DOWNSCALE = 4.0
MASK_THRESHOLD = 10
#: The 22 scans of the DTU evaluation; never train on them.
DTU_EVALUATION_SCANS = (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118)


class DTULayout(Layout):
    """DTU training scans; validated on construction.

    ``scans``: names such as ``scan2``; ``None`` reads ``list_file`` (one name a line, as the
    authors' ``lists/dtu/train.txt``) or else takes every ``Rectified/scan*_train`` folder.
    """

    name = "DTU"

    def __init__(self, root: str | Path, list_file: str | Path | None = None, scans: list[str] | None = None,
                 lights: tuple[int, ...] = DTU_LIGHTS, num_planes: int = 192, interval_scale: float = 1.06):
        self.root = Path(root)
        self.num_planes, self.interval_scale, self.lights = num_planes, interval_scale, tuple(lights)
        if not self.root.is_dir():
            raise InputError("no such data set folder", self.root)
        pair_path = require_file(self.root / "Cameras" / "pair.txt", "the shared Cameras/pair.txt", self.name)
        self.pairs = read_pair(pair_path)
        self.cams: dict[int, CamFile] = {}
        for entry in self.pairs:
            for view in (entry.ref, *entry.sources):
                if view not in self.cams:
                    path = require_file(self.root / "Cameras" / "train" / f"{view:08d}_cam.txt",
                                        f"the training cam file of view {view}", self.name)
                    self.cams[view] = read_cam(path)
        if scans is None:
            if list_file is not None:
                scans = read_list_file(list_file)
            else:
                rectified = self.root / "Rectified"
                found = sorted((p.name[: -len("_train")] for p in rectified.glob("scan*_train") if p.is_dir()),
                               key=lambda n: int(n[4:]) if n[4:].isdigit() else 0)
                if not found:
                    raise InputError("DTU layout: expected Rectified/scan{n}_train/ folders, found none", rectified)
                scans = found
        self.scans = list(scans)
        for scan in self.scans:  # every scan's first files, so a broken folder fails now, not mid-epoch
            first = self.pairs[0].ref
            require_file(self.image_path(scan, first, self.lights[0]), f"the image of view {first}", self.name)
            require_file(self.depth_path(scan, first), f"the raw depth map of view {first}", self.name)
            require_file(self.mask_path(scan, first), f"the depth mask of view {first}", self.name)
        probe = cv2.imread(str(self.image_path(self.scans[0], self.pairs[0].ref, self.lights[0])))
        if probe is None:
            raise InputError("cannot read image", self.image_path(self.scans[0], self.pairs[0].ref, self.lights[0]))
        self.image_size = probe.shape[:2]

    def image_path(self, scan: str, view: int, light: int) -> Path:
        return self.root / "Rectified" / f"{scan}_train" / f"rect_{view + 1:03d}_{light}_r5000.png"

    def depth_path(self, scan: str, view: int) -> Path:
        return self.root / "Depths_raw" / scan / f"depth_map_{view:04d}.pfm"

    def mask_path(self, scan: str, view: int) -> Path:
        return self.root / "Depths_raw" / scan / f"depth_visual_{view:04d}.png"

    def specs(self) -> list[SampleSpec]:
        return [spec for scan in self.scans for light in self.lights for spec in specs_from_pairs(scan, self.pairs, light)]

    def image(self, spec: SampleSpec, view: int) -> np.ndarray:
        return read_image_rgb(require_file(self.image_path(spec.scene, view, spec.light), f"the image of view {view}",
                                           self.name))

    def camera(self, spec: SampleSpec, view: int) -> CamFile:
        cam = self.cams[view]
        intrinsic = cam.intrinsic.copy()
        intrinsic[:2] *= CAMERA_DOWNSCALE
        return CamFile(cam.extrinsic, intrinsic, cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max)

    def _halve_and_crop(self, raw: np.ndarray, path: Path) -> np.ndarray:
        half = cv2.resize(raw, (raw.shape[1] // 2, raw.shape[0] // 2), interpolation=cv2.INTER_NEAREST)
        height, width = self.image_size
        if half.shape[0] < height or half.shape[1] < width:
            raise InputError(f"raw map of {raw.shape[1]} x {raw.shape[0]} is smaller than twice the "
                             f"{width} x {height} images", path)
        top, left = (half.shape[0] - height) // 2, (half.shape[1] - width) // 2
        return half[top : top + height, left : left + width]

    def reference_depth(self, spec: SampleSpec, ref_cam: CamFile) -> ReferenceDepth:
        depth_path = require_file(self.depth_path(spec.scene, spec.ref), f"the raw depth map of view {spec.ref}",
                                  self.name)
        mask_path = require_file(self.mask_path(spec.scene, spec.ref), f"the depth mask of view {spec.ref}", self.name)
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise InputError("cannot read depth mask", mask_path)
        depth = self._halve_and_crop(read_pfm(depth_path), depth_path)
        mask = self._halve_and_crop(mask, mask_path) > MASK_THRESHOLD
        return ReferenceDepth(depth=depth, mask=mask)

    def depth_bounds(self, spec: SampleSpec, ref_cam: CamFile) -> tuple[float, float]:
        interval = ref_cam.depth_interval * self.interval_scale
        return ref_cam.depth_min, ref_cam.depth_min + self.num_planes * interval
