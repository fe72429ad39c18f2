"""SIFT extraction and matching of chosen image pairs into a COLMAP database (pycolmap)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.poses.images import ImageFolder
from etmvs_cli.poses.options import AUTO_FIRST_MODEL, KNOWN_INTRINSICS_MODEL, SfmOptions
from etmvs_cli.poses.pairs import Pair


def _extraction_options(options: SfmOptions):
    import pycolmap

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_image_size
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_features
    # Below COLMAP's default (1/150) so that weakly textured objects still get features; the
    # per-image cap above keeps textured scenes bounded.
    extraction.sift.peak_threshold = 0.002
    return extraction


def _matching_options(options: SfmOptions):
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = options.seed
    return matching, verification


def camera_groups(options: SfmOptions, folder: ImageFolder) -> list[list[str]]:
    """The images that share one camera: all of them (``single``, or given intrinsics), each
    alone (``per-image``), or for ``auto`` those of one size (a phone's portrait and landscape
    shots get a camera each; one camera when all photos have the same size)."""
    if options.camera_mode == "single" or options.intrinsics is not None:
        return [list(folder.names)]
    if options.camera_mode == "per-image":
        return [[name] for name in folder.names]
    groups: dict[tuple[int, int], list[str]] = {}
    for name in folder.names:
        groups.setdefault(folder.sizes[name], []).append(name)
    return list(groups.values())


def first_camera_model(options: SfmOptions) -> str:
    """The camera model the images are imported with (and the only one unless ``auto``)."""
    if options.intrinsics is not None:
        return KNOWN_INTRINSICS_MODEL
    return AUTO_FIRST_MODEL if options.camera_model == "auto" else options.camera_model


def _check_intrinsics(intrinsics: tuple[float, float, float, float], folder: ImageFolder) -> None:
    sizes = {folder.sizes[n] for n in folder.names}
    if len(sizes) != 1:
        raise InputError(f"--intrinsics describe one camera, but the photos have {len(sizes)} sizes", folder.root)
    (width, height), (_, _, cx, cy) = sizes.pop(), intrinsics
    if not (cx < width and cy < height):
        raise InputError(f"--intrinsics principal point ({cx:g}, {cy:g}) lies outside the {width} x {height} photos",
                         folder.root)


def extract_features(folder: ImageFolder, database: Path, options: SfmOptions, mask_dir: Path | None = None) -> None:
    """Import the images into a fresh COLMAP database and extract SIFT features; with
    ``mask_dir`` (COLMAP's ``NAME.png`` masks of the photos as stored there), none in masked pixels."""
    import pycolmap

    if options.intrinsics is not None:
        _check_intrinsics(options.intrinsics, folder)
    database.parent.mkdir(parents=True, exist_ok=True)
    if database.exists():
        database.unlink()
    pycolmap.Database.open(database).close()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = first_camera_model(options)
    if options.intrinsics is not None:
        reader.camera_params = ",".join(repr(float(v)) for v in options.intrinsics)
    if mask_dir is not None:
        reader.mask_path = mask_dir
    # Importing first gives image ids in a fixed order (by camera, then name), whatever the
    # extraction threads do; each call makes one camera in SINGLE mode.
    for group in camera_groups(options, folder):
        mode = pycolmap.CameraMode.SINGLE if len(group) > 1 else pycolmap.CameraMode.PER_IMAGE
        pycolmap.import_images(database, folder.root, camera_mode=mode, image_names=group, options=reader)
    pycolmap.extract_features(
        database, folder.root, image_names=folder.names, reader_options=reader,
        extraction_options=_extraction_options(options), device=pycolmap.Device.cpu,
    )


def image_ids(database: Path) -> dict[str, int]:
    """Image name -> COLMAP image id in ``database``."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        return {image.name: image.image_id for image in db.read_all_images()}
    finally:
        db.close()


def read_descriptors(database: Path, names: list[str]) -> list[np.ndarray]:
    """The SIFT descriptors (N_i, 128) uint8 of each image of ``names``, in that order."""
    import pycolmap

    ids = image_ids(database)
    db = pycolmap.Database.open(database)
    try:
        return [np.asarray(db.read_descriptors(ids[name]).data, dtype=np.uint8).reshape(-1, 128) for name in names]
    finally:
        db.close()


def match_pairs(database: Path, names: list[str], pairs: list[Pair], options: SfmOptions, guided: bool,
                pair_file: Path) -> None:
    """Match and verify the image pairs ``pairs`` (indices into ``names``), replacing what the
    database holds for them. ``guided``: verification matches a second time, guided by each
    pair's two-view geometry (finds more matches, costs ~40x the time of a pair on large photos)."""
    import pycolmap

    ids = image_ids(database)
    db = pycolmap.Database.open(database)
    try:
        for i, j in pairs:
            first, second = ids[names[i]], ids[names[j]]
            if db.exists_matches(first, second):
                db.delete_matches(first, second)
            if db.exists_two_view_geometry(first, second):
                db.delete_two_view_geometry(first, second)
    finally:
        db.close()
    pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    matching, verification = _matching_options(options)
    matching.guided_matching = guided
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = pair_file
    pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                               verification_options=verification, device=pycolmap.Device.cpu)


def verified_pairs(database: Path) -> int:
    """How many image pairs of ``database`` have verified (inlier) matches."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        _, inliers = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    return int(sum(1 for count in inliers if count > 0))
