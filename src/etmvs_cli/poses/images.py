"""The photo folder: which files are images, which decode, their sizes and EXIF orientation.

One convention holds for the whole pipeline: a camera describes the pixels **as stored** in the
image file it belongs to, and every reader takes them so (pycolmap does; OpenCV readers pass
``cv2.IMREAD_IGNORE_ORIENTATION``). Photos whose EXIF orientation tag asks for a rotation or a
mirror (phones write tag 6 for a portrait shot) are therefore stored upright once, before
structure from motion (:func:`upright_folder`), with the rest of their EXIF kept (the focal
length COLMAP takes as a prior). From there on, stored = upright: the poses, the depth maps, the
previews and the contact sheet all show the photos as the user sees them.
"""

from __future__ import annotations

import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path
from etmvs_cli.run.local import worker_count

#: File suffixes taken for images (compared in lower case).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
MIN_IMAGES = 3
#: The EXIF tag that says how the stored pixels are to be turned for display (1 = as stored).
EXIF_ORIENTATION = 0x0112
#: Reading flags for pixels as stored, whatever the EXIF orientation says.
STORED_PIXELS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION


@dataclass
class ImageFolder:
    """The images of a folder: readable ``names`` (sorted) with their stored ``sizes``
    ``(width, height)`` and EXIF ``orientations`` (1-8, 1 where none is given), the
    ``unreadable`` ones and how many other files were ``ignored``."""

    root: Path
    names: list[str]
    sizes: dict[str, tuple[int, int]]
    unreadable: list[str] = field(default_factory=list)
    ignored: int = 0
    orientations: dict[str, int] = field(default_factory=dict)

    def turned(self) -> list[str]:
        """The images whose EXIF orientation asks for a rotation or a mirror."""
        return [name for name in self.names if self.orientations.get(name, 1) != 1]


def exif_orientation(path: Path) -> int:
    """The EXIF orientation tag of an image file: 1-8, 1 where it has none (or no EXIF)."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            value = image.getexif().get(EXIF_ORIENTATION, 1)
    except (OSError, ValueError, SyntaxError):
        return 1
    return int(value) if value in range(1, 9) else 1


def _stored_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` of the stored pixels, or ``None`` when the file does not decode."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None or image.size == 0:
        return None
    return int(image.shape[1]), int(image.shape[0])


def scan_images(folder: str | Path, min_images: int = MIN_IMAGES) -> ImageFolder:
    """List and check the photos of ``folder`` (not its sub-folders).

    Files without an image suffix are ignored; image files that do not decode are reported in
    ``unreadable``. Raises :class:`InputError` with what to do when the folder is missing, holds
    no image, or fewer than ``min_images`` readable ones.
    """
    root = Path(folder)
    if not root.is_dir():
        raise InputError("no such folder (give the folder that holds the photos)", root)
    files = sorted(p for p in root.iterdir() if p.is_file() and not p.name.startswith("."))
    candidates = [p for p in files if p.suffix.lower() in IMAGE_SUFFIXES]
    if not candidates:
        kinds = ", ".join(suffix[1:] for suffix in IMAGE_SUFFIXES)
        if files:
            what = f"none of its {len(files)} file(s) is an image ({kinds})"
        else:
            what = f"the folder is empty (no {kinds} file)"
        raise InputError(f"{what}; point at the folder that holds the photos", root)
    names, sizes, orientations, unreadable = [], {}, {}, []
    with ThreadPoolExecutor(max_workers=min(8, worker_count())) as pool:
        found = list(pool.map(_stored_size, candidates))
    for path, size in zip(candidates, found):
        if size is None:
            unreadable.append(path.name)
            continue
        names.append(path.name)
        sizes[path.name] = size
        orientations[path.name] = exif_orientation(path)
    if len(names) < min_images:
        bad = f" ({len(unreadable)} more could not be read: {', '.join(unreadable[:3])})" if unreadable else ""
        raise InputError(
            f"only {len(names)} readable image(s){bad}; structure from motion needs at least {min_images} "
            "photos of the same object that overlap (20-60 recommended)",
            root,
        )
    return ImageFolder(root, names, sizes, unreadable, len(files) - len(candidates), orientations)


def _write_upright(source: Path, target: Path) -> tuple[int, int]:
    """Store the photo ``source`` upright at ``target``, its EXIF kept but for the orientation
    tag; returns the upright ``(width, height)``."""
    from PIL import Image, ImageOps

    with Image.open(source) as image:
        fmt, exif = image.format, image.getexif()
        upright = ImageOps.exif_transpose(image)
    exif.pop(EXIF_ORIENTATION, None)
    options = {"quality": 95, "subsampling": 0} if fmt == "JPEG" else {}
    with atomic_path(target) as tmp:
        upright.save(tmp, format=fmt, exif=exif.tobytes(), **options)
    return upright.size


def _link_or_copy(source: Path, target: Path) -> None:
    if target.exists():
        target.unlink()
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def upright_folder(folder: ImageFolder, out_dir: str | Path, num_threads: int = -1) -> ImageFolder:
    """``folder`` itself when no photo asks to be turned; else a folder ``out_dir`` with every
    photo stored upright (see the module doc), the others linked (or copied) as they are.

    The turn itself is exact (a transpose or flip of the pixels); turned JPEGs are encoded again
    at quality 95 without chroma subsampling, which changes a pixel by about one grey level.
    """
    turned = set(folder.turned())
    if not turned:
        return folder
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    workers = worker_count(num_threads)

    def store(name: str) -> tuple[int, int]:
        if name in turned:
            return _write_upright(folder.root / name, out_dir / name)
        _link_or_copy(folder.root / name, out_dir / name)
        return folder.sizes[name]

    with ThreadPoolExecutor(max_workers=workers) as pool:
        sizes = dict(zip(folder.names, pool.map(store, folder.names)))
    return replace(folder, root=out_dir, sizes=sizes, orientations=dict.fromkeys(folder.names, 1))
