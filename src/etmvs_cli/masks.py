"""Object masks: found by name, checked, turned and undistorted with their photos, and used to
carve points and faces that fall outside the object.

A mask is a greyscale (or colour) image of its photo's size; white (grey > 127) keeps a pixel,
black leaves it out. The mask of photo ``NAME`` is ``NAME.png`` (COLMAP's convention, e.g.
``img_001.jpg.png``) or ``STEM.png`` (``img_001.png``). A mask describes its photo's pixels as
stored, and is turned with the photo by the photo's EXIF orientation (see
:mod:`etmvs_cli.poses.images`); one already sized like the upright photo is taken as it is.

How each stage uses them: feature extraction skips masked pixels (pycolmap's mask path); the
masks are undistorted with the photos (the nearest pixel through the photos' remap tables,
:mod:`etmvs_cli.poses.undistortion`);
the depth stage writes no depth where a mask is black; fusion and the mesh leave out what any
view that sees it has masked (:func:`carve`: the visual hull of the masks).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError

#: A mask pixel above this grey level keeps its photo pixel.
KEEP_ABOVE = 127


def mask_candidates(mask_dir: Path, name: str) -> list[Path]:
    """Where the mask of photo ``name`` may be: ``NAME.png``, then ``STEM.png``."""
    stem = Path(name).stem
    return [mask_dir / f"{name}.png", mask_dir / f"{stem}.png"]


def find_masks(mask_dir: str | Path, names: Iterable[str], partial: bool = False) -> dict[str, Path]:
    """Photo name -> its mask file in ``mask_dir``.

    Raises :class:`InputError` naming the folder when it is missing or holds no mask of any of
    ``names``, and naming the first photo without a mask when some have none (unless ``partial``).
    """
    mask_dir = Path(mask_dir)
    if not mask_dir.is_dir():
        raise InputError("no such mask folder (--masks takes a folder of PNG masks, one per photo)", mask_dir)
    names = list(names)
    found: dict[str, Path] = {}
    for name in names:
        path = next((p for p in mask_candidates(mask_dir, name) if p.is_file()), None)
        if path is not None:
            found[name] = path
    if not found:
        example = mask_candidates(mask_dir, names[0])[0].name if names else "NAME.png"
        raise InputError(f"no mask for any of the {len(names)} photos (a mask is named like {example})", mask_dir)
    missing = [name for name in names if name not in found]
    if missing and not partial:
        raise InputError(
            f"no mask for {len(missing)} of {len(names)} photos, first {missing[0]} (expected "
            f"{mask_candidates(mask_dir, missing[0])[0].name}); give every photo a mask, or --masks-partial",
            mask_dir,
        )
    return found


def turn_like_photo(mask: np.ndarray, orientation: int) -> np.ndarray:
    """(H, W) array turned as EXIF ``orientation`` (1-8) turns the stored pixels for display."""
    turns = {
        2: lambda m: m[:, ::-1],
        3: lambda m: m[::-1, ::-1],
        4: lambda m: m[::-1, :],
        5: lambda m: m.T,
        6: lambda m: np.rot90(m, -1),
        7: lambda m: np.rot90(m, 1)[::-1, ::-1],
        8: lambda m: np.rot90(m, 1),
    }
    turn = turns.get(int(orientation))
    return mask if turn is None else np.ascontiguousarray(turn(mask))


def _decode(path: Path) -> np.ndarray:
    """(H, W) uint8 grey pixels of the mask at ``path``, as stored; :class:`InputError` naming it
    where it does not decode."""
    grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if grey is None or grey.size == 0:
        raise InputError("cannot read mask (not an image OpenCV decodes)", path)
    return grey


def _kept(keep: np.ndarray, path: Path) -> np.ndarray:
    if not keep.any():
        raise InputError("mask keeps no pixel (all black); white marks what to keep", path)
    return keep


def read_mask(path: str | Path, stored_size: tuple[int, int], orientation: int = 1) -> np.ndarray:
    """(H, W) bool (True = keep) mask of a photo stored as ``stored_size`` ``(width, height)``,
    turned upright by the photo's EXIF ``orientation``.

    Raises :class:`InputError` naming the mask when it does not decode, has another size than
    its photo (stored or upright), or keeps no pixel.
    """
    path = Path(path)
    grey = _decode(path)
    width, height = stored_size
    turned = int(orientation) in (5, 6, 7, 8)
    upright_size = (height, width) if turned else (width, height)
    size = (grey.shape[1], grey.shape[0])
    if size == (width, height):
        keep = turn_like_photo(grey > KEEP_ABOVE, orientation)
    elif size == upright_size:
        keep = grey > KEEP_ABOVE
    else:
        raise InputError(f"mask is {size[0]} x {size[1]} but its photo is {width} x {height}", path)
    return _kept(keep, path)


def write_mask(path: str | Path, keep: np.ndarray) -> None:
    """Write a (H, W) bool mask as an 8-bit PNG (255 = keep, 0 = masked), atomically."""
    from etmvs_cli.preview import write_image

    write_image(path, np.where(np.asarray(keep, dtype=bool), np.uint8(255), np.uint8(0)))


def load_mask(path: str | Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) bool mask written by :func:`write_mask` (or any mask) for an image of ``size``
    ``(width, height)`` (None: any size); :class:`InputError` naming it for another size, an
    unreadable file or a mask that keeps nothing."""
    if size is not None:
        return read_mask(path, size)
    path = Path(path)
    return _kept(_decode(path) > KEEP_ABOVE, path)


