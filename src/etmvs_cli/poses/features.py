"""SIFT extraction and matching of chosen image pairs into a COLMAP database (pycolmap)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.poses.images import ImageFolder
from etmvs_cli.poses.options import AUTO_FIRST_MODEL, KNOWN_INTRINSICS_MODEL, SfmOptions
from etmvs_cli.poses.pairs import Pair


#: SIFT's peak threshold for weakly textured photos, below COLMAP's 1/150 (:func:`extract_features`).
WEAK_TEXTURE_PEAK_THRESHOLD = 0.002
#: Fewer features than this in the median photo at COLMAP's peak threshold mark a weakly textured set.
WEAK_TEXTURE_FEATURES = 1500


def _extraction_options(options: SfmOptions, peak_threshold: float | None = None):
    import pycolmap

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_image_size
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_features
    if peak_threshold is not None:
        extraction.sift.peak_threshold = peak_threshold
    return extraction


def median_features(database: Path) -> float:
    """The median number of features per image in ``database``."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        counts = [db.num_keypoints_for_image(image.image_id) for image in db.read_all_images()]
    finally:
        db.close()
    return float(np.median(counts)) if counts else 0.0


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


def extract_features(folder: ImageFolder, database: Path, options: SfmOptions, mask_dir: Path | None = None) -> str:
    """Import the images into a fresh COLMAP database and extract SIFT features; with
    ``mask_dir`` (COLMAP's ``NAME.png`` masks of the photos as stored there), none in masked pixels.

    Features are extracted at COLMAP's peak threshold (1/150); where the median photo then has
    fewer than :data:`WEAK_TEXTURE_FEATURES` (a weakly textured object: a plaster figure, a
    painted wall), they are extracted again at :data:`WEAK_TEXTURE_PEAK_THRESHOLD`, which finds
    the faint ones too. Textured scenes reach the per-image cap at the default threshold, and the
    lower one would only cost time (a third more extraction and matching on 6 MP photos) for
    weaker features. Returns ``"default"`` or ``"weak texture"``: the threshold kept.
    """
    _extract(folder, database, options, mask_dir, None)
    if median_features(database) >= WEAK_TEXTURE_FEATURES:
        return "default"
    _extract(folder, database, options, mask_dir, WEAK_TEXTURE_PEAK_THRESHOLD)
    return "weak texture"


def _extract(folder: ImageFolder, database: Path, options: SfmOptions, mask_dir: Path | None,
             peak_threshold: float | None) -> None:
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
    # Each image gets a camera of its own here: COLMAP verifies the pairs of images that share a
    # camera at about twice the cost and keeps fewer of them (castle-P19: 36 s and 139 pairs
    # instead of 16 s and 149), so the groups share their camera only after matching
    # (:func:`share_cameras`). Extraction imports the images as it reads them (one decoding of
    # each photo; importing first costs another, 1.9 s for 19 photos of 6 MP), but its threads
    # write them in the order they finish: :func:`renumber_images` then fixes the ids.
    order = [name for group in camera_groups(options, folder) for name in group]
    pycolmap.extract_features(
        database, folder.root, image_names=order, camera_mode=pycolmap.CameraMode.PER_IMAGE,
        reader_options=reader, extraction_options=_extraction_options(options, peak_threshold),
        device=pycolmap.Device.cpu,
    )
    renumber_images(database, order)


def renumber_images(database: Path, names: list[str]) -> None:
    """Rewrite ``database`` (images with a camera, rig and frame each, their keypoints and
    descriptors, no matches yet) so that image ``k`` of ``names`` has image, camera, rig and
    frame id ``k + 1``: the same ids whatever order the extraction threads finished in, so the
    mapper, which breaks its ties by id, gives the same model every run."""
    import pycolmap

    renumbered = database.with_name(database.name + ".renumbered")
    renumbered.unlink(missing_ok=True)
    source, target = pycolmap.Database.open(database), pycolmap.Database.open(renumbered)
    try:
        images = {image.name: image for image in source.read_all_images()}
        cameras = {camera.camera_id: camera for camera in source.read_all_cameras()}
        priors: dict[int, list] = {}
        for prior in source.read_all_pose_priors():
            priors.setdefault(prior.corr_data_id.id, []).append(prior)
        for new_id, name in enumerate(names, start=1):
            old = images[name]
            camera = cameras[old.camera_id]
            camera.camera_id = new_id
            target.write_camera(camera, use_camera_id=True)
            sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, new_id)
            rig = pycolmap.Rig()
            rig.rig_id = new_id
            rig.add_ref_sensor(sensor)
            target.write_rig(rig, use_rig_id=True)
            frame = pycolmap.Frame()
            frame.frame_id, frame.rig_id = new_id, new_id
            frame.add_data_id(pycolmap.data_t(sensor, new_id))
            target.write_frame(frame, use_frame_id=True)
            image = pycolmap.Image(name=name, camera_id=new_id, image_id=new_id)
            image.frame_id = new_id
            target.write_image(image, use_image_id=True)
            target.write_keypoints(new_id, source.read_keypoints(old.image_id))
            target.write_descriptors(new_id, source.read_descriptors(old.image_id))
            for prior in priors.get(old.image_id, []):
                prior.corr_data_id = pycolmap.data_t(sensor, new_id)
                target.write_pose_prior(prior)
    finally:
        source.close()
        target.close()
    renumbered.replace(database)


def share_cameras(database: Path, groups: list[list[str]]) -> None:
    """Give the images of each group (names) the camera of the group's first image, in the
    database's images and frames (each image's frame then belongs to that camera's rig). The
    cameras and rigs no image uses any more stay in the database, unused."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        images = {image.name: image for image in db.read_all_images()}
        frames = {frame.frame_id: frame for frame in db.read_all_frames()}
        rigs = {rig.ref_sensor_id.id: rig for rig in db.read_all_rigs()}
        changed = []
        for group in groups:
            camera_id = images[group[0]].camera_id
            sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id)
            for name in group[1:]:
                image = images[name]
                frame = frames[image.frame_id]
                frame.rig_id = rigs[camera_id].rig_id
                frame.clear_data_ids()
                frame.add_data_id(pycolmap.data_t(sensor, image.image_id))
                image.camera_id = camera_id
                changed.append((frame, image))
        for frame, _ in changed:  # the frames first: an image must be in its frame
            db.update_frame(frame)
        for _, image in changed:
            db.update_image(image)
    finally:
        db.close()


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
