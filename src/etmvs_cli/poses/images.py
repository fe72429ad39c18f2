"""The photo folder: which files are images, which decode, and their sizes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2

from etmvs_cli.errors import InputError

#: File suffixes taken for images (compared in lower case).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
MIN_IMAGES = 3


@dataclass
class ImageFolder:
    """The images of a folder: readable ``names`` (sorted) with their ``sizes`` ``(width, height)``,
    the ``unreadable`` ones and how many other files were ``ignored``."""

    root: Path
    names: list[str]
    sizes: dict[str, tuple[int, int]]
    unreadable: list[str] = field(default_factory=list)
    ignored: int = 0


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
    names, sizes, unreadable = [], {}, []
    for path in candidates:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None or image.size == 0:
            unreadable.append(path.name)
            continue
        names.append(path.name)
        sizes[path.name] = (int(image.shape[1]), int(image.shape[0]))
    if len(names) < min_images:
        bad = f" ({len(unreadable)} more could not be read: {', '.join(unreadable[:3])})" if unreadable else ""
        raise InputError(
            f"only {len(names)} readable image(s){bad}; structure from motion needs at least {min_images} "
            "photos of the same object that overlap (20-60 recommended)",
            root,
        )
    return ImageFolder(root, names, sizes, unreadable, len(files) - len(candidates))
