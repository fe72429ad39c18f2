"""Surface textures cut from real photographs.

Procedural textures have natural-image statistics but not natural-image content: no bark, no
brick, no printed text, no JPEG blocks, no out-of-focus patches. A photographic texture is a
random crop of a photo (any scale the photo allows), flipped or turned, with its colour and
exposure changed, sometimes blurred, recompressed as a JPEG and given sensor noise, so that
the network sees the statistics of the photographs it will be used on.

Sources are image files: any folder of photos (``--texture-dir``) or the word
``scikit-image``, which names the photographs that scikit-image ships in ``skimage/data``
under public-domain or CC0 terms (:data:`SCIKIT_IMAGE_PHOTOS`). Images that come with depth or
disparity ground truth (scikit-image's ``motorcycle_*`` stereo pair) are never among them:
those are for evaluation only.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError

#: The word that names scikit-image's bundled photographs as a texture source.
SCIKIT_IMAGE_SOURCE = "scikit-image"
#: scikit-image's bundled photographs used as textures, and their terms (from the docstrings
#: of ``skimage.data``). Line drawings, microscopy, text pages and the stereo pair with
#: ground-truth disparity are left out.
SCIKIT_IMAGE_PHOTOS = {
    "astronaut.png": "public domain (NASA)",
    "brick.png": "CC0 (CC0Textures, Bricks25)",
    "camera.png": "CC0 (Lav Varshney)",
    "chelsea.png": "CC0 (Stefan van der Walt)",
    "coffee.png": "CC0 (Rachel Michetti)",
    "coins.png": "no known copyright restrictions (Brooklyn Museum collection)",
    "grass.png": "CC0 (CC0Textures)",
    "gravel.png": "CC0 (CC0Textures, Gravel04)",
    "rocket.jpg": "public domain (SpaceX)",
}
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
#: Files whose shorter side is below this many pixels are too small to crop textures from.
MIN_PHOTO_SIDE = 64


def scikit_image_photos() -> list[Path]:
    """Paths of :data:`SCIKIT_IMAGE_PHOTOS` in the installed scikit-image (not imported)."""
    spec = importlib.util.find_spec("skimage")
    if spec is None or spec.origin is None:
        raise InputError(f"texture source {SCIKIT_IMAGE_SOURCE!r} needs scikit-image: pip install scikit-image")
    folder = Path(spec.origin).parent / "data"
    found = [folder / name for name in SCIKIT_IMAGE_PHOTOS if (folder / name).is_file()]
    if not found:
        raise InputError("the installed scikit-image ships none of its sample photographs", folder)
    return found


def find_photos(sources: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """Every image file of ``sources`` (folders, searched recursively, single files, or
    :data:`SCIKIT_IMAGE_SOURCE`), sorted, as strings (picklable for the render workers)."""
    found: list[Path] = []
    for source in sources:
        if source == SCIKIT_IMAGE_SOURCE:
            found += scikit_image_photos()
            continue
        path = Path(source)
        if path.is_file():
            found.append(path)
        elif path.is_dir():
            images = sorted(p for p in path.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
            if not images:
                raise InputError("--texture-dir holds no images (jpg, png, tif, bmp, webp)", path)
            found += images
        else:
            raise InputError("--texture-dir: no such file or folder", path)
    return tuple(str(p) for p in found)


def read_photo(path: str, longest: int = 1024) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1], shrunk so that its longer side is at most ``longest``."""
    pixels = cv2.imread(path, cv2.IMREAD_COLOR)
    if pixels is None or min(pixels.shape[:2]) < MIN_PHOTO_SIDE:
        raise InputError(f"cannot read a texture photo of at least {MIN_PHOTO_SIDE} x {MIN_PHOTO_SIDE} pixels", path)
    scale = longest / max(pixels.shape[:2])
    if scale < 1.0:
        pixels = cv2.resize(pixels, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return pixels[..., ::-1].astype(np.float32) / 255.0


def _recompress(image: np.ndarray, quality: int) -> np.ndarray:
    """``image`` (H, W, 3) in [0, 1] through a JPEG of ``quality``: block and ringing artefacts."""
    ok, data = cv2.imencode(".jpg", np.round(image * 255.0).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(data, cv2.IMREAD_COLOR).astype(np.float32) / 255.0 if ok else image


def photo_texture(rng: np.random.Generator, photos: tuple[str, ...], size: int, weak: bool = False) -> np.ndarray:
    """(size, size, 3) float32 albedo in [0.02, 0.98] cut from one of ``photos``.

    A square crop of a random side between ``size / 2`` and the photo's shorter side (so the
    texture's scale varies by up to the photo's size over ``size``), resized to ``size``,
    flipped and turned, then: per-channel gains and a saturation change (grey photos get a
    tint), an exposure curve, a Gaussian blur (a third of the time), a JPEG recompression at
    quality 30-90 (half of the time) and sensor noise. ``weak`` squeezes the contrast to
    5-30 %, as for the weak procedural textures.
    """
    photo = read_photo(photos[int(rng.integers(len(photos)))])
    height, width = photo.shape[:2]
    shorter = min(height, width)
    side = int(round(rng.uniform(min(size / 2, shorter), shorter)))
    top, left = int(rng.integers(0, height - side + 1)), int(rng.integers(0, width - side + 1))
    crop = photo[top:top + side, left:left + side]
    texture = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA if side > size else cv2.INTER_LINEAR)
    texture = np.rot90(texture, int(rng.integers(4)))
    if rng.random() < 0.5:
        texture = texture[:, ::-1]
    texture = np.ascontiguousarray(texture)

    grey = texture.mean(axis=2, keepdims=True)
    colourless = float(np.abs(texture - grey).mean()) < 0.01
    saturation = rng.uniform(0.6, 1.4) if not colourless else 0.0
    texture = grey + saturation * (texture - grey)
    tint = rng.uniform(0.5, 1.1, 3) if colourless else np.exp(rng.normal(0.0, 0.12, 3))
    texture = np.clip(texture * tint, 0.0, 1.0) ** np.exp(rng.normal(0.0, 0.25))
    if weak:
        mean = texture.mean(axis=(0, 1), keepdims=True)
        texture = mean + rng.uniform(0.05, 0.3) * (texture - mean)
    if rng.random() < 1 / 3:
        texture = cv2.GaussianBlur(texture, (0, 0), rng.uniform(0.5, 2.0))
    if rng.random() < 0.5:
        texture = _recompress(np.clip(texture, 0.0, 1.0), int(rng.integers(30, 91)))
    texture = texture + rng.normal(0.0, rng.uniform(0.0, 0.02), texture.shape)
    return np.clip(texture, 0.02, 0.98).astype(np.float32)
