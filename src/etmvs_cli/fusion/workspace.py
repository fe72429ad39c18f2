"""Reading a fusion workspace: the reference test-output layout, checked as it is read.

Layout (as ``etmvs depth`` writes it)::

    pair.txt                 views and their ranked sources
    cams/%08d_cam.txt        cameras, intrinsics at depth-map resolution
    depth_est/%08d.pfm       depth maps
    confidence/%08d.pfm      confidence maps, same size as the depth maps
    images/%08d.jpg          colours (resized to the depth-map size when they differ)

Depth maps are kept on the compute device in a small least-recently-used cache, so a view read
as a source for several neighbours is read once while memory stays bounded, whatever the number
of views. Reads are safe from several threads at once.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from etmvs_cli.checks import check_map_values
from etmvs_cli.errors import InputError
from etmvs_cli.io.mvsnet import CamFile, PairEntry, read_cam, read_pair, read_pfm

#: the principal point must lie in the middle half of the depth map on both axes
_PRINCIPAL_POINT_MARGIN = 0.25


class FusionWorkspace:
    """One workspace folder; every read checks its file and raises :class:`InputError` naming it."""

    def __init__(self, root: str | Path, device: torch.device, cache_size: int = 24):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError("workspace folder not found", self.root)
        self.device = device
        self.cache_size = max(int(cache_size), 1)
        pair_path = self.root / "pair.txt"
        if not pair_path.is_file():
            raise InputError("missing pair.txt (the fusion workspace needs the layout etmvs depth writes)", pair_path)
        self.pairs: dict[int, PairEntry] = {entry.ref: entry for entry in read_pair(pair_path)}
        if not self.pairs:
            raise InputError("pair file lists no views", pair_path)
        self._cameras: dict[int, CamFile] = {}
        self._depths: OrderedDict[int, Tensor] = OrderedDict()
        self._pixel_grids: dict[tuple[int, int], Tensor] = {}
        self._lock = threading.RLock()  # guards the caches

    # paths -------------------------------------------------------------------------------------
    def cam_path(self, view: int) -> Path:
        return self.root / "cams" / f"{view:08d}_cam.txt"

    def depth_path(self, view: int) -> Path:
        return self.root / "depth_est" / f"{view:08d}.pfm"

    def confidence_path(self, view: int) -> Path:
        return self.root / "confidence" / f"{view:08d}.pfm"

    def image_path(self, view: int) -> Path:
        for suffix in (".jpg", ".png", ".jpeg"):
            path = self.root / "images" / f"{view:08d}{suffix}"
            if path.is_file():
                return path
        return self.root / "images" / f"{view:08d}.jpg"

    # content -----------------------------------------------------------------------------------
    @property
    def views(self) -> list[int]:
        return list(self.pairs)

    def sources(self, view: int) -> list[int]:
        """All sources of ``view`` in ``pair.txt`` (the reference view itself excluded)."""
        return [s for s in self.pairs[view].sources if s != view]

    def camera(self, view: int) -> CamFile:
        """The cam file of ``view``, parsed as float32 (as the reference implementation does)."""
        with self._lock:
            if view not in self._cameras:
                path = self.cam_path(view)
                if not path.is_file():
                    raise InputError("missing cam file", path)
                self._cameras[view] = read_cam(path, dtype=np.float32)
            return self._cameras[view]

    def depth(self, view: int) -> Tensor:
        """(H, W) float32 depth map of ``view`` on the device; non-finite values become 0."""
        with self._lock:
            if view in self._depths:
                self._depths.move_to_end(view)
                return self._depths[view]
            array = self._read_map(self.depth_path(view), "depth map")
            check_map_values(array, None, self.depth_path(view))
            self._check_camera(view, array.shape)
            depth = torch.from_numpy(array).to(self.device).nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
            self._depths[view] = depth
            while len(self._depths) > self.cache_size:
                self._depths.popitem(last=False)
            return depth

    def pixel_coordinates(self, height: int, width: int) -> Tensor:
        """(2, height * width) float32 x and y of every pixel of a map, row-major, on the device."""
        with self._lock:
            if (height, width) not in self._pixel_grids:
                ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float32, device=self.device),
                                        torch.arange(width, dtype=torch.float32, device=self.device), indexing="ij")
                self._pixel_grids[height, width] = torch.stack((xs.reshape(-1), ys.reshape(-1)))
            return self._pixel_grids[height, width]

    def confidence(self, view: int) -> Tensor:
        """(H, W) float32 confidence of ``view`` on the device; must match the depth map's size."""
        path = self.confidence_path(view)
        array = self._read_map(path, "confidence map")
        height, width = self.depth(view).shape
        if array.shape != (height, width):
            raise InputError(
                f"confidence map is {array.shape[1]} x {array.shape[0]} but depth map "
                f"{self.depth_path(view)} is {width} x {height}", path)
        check_map_values(self.depth(view).cpu().numpy(), array, self.depth_path(view), path)
        return torch.from_numpy(array).to(self.device)

    def image(self, view: int, height: int, width: int) -> np.ndarray:
        """(height, width, 3) uint8 RGB colours of ``view``, resized bilinearly if the file differs."""
        path = self.image_path(view)
        if not path.is_file():
            raise InputError("missing image", path)
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError("cannot decode image", path)
        if image.shape[:2] != (height, width):
            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR)
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    # checks ------------------------------------------------------------------------------------
    @staticmethod
    def _read_map(path: Path, what: str) -> np.ndarray:
        if not path.is_file():
            raise InputError(f"missing {what}", path)
        array = read_pfm(path)
        if array.ndim != 2:
            raise InputError(f"{what} must have one channel, this PFM has 3", path)
        if min(array.shape) < 2:
            raise InputError(f"{what} is too small ({array.shape[1]} x {array.shape[0]})", path)
        return array

    def _check_camera(self, view: int, shape: tuple[int, int]) -> None:
        """The intrinsics must be those of the depth map: principal point in its middle half."""
        height, width = shape
        cam = self.camera(view)
        cx, cy = float(cam.intrinsic[0, 2]), float(cam.intrinsic[1, 2])
        lo, hi = _PRINCIPAL_POINT_MARGIN, 1.0 - _PRINCIPAL_POINT_MARGIN
        if not (lo * width < cx < hi * width and lo * height < cy < hi * height):
            raise InputError(
                f"intrinsics do not fit the {width} x {height} depth map {self.depth_path(view).name} "
                f"(principal point ({cx:g}, {cy:g}) is far from its centre); cam files must be at "
                f"depth-map resolution", self.cam_path(view))
        if not (cam.intrinsic[0, 0] > 0 and cam.intrinsic[1, 1] > 0):
            raise InputError("intrinsics have a non-positive focal length", self.cam_path(view))
        if not np.array_equal(cam.intrinsic[2], [0.0, 0.0, 1.0]):
            raise InputError("intrinsic matrix must end with the row 0 0 1", self.cam_path(view))
