"""SIFT extraction and matching of a photo folder into a COLMAP database (pycolmap)."""

from __future__ import annotations

from pathlib import Path

from etmvs_cli.errors import InputError
from etmvs_cli.poses.images import ImageFolder
from etmvs_cli.poses.options import AUTO_FIRST_MODEL, KNOWN_INTRINSICS_MODEL, SfmOptions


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
    matching.guided_matching = True
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = options.seed
    return matching, verification


def _camera_mode(options: SfmOptions, folder: ImageFolder):
    import pycolmap

    if options.camera_mode == "single" or options.intrinsics is not None:
        return pycolmap.CameraMode.SINGLE
    if options.camera_mode == "per-image":
        return pycolmap.CameraMode.PER_IMAGE
    same_size = len({folder.sizes[n] for n in folder.names}) == 1
    return pycolmap.CameraMode.SINGLE if same_size else pycolmap.CameraMode.PER_IMAGE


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


def extract_features(folder: ImageFolder, database: Path, options: SfmOptions) -> None:
    """Import the images into a fresh COLMAP database and extract SIFT features."""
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
    mode = _camera_mode(options, folder)
    # Importing first gives image ids in name order, whatever the extraction threads do.
    pycolmap.import_images(database, folder.root, camera_mode=mode, image_names=folder.names, options=reader)
    pycolmap.extract_features(
        database, folder.root, image_names=folder.names, camera_mode=mode, reader_options=reader,
        extraction_options=_extraction_options(options), device=pycolmap.Device.cpu,
    )


def match(database: Path, options: SfmOptions, matcher: str) -> None:
    import pycolmap

    matching, verification = _matching_options(options)
    if matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(database, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
