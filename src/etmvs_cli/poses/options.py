"""What structure from motion takes: :class:`SfmOptions` and the choices its fields allow."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from etmvs_cli.errors import InputError

MATCHERS = ("auto", "exhaustive", "sequential", "retrieval")
MAPPERS = ("auto", "incremental", "global")
#: When guided matching runs: never, on a second pass over the images the first model leaves
#: out (``auto``), or on every pair from the start.
GUIDED = ("auto", "never", "always")
CAMERA_MODES = ("auto", "single", "per-image")
#: Camera models offered for structure from motion (COLMAP names).
CAMERA_MODELS = ("auto", "SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
#: The two camera models ``auto`` maps with (the better result is kept).
AUTO_FIRST_MODEL, AUTO_SECOND_MODEL = "SIMPLE_RADIAL", "SIMPLE_PINHOLE"
KNOWN_INTRINSICS_MODEL = "PINHOLE"  # fx, fy, cx, cy


@dataclass
class SfmOptions:
    """What ``etmvs sfm`` and the poses stage of ``etmvs reconstruct`` take.

    ``max_image_size``: longest side the features are extracted at. ``max_features``: per
    image. ``matcher``: ``exhaustive`` (every pair), ``sequential`` (each image with its
    ``sequential_overlap`` successors in name order, for video frames, and with its
    ``loop_closure`` most similar images by retrieval, which closes loops when the camera comes
    back to a place; 0: none), ``retrieval`` (each
    image with its ``retrieval_neighbours`` most similar ones) or ``auto`` (exhaustive up to
    ``2 * retrieval_neighbours + 1`` images; beyond, sequential when the names are numbered
    frames, else retrieval; :func:`etmvs_cli.poses.pairs.choose_matcher`). ``guided``: see
    :data:`GUIDED`. ``mapper``: ``incremental``, ``global`` (GLOMAP-style global SfM) or ``auto``
    (incremental up to ``global_from - 1`` images, global from there). ``camera_model``: COLMAP
    camera model to estimate, or ``auto``: ``SIMPLE_RADIAL``, and for photos without an EXIF
    focal length mapped as ``SIMPLE_PINHOLE`` too, keeping the better model
    (:func:`etmvs_cli.poses.mapping.map_images`). ``camera_mode``: ``single`` (one camera shared
    by all images), ``per-image``, or ``auto`` (one camera per image size). ``intrinsics``: ``(fx, fy, cx, cy)`` in pixels of the photos, for
    a calibrated camera: one ``PINHOLE`` camera for all images, kept fixed by bundle adjustment
    (only poses and points are estimated). ``merge_models``: join partial models that share at
    least two images into the largest. ``masks``: a folder of object masks, one per photo
    (:mod:`etmvs_cli.masks`), honoured in feature extraction and undistorted with the photos;
    ``masks_partial`` lets some photos go without one. ``georeference``: ``auto`` (the model
    turned upright, and in metres east-north-up where the photos' GPS fixes the scale), ``gps``
    (GPS required), ``none`` (the frame the mapper left); ``scale_distance``: ``(photo_a, photo_b,
    metres)``, the distance of two cameras, for a model without usable GPS
    (:mod:`etmvs_cli.poses.georeference`). ``seed``: for RANSAC and the mapper. ``num_threads``:
    -1 = all.
    """

    max_image_size: int = 1600
    max_features: int = 8192
    matcher: str = "auto"
    retrieval_neighbours: int = 30
    sequential_overlap: int = 10
    loop_closure: int = 5
    guided: str = "auto"
    mapper: str = "auto"
    global_from: int = 200
    camera_model: str = "auto"
    camera_mode: str = "auto"
    intrinsics: tuple[float, float, float, float] | None = None
    merge_models: bool = True
    masks: Path | None = None
    masks_partial: bool = False
    georeference: str = "auto"
    scale_distance: tuple[str, str, float] | None = None
    seed: int = 0
    num_threads: int = -1
    verbose: bool = False

    def validate(self) -> None:
        if self.max_image_size < 100:
            raise InputError(f"--max-image-size must be at least 100 pixels, got {self.max_image_size}")
        if self.max_features < 100:
            raise InputError(f"--max-features must be at least 100, got {self.max_features}")
        choices = (("--matcher", self.matcher, MATCHERS), ("--mapper", self.mapper, MAPPERS),
                   ("--guided", self.guided, GUIDED), ("--camera-mode", self.camera_mode, CAMERA_MODES),
                   ("--camera-model", self.camera_model, CAMERA_MODELS))
        for option, value, allowed in choices:
            if value not in allowed:
                raise InputError(f"{option} must be one of {', '.join(allowed)}, got {value!r}")
        if self.retrieval_neighbours < 1:
            raise InputError(f"--neighbours must be at least 1, got {self.retrieval_neighbours}")
        if self.intrinsics is not None:
            if len(self.intrinsics) != 4 or not all(math.isfinite(v) and v > 0 for v in self.intrinsics):
                raise InputError(f"--intrinsics must be four positive numbers fx,fy,cx,cy, got {self.intrinsics}")
            if self.camera_model != "auto" or self.camera_mode == "per-image":
                raise InputError("--intrinsics sets one shared PINHOLE camera; drop --camera-model / --camera-mode")
        from etmvs_cli.poses.georeference import GEOREFERENCE_MODES

        if self.georeference not in GEOREFERENCE_MODES:
            raise InputError(f"--georeference must be one of {', '.join(GEOREFERENCE_MODES)}, got {self.georeference!r}")
        if self.scale_distance is not None and not (len(self.scale_distance) == 3 and self.scale_distance[2] > 0):
            raise InputError(f"--scale-distance needs PHOTO_A,PHOTO_B,METRES with METRES > 0, got {self.scale_distance}")
        if self.loop_closure < 0:
            raise InputError(f"--loop-closure must be 0 or more, got {self.loop_closure}")
        if self.sequential_overlap < 1:
            raise InputError(f"sequential overlap must be at least 1, got {self.sequential_overlap}")


