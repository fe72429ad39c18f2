"""A scene in the MVSNet layout (``images/``, ``cams/``, ``pair.txt``) and the network input it gives.

:class:`Scene` checks the layout once and names the file at fault; :func:`Scene.load_views`
reads one reference view with its sources and brings them to the network's input, exactly as
the reference test loader does (section 1 of the reference text).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.checks import check_depth_range, warn_far_cameras
from etmvs_cli.errors import InputError
from etmvs_cli.geometry.cameras import (
    ETMVSNET_LAYOUT,
    InputLayout,
    InputScale,
    camera_centre,
    depth_range,
    resized_shape,
    scale_intrinsic,
    stage_projections,
)
from etmvs_cli.io.mvsnet import CamFile, PairEntry, read_cam, read_pair
from etmvs_cli.run.local import ordered_map, worker_count

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".JPG", ".PNG")


def read_image_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1]; :class:`InputError` naming the file if unreadable."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError("cannot read image (missing, truncated or not an image)", path)
    return image[:, :, ::-1].astype(np.float32) / np.float32(255.0)


@dataclass
class ViewSet:
    """One network input: a reference view and its sources, resized.

    ``images`` (V, 3, H, W) float32 in [0, 1], reference first; ``proj_matrices`` one array
    (V, 2, 4, 4) per stage, stage 1 first; ``depth_min``/``depth_max`` of the reference's plane sweep;
    ``view_ids`` (V,); ``intrinsic`` (3, 3) and ``extrinsic`` (4, 4) of the reference at the
    network input resolution; ``cam`` the reference's cam file as read, from ``cam_path``.
    """

    view_ids: list[int]
    images: np.ndarray
    proj_matrices: list[np.ndarray]
    depth_min: float
    depth_max: float
    intrinsic: np.ndarray
    extrinsic: np.ndarray
    cam: CamFile
    cam_path: Path | None = None


class Scene:
    """An MVSNet-layout scene folder, validated on construction."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError("no such scene folder", self.root)
        for name in ("images", "cams"):
            if not (self.root / name).is_dir():
                raise InputError(f"scene has no '{name}/' folder (MVSNet layout expected)", self.root)
        pair_path = self.root / "pair.txt"
        if not pair_path.is_file():
            raise InputError("scene has no pair.txt (MVSNet layout expected)", self.root)
        self.pairs: dict[int, PairEntry] = {e.ref: e for e in read_pair(pair_path)}
        if not self.pairs:
            raise InputError("pair.txt lists no view", pair_path)
        self.cams: dict[int, CamFile] = {}
        for entry in self.pairs.values():
            for view in [entry.ref, *entry.sources]:
                if view in self.cams:
                    continue
                if not self.cam_path(view).is_file():
                    raise InputError(f"pair.txt names view {view}, but {self.cam_path(view)} is missing", pair_path)
                image = self.image_path(view)
                if image is None:
                    raise InputError(
                        f"pair.txt names view {view}, but images/{view:08d}.jpg (or .png) is missing", pair_path
                    )
                if not cv2.haveImageReader(str(image)):
                    raise InputError("not an image file OpenCV can read", image)
                self.cams[view] = read_cam(self.cam_path(view))
                check_depth_range(self.cams[view].depth_line, self.cam_path(view))
        warn_far_cameras({v: camera_centre(c.extrinsic) for v, c in self.cams.items()}, self.root / "cams")

    @property
    def view_ids(self) -> list[int]:
        return sorted(self.pairs)

    def cam_path(self, view: int) -> Path:
        return self.root / "cams" / f"{view:08d}_cam.txt"

    def image_path(self, view: int) -> Path | None:
        for suffix in IMAGE_SUFFIXES:
            path = self.root / "images" / f"{view:08d}{suffix}"
            if path.is_file():
                return path
        return None

    def source_views(self, ref: int, num_views: int) -> list[int]:
        """The first ``num_views - 1`` sources of ``ref``, padded by repeating the first one."""
        sources = self.pairs[ref].sources
        if not sources:
            raise InputError(f"view {ref} has no source view in pair.txt", self.root / "pair.txt")
        chosen = list(sources[: num_views - 1])
        return chosen + [sources[0]] * (num_views - 1 - len(chosen))

    def load_views(
        self,
        ref: int,
        num_views: int = 5,
        max_width: int = 1152,
        max_height: int = 864,
        num_planes: int = 192,
        interval_scale: float = 1.06,
        layout: InputLayout = ETMVSNET_LAYOUT,
        scale: InputScale = InputScale(),
    ) -> ViewSet:
        """Read ``ref`` and its sources and build the network input (DTU test preset by default)
        for a network of ``layout`` (its size multiple and stages), the images enlarged as
        ``scale`` says for the reference's size and the number of views, where the maximum size
        allows (:func:`resized_shape`)."""
        if ref not in self.pairs:
            raise InputError(f"view {ref} is not in pair.txt", self.root / "pair.txt")
        view_ids = [ref, *self.source_views(ref, num_views)]
        image_paths = []
        for view in view_ids:
            image_path = self.image_path(view)
            if image_path is None:
                raise InputError(f"the image of view {view} is gone (moved or deleted while the command ran?)",
                                 self.root / "images" / f"{view:08d}.jpg")
            image_paths.append(image_path)
        # decoding releases the GIL: the views' images are read side by side
        decoded = list(ordered_map(read_image_rgb, image_paths, min(len(image_paths), worker_count())))
        images, extrinsics, intrinsics, cams = [], [], [], []
        target: tuple[int, int] | None = None
        for view, image in zip(view_ids, decoded):
            cam = self.cams[view]
            height, width = image.shape[:2]
            if target is None:
                target = resized_shape(height, width, max_height, max_width, layout.size_multiple,
                                       scale.enlargement(height, width, len(view_ids)))
                if min(target) < 64:
                    raise InputError(
                        f"image of {width} x {height} shrinks below 64 pixels with --max-width {max_width}"
                        f" --max-height {max_height}",
                        self.image_path(view),
                    )
            new_h, new_w = target
            if (height, width) != (new_h, new_w):
                image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
            images.append(image.transpose(2, 0, 1))
            extrinsics.append(cam.extrinsic)
            intrinsics.append(scale_intrinsic(cam.intrinsic, new_w / width, new_h / height))
            cams.append(cam)
        depth_min, depth_max = depth_range(cams[0], num_planes, interval_scale)
        return ViewSet(
            view_ids=view_ids,
            images=np.ascontiguousarray(np.stack(images)),
            proj_matrices=stage_projections(np.stack(extrinsics), np.stack(intrinsics), layout.stage_scales),
            depth_min=depth_min,
            depth_max=depth_max,
            intrinsic=intrinsics[0],
            extrinsic=extrinsics[0],
            cam=cams[0],
            cam_path=self.cam_path(ref),
        )
