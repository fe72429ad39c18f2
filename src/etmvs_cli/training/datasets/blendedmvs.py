"""The BlendedMVS layout (low-resolution set, 576 x 768).

``{scene}/blended_images/%08d.jpg``, ``{scene}/cams/%08d_cam.txt``, ``{scene}/cams/pair.txt``,
``{scene}/rendered_depth_maps/%08d.pfm``; scenes named by a list file (or every folder with
``cams/pair.txt``). Each sample is rescaled so that the reference cam's ``depth_min`` becomes
100 (depths, range and translations times ``100 / depth_min``); the range is the cam line's
first and last values, and the mask keeps depths inside it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.geometry.cameras import depth_range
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

#: BlendedMVS samples are brought to this reference ``depth_min``.
REFERENCE_DEPTH_MIN = 100.0


class BlendedMVSLayout(Layout):
    """BlendedMVS scenes; validated on construction."""

    name = "BlendedMVS"

    def __init__(self, root: str | Path, list_file: str | Path | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError("no such data set folder", self.root)
        if list_file is not None:
            names = read_list_file(list_file)
        else:
            names = sorted(p.name for p in self.root.iterdir() if (p / "cams" / "pair.txt").is_file())
            if not names:
                raise InputError("BlendedMVS layout: expected {scene}/cams/pair.txt, "
                                 "{scene}/blended_images/ and {scene}/rendered_depth_maps/, found no scene", self.root)
        self._specs: list[SampleSpec] = []
        self._cams: dict[tuple[str, int], CamFile] = {}
        for name in names:
            folder = self.root / name
            pairs = read_pair(require_file(folder / "cams" / "pair.txt", "the scene's cams/pair.txt", self.name))
            for entry in pairs:
                for view in (entry.ref, *entry.sources):
                    if (name, view) not in self._cams:
                        self._cams[name, view] = read_cam(
                            require_file(folder / "cams" / f"{view:08d}_cam.txt", f"the cam file of view {view}",
                                         self.name))
            first = pairs[0].ref
            require_file(self.image_path(name, first), f"the image of view {first}", self.name)
            require_file(self.depth_path(name, first), f"the depth map of view {first}", self.name)
            self._specs += specs_from_pairs(name, pairs)

    def image_path(self, scene: str, view: int) -> Path:
        return self.root / scene / "blended_images" / f"{view:08d}.jpg"

    def depth_path(self, scene: str, view: int) -> Path:
        return self.root / scene / "rendered_depth_maps" / f"{view:08d}.pfm"

    def specs(self) -> list[SampleSpec]:
        return list(self._specs)

    def image(self, spec: SampleSpec, view: int) -> np.ndarray:
        return read_image_rgb(require_file(self.image_path(spec.scene, view), f"the image of view {view}", self.name))

    def camera(self, spec: SampleSpec, view: int) -> CamFile:
        return self._cams[spec.scene, view]

    def depth_bounds(self, spec: SampleSpec, ref_cam: CamFile) -> tuple[float, float]:
        if ref_cam.depth_max is not None:
            return ref_cam.depth_min, ref_cam.depth_max
        return depth_range(ref_cam)

    def unit_scale(self, spec: SampleSpec, ref_cam: CamFile) -> float:
        if ref_cam.depth_min <= 0:
            raise InputError(f"depth_min must be positive to rescale the scene, got {ref_cam.depth_min}",
                             self.root / spec.scene / "cams" / f"{spec.ref:08d}_cam.txt")
        return REFERENCE_DEPTH_MIN / ref_cam.depth_min

    def reference_depth(self, spec: SampleSpec, ref_cam: CamFile) -> ReferenceDepth:
        path = require_file(self.depth_path(spec.scene, spec.ref), f"the depth map of view {spec.ref}", self.name)
        depth = read_pfm(path)
        near, far = self.depth_bounds(spec, ref_cam)
        return ReferenceDepth(depth=depth, mask=(depth >= near) & (depth <= far))
