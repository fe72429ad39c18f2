"""The plain MVSNet layout with ground-truth depth (what ``etmvs synth`` writes).

A scene folder holds ``images/%08d.jpg`` (or ``.png``), ``cams/%08d_cam.txt``, ``pair.txt``
and ``depth_gt/%08d.pfm`` (or ``.npy``), optionally ``masks/%08d.png`` (non-zero = valid).
The root is one such scene, or a folder of them listed by a list file, by ``scenes.txt``, or
else every sub-folder with a ``cams/`` folder. The depth range is the test-time one
(:func:`etmvs_cli.geometry.cameras.depth_range`), so training sees the ranges inference will.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.geometry.cameras import depth_range
from etmvs_cli.io.mvsnet import CamFile, read_depth_file
from etmvs_cli.scene import Scene, read_image_rgb
from etmvs_cli.training.datasets.core import Layout, ReferenceDepth, SampleSpec, read_list_file, specs_from_pairs

DEPTH_SUFFIXES = (".pfm", ".npy")


def _scene_folders(root: Path, list_file: str | Path | None) -> dict[str, Path]:
    if not root.is_dir():
        raise InputError("no such data set folder", root)
    if (root / "cams").is_dir():
        return {root.name: root}
    if list_file is not None:
        names = read_list_file(list_file)
    elif (root / "scenes.txt").is_file():
        names = read_list_file(root / "scenes.txt")
    else:
        names = sorted(p.name for p in root.iterdir() if (p / "cams").is_dir())
    if not names:
        raise InputError("MVSNet layout: expected scene folders with cams/, images/, pair.txt and depth_gt/ "
                         "(or a scenes.txt listing them), found none", root)
    return {name: root / name for name in names}


class MVSNetLayout(Layout):
    """Scenes in the MVSNet layout with ``depth_gt/``; validated on construction."""

    name = "MVSNet"

    def __init__(self, root: str | Path, list_file: str | Path | None = None, num_planes: int = 192,
                 interval_scale: float = 1.06):
        self.root = Path(root)
        self.num_planes, self.interval_scale = num_planes, interval_scale
        self.scenes: dict[str, Scene] = {}
        self._specs: list[SampleSpec] = []
        for name, folder in _scene_folders(self.root, list_file).items():
            if not folder.is_dir():
                raise InputError("MVSNet layout: the scene list names this folder, but it is missing", folder)
            scene = Scene(folder)
            self.scenes[name] = scene
            for spec in specs_from_pairs(name, list(scene.pairs.values())):
                if self.depth_path(spec.scene, spec.ref) is None:
                    raise InputError(f"MVSNet layout: expected depth_gt/{spec.ref:08d}.pfm (or .npy) for view "
                                     f"{spec.ref} of pair.txt", folder / "depth_gt")
                self._specs.append(spec)

    def depth_path(self, scene: str, view: int) -> Path | None:
        for suffix in DEPTH_SUFFIXES:
            path = self.scenes[scene].root / "depth_gt" / f"{view:08d}{suffix}"
            if path.is_file():
                return path
        return None

    def specs(self) -> list[SampleSpec]:
        return list(self._specs)

    def image(self, spec: SampleSpec, view: int) -> np.ndarray:
        return read_image_rgb(self.scenes[spec.scene].image_path(view))

    def camera(self, spec: SampleSpec, view: int) -> CamFile:
        return self.scenes[spec.scene].cams[view]

    def reference_depth(self, spec: SampleSpec, ref_cam: CamFile) -> ReferenceDepth:
        path = self.depth_path(spec.scene, spec.ref)
        depth = read_depth_file(path)
        if depth.ndim != 2:
            raise InputError(f"a depth map must be one channel, got shape {depth.shape}", path)
        mask = np.isfinite(depth) & (depth > 0)
        mask_path = self.scenes[spec.scene].root / "masks" / f"{spec.ref:08d}.png"
        if mask_path.is_file():
            stored = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
            if stored is None or stored.shape != depth.shape:
                raise InputError(f"mask unreadable or not of the depth map's size {depth.shape}", mask_path)
            mask &= stored > 0
        return ReferenceDepth(depth=depth, mask=mask)

    def depth_bounds(self, spec: SampleSpec, ref_cam: CamFile) -> tuple[float, float]:
        return depth_range(ref_cam, self.num_planes, self.interval_scale)
