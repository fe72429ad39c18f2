"""Middlebury 2005 rectified stereo pairs with ground-truth disparity, as MVSNet-layout scenes.

A pair folder holds ``view1.png``, ``view5.png`` (third size, rectified: the cameras differ by a
translation along x), ``disp1.png`` and ``disp5.png`` (8-bit disparities of each view, 0 =
unknown) and ``dmin.txt`` (the disparity offset of the crop). The stored disparities and ``dmin`` are in full-size pixels
(Scharstein and Pal, CVPR 2007; Hirschmueller and Scharstein, CVPR 2007), so at third size a
pixel of view 1 at ``x`` is seen in view 5 at ``x - value / 3`` (one of view 5 in view 1 at
``x + value / 3``), and its depth is
``FOCAL_FULL * BASELINE_MM / (value + dmin)`` millimetres. Warping view 5 into view 1 with that
disparity leaves the smallest photometric error (Art: 11.7 grey levels, against 45.0 with none
and 13.6 / 14.6 one pixel either side), which is how the reading was checked.

The scene: ``images/00000000.png`` (view 1) and ``00000001.png`` (view 5), their cams (focal
``FOCAL_FULL / 3``, principal point at the image centre, view 5's moved by ``dmin / 3`` so that
the crop's offset holds, view 5 at ``+BASELINE_MM`` along x), a pair file, and
``depth_gt/00000000.npy`` and ``00000001.npy`` (float32 millimetres, 0 where unknown), so that
``etmvs train`` reads it as it reads any MVSNet scene with depth. Both cams carry the depth range
of the known depths of both views, widened by :data:`RANGE_MARGIN` either way.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path, write_failed
from etmvs_cli.io.mvsnet import CamFile, PairEntry, write_cam, write_pair

#: Full-size focal length in pixels and baseline of the Middlebury 2005 rig.
FOCAL_FULL = 3740.0
BASELINE_MM = 160.0
#: The third-size images' scale of the stored disparities.
DISPARITY_SCALE = 3.0
#: The depth range is that of the 1st to 99th percentile of the known depths, times this either way.
RANGE_MARGIN = 1.1
NUM_PLANES = 192


def read_pair_folder(folder: Path) -> tuple[list[np.ndarray], list[np.ndarray], float]:
    """``(images, disparities, dmin)``: views 1 and 5 as (H, W, 3) uint8 BGR, their (H, W) stored
    disparities (float32, 0 = unknown) and the offset; :class:`InputError` naming the file at
    fault."""
    images, disparities = [], []
    for view in (1, 5):
        image = cv2.imread(str(folder / f"view{view}.png"), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError("cannot read image (missing, truncated or not an image)", folder / f"view{view}.png")
        disparity = cv2.imread(str(folder / f"disp{view}.png"), cv2.IMREAD_UNCHANGED)
        if disparity is None or disparity.ndim != 2 or disparity.shape != image.shape[:2]:
            raise InputError(f"expected an 8-bit disparity map of view{view}'s size", folder / f"disp{view}.png")
        images.append(image)
        disparities.append(disparity.astype(np.float32))
    try:
        dmin = float((folder / "dmin.txt").read_text().split()[0])
    except (OSError, IndexError, ValueError):
        raise InputError("expected the disparity offset, one number", folder / "dmin.txt") from None
    return images, disparities, dmin


def pair_depth(disparity: np.ndarray, dmin: float) -> np.ndarray:
    """(H, W) float32 depth in millimetres of the stored disparities, 0 where unknown."""
    known = disparity > 0
    depth = np.zeros_like(disparity, dtype=np.float32)
    depth[known] = FOCAL_FULL * BASELINE_MM / (disparity[known] + dmin)
    return depth


def write_pair_scene(folder: str | Path, out_dir: str | Path) -> Path:
    """The pair in ``folder`` as an MVSNet-layout scene with ``depth_gt/`` in ``out_dir``."""
    folder, out_dir = Path(folder), Path(out_dir)
    images, disparities, dmin = read_pair_folder(folder)
    depths = [pair_depth(disparity, dmin) for disparity in disparities]
    known = np.concatenate([depth[depth > 0] for depth in depths])
    if known.size == 0:
        raise InputError("the disparity maps hold no known pixel", folder / "disp1.png")
    near, far = np.percentile(known, [1, 99])
    depth_min, depth_max = float(near / RANGE_MARGIN), float(far * RANGE_MARGIN)
    height, width = disparities[0].shape
    focal = FOCAL_FULL / DISPARITY_SCALE
    for view, image in enumerate(images):
        target = out_dir / "images" / f"{view:08d}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as tmp:
            if not cv2.imwrite(str(tmp), image):
                raise write_failed(target)
        intrinsic = np.array([[focal, 0.0, (width - 1) / 2 + view * dmin / DISPARITY_SCALE],
                              [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
        extrinsic = np.eye(4)
        extrinsic[0, 3] = -BASELINE_MM * view
        interval = (depth_max - depth_min) / NUM_PLANES
        write_cam(out_dir / "cams" / f"{view:08d}_cam.txt",
                  CamFile(extrinsic, intrinsic, depth_min, interval, NUM_PLANES, depth_max))
    write_pair(out_dir / "pair.txt", [PairEntry(0, [1], [1.0]), PairEntry(1, [0], [1.0])])
    (out_dir / "depth_gt").mkdir(parents=True, exist_ok=True)
    for view, depth in enumerate(depths):
        with atomic_path(out_dir / "depth_gt" / f"{view:08d}.npy") as tmp:
            with open(tmp, "wb") as handle:
                np.save(handle, depth)
    return out_dir