def resize_mask(keep: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W) bool -> (height, width) bool, nearest pixel."""
    if keep.shape == (height, width):
        return keep
    return cv2.resize(keep.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST).astype(bool)


@dataclass
class MaskedView:
    """One view's mask for carving: ``intrinsic`` (3, 3) and ``extrinsic`` (4, 4, world-to-camera)
    of an image whose pixel ``(u, v)`` is ``keep[v, u]``; ``keep`` (H, W) bool.

    ``pixel_centre``: where pixel 0's centre lies in the camera's image coordinates: 0.5 for
    COLMAP cameras (the scene's), 0.0 for the depth maps' cams (pixel centres at integers).
    """

    intrinsic: np.ndarray
    extrinsic: np.ndarray
    keep: np.ndarray
    pixel_centre: float = 0.0


def seen_pixels(points: np.ndarray, intrinsic: np.ndarray, extrinsic: np.ndarray, height: int, width: int,
                pixel_centre: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where a camera (``intrinsic`` (3, 3), ``extrinsic`` (4, 4) world-to-camera, pixel 0's
    centre at ``pixel_centre``, see :class:`MaskedView`) sees ``points`` (N, 3): the indices of
    those in front of it and inside its ``height x width`` image, and their pixels' rows and
    columns, (M,) int64 each."""
    projection = intrinsic @ extrinsic[:3, :3]
    offset = intrinsic @ extrinsic[:3, 3]
    image = points @ projection.T + offset
    depth = image[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = image[:, 0] / depth
        v = image[:, 1] / depth
    if pixel_centre:
        col, row = np.floor(u), np.floor(v)
    else:
        col, row = np.floor(u + 0.5), np.floor(v + 0.5)
    index = np.flatnonzero((depth > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height))
    return index, row[index].astype(np.int64), col[index].astype(np.int64)


def carve(points: np.ndarray, views: Sequence[MaskedView], chunk: int = 1_000_000) -> np.ndarray:
    """(N,) bool: which of ``points`` (N, 3) no view has masked.

    A point is left out when some view sees it (in front of the camera, inside the image) on a
    masked pixel: the visual hull of the masks. Cost O(N x views), in chunks of ``chunk`` points.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    kept = np.ones(len(points), dtype=bool)
    for view in views:
        height, width = view.keep.shape
        for start in range(0, len(points), chunk):
            index, row, col = seen_pixels(points[start:start + chunk], view.intrinsic, view.extrinsic, height, width,
                                          view.pixel_centre)
            masked = ~view.keep[row, col]
            kept[start + index[masked]] = False
    return kept


@dataclass(frozen=True)
class MaskFile:
    """A view's mask on disk, not yet read, with its camera: ``intrinsic`` (3, 3) and
    ``extrinsic`` (4, 4) float64, and ``size`` (width, height), the depth map's."""

    view: int
    path: Path
    intrinsic: np.ndarray
    extrinsic: np.ndarray
    size: tuple[int, int]

    def load(self) -> MaskedView:
        return MaskedView(self.intrinsic, self.extrinsic, load_mask(self.path, self.size))


def depth_mask_files(depth_dir: str | Path, mask_dir: str | Path | None = None) -> list[MaskFile]:
    """The masks of a depth folder (the layout ``etmvs depth`` writes), found and checked but not
    read: for a caller that reads only those it needs (:func:`depth_mask_views` reads them all).

    ``mask_dir``: a folder of ``%08d.png`` masks at the depth maps' size; by default the depth
    folder's own ``masks/`` (written where the depth stage had masks). Views without a mask are
    left out; an empty list where there is none.
    """
    from etmvs_cli.io.mvsnet import read_cam, read_pair, read_pfm_shape

    depth_dir = Path(depth_dir)
    folder = Path(mask_dir) if mask_dir is not None else depth_dir / "masks"
    if mask_dir is not None and not folder.is_dir():
        raise InputError("no such mask folder", folder)
    if not folder.is_dir():
        return []
    masks = []
    for entry in read_pair(depth_dir / "pair.txt"):
        path = folder / f"{entry.ref:08d}.png"
        if not path.is_file():
            continue
        height, width = read_pfm_shape(depth_dir / "depth_est" / f"{entry.ref:08d}.pfm")
        cam = read_cam(depth_dir / "cams" / f"{entry.ref:08d}_cam.txt", dtype=np.float64)
        masks.append(MaskFile(entry.ref, path, cam.intrinsic, cam.extrinsic, (width, height)))
    if mask_dir is not None and not masks:
        raise InputError("no mask named like a view of the depth folder (00000000.png, ...)", folder)
    return masks


def depth_mask_views(depth_dir: str | Path, mask_dir: str | Path | None = None) -> list[MaskedView]:
    """The masks of a depth folder ready for :func:`carve` (see :func:`depth_mask_files`)."""
    return [mask.load() for mask in depth_mask_files(depth_dir, mask_dir)]


def dark_background_mask(image: np.ndarray, threshold: int = 30, grow: int = 2) -> np.ndarray:
    """(H, W) bool mask of an object photographed against a plain dark background (a turntable
    in front of black cloth): the largest region brighter than ``threshold`` (grey, 0-255), its
    holes filled, grown by ``grow`` pixels. ``image``: (H, W, 3) BGR or (H, W) grey uint8."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    count, labels, stats, _ = cv2.connectedComponentsWithStats((grey > threshold).astype(np.uint8))
    if count < 2:
        return np.zeros(grey.shape, dtype=bool)
    keep = (labels == 1 + np.argmax(stats[1:, cv2.CC_STAT_AREA])).astype(np.uint8)
    keep = cv2.morphologyEx(keep, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    outside = np.pad(1 - keep, 1, constant_values=1)
    cv2.floodFill(outside, None, (0, 0), 2)
    keep[outside[1:-1, 1:-1] == 1] = 1  # background not reached from the border: a hole
    if grow > 0:
        keep = cv2.dilate(keep, np.ones((2 * grow + 1,) * 2, np.uint8))
    return keep.astype(bool)
