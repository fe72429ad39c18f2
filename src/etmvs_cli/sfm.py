"""Camera poses from a folder of photos with pycolmap: SIFT, matching, incremental mapping,
merging of partial models, undistortion to pinhole cameras.

Output layout under ``SFM_DIR``::

    database.db              features and verified matches (COLMAP database)
    models/<k>/              every model the incremental mapper produced
    sparse/                  the model kept: the largest, with the partial models merged in
    undistorted/images/      the registered images, undistorted to pinhole cameras
    undistorted/sparse/      the kept model with those pinhole cameras (COLMAP binary)
"""

from __future__ import annotations

import contextlib
import math
import re
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError, ReconstructionError
from etmvs_cli.geometry.alignment import camera_centers, rotation_angle_deg, similarity_from_poses

#: File suffixes taken for images (compared in lower case).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
MIN_IMAGES = 3
#: Tied 3D points needed to take a partial model's scale from its points.
MIN_MERGE_POINTS = 5
MATCHERS = ("auto", "exhaustive", "sequential")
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
    ``sequential_overlap`` successors in name order, for video frames) or ``auto``
    (exhaustive up to ``exhaustive_limit`` images, sequential beyond when the names are
    numbered frames). ``camera_model``: COLMAP camera model to estimate, or ``auto``: mapped
    both as ``SIMPLE_RADIAL`` and as ``SIMPLE_PINHOLE``, keeping the better model
    (:func:`map_images`). ``camera_mode``:
    ``single`` (one camera shared by all images), ``per-image``, or ``auto`` (shared when all
    images have the same size). ``intrinsics``: ``(fx, fy, cx, cy)`` in pixels of the photos, for
    a calibrated camera: one ``PINHOLE`` camera for all images, kept fixed by bundle adjustment
    (only poses and points are estimated). ``merge_models``: join partial models that share at
    least two images into the largest. ``seed``: for RANSAC and the mapper. ``num_threads``:
    -1 = all.
    """

    max_image_size: int = 1600
    max_features: int = 8192
    matcher: str = "auto"
    exhaustive_limit: int = 100
    sequential_overlap: int = 10
    camera_model: str = "auto"
    camera_mode: str = "auto"
    intrinsics: tuple[float, float, float, float] | None = None
    merge_models: bool = True
    seed: int = 0
    num_threads: int = -1
    verbose: bool = False

    def validate(self) -> None:
        if self.max_image_size < 100:
            raise InputError(f"--max-image-size must be at least 100 pixels, got {self.max_image_size}")
        if self.max_features < 100:
            raise InputError(f"--max-features must be at least 100, got {self.max_features}")
        if self.matcher not in MATCHERS:
            raise InputError(f"--matcher must be one of {', '.join(MATCHERS)}, got {self.matcher!r}")
        if self.camera_mode not in CAMERA_MODES:
            raise InputError(f"--camera-mode must be one of {', '.join(CAMERA_MODES)}, got {self.camera_mode!r}")
        if self.camera_model not in CAMERA_MODELS:
            raise InputError(f"--camera-model must be one of {', '.join(CAMERA_MODELS)}, got {self.camera_model!r}")
        if self.intrinsics is not None:
            if len(self.intrinsics) != 4 or not all(math.isfinite(v) and v > 0 for v in self.intrinsics):
                raise InputError(f"--intrinsics must be four positive numbers fx,fy,cx,cy, got {self.intrinsics}")
            if self.camera_model != "auto" or self.camera_mode == "per-image":
                raise InputError("--intrinsics sets one shared PINHOLE camera; drop --camera-model / --camera-mode")
        if self.sequential_overlap < 1:
            raise InputError(f"sequential overlap must be at least 1, got {self.sequential_overlap}")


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


def looks_like_video(names: list[str]) -> bool:
    """Whether file names are numbered frames: one shared prefix and suffix around a number
    that grows by small steps (``frame_0001.jpg``, ``frame_0002.jpg``, ...)."""
    parts = [re.fullmatch(r"(.*?)(\d+)(\D*)", Path(n).stem + Path(n).suffix) for n in names]
    if len(names) < 2 or any(p is None for p in parts):
        return False
    if len({(p.group(1), p.group(3)) for p in parts}) != 1:
        return False
    numbers = sorted(int(p.group(2)) for p in parts)
    steps = np.diff(numbers)
    return bool(len(steps) and steps.min() > 0 and np.median(steps) <= 10)


def choose_matcher(options: SfmOptions, names: list[str]) -> str:
    """``exhaustive`` or ``sequential`` for ``options.matcher`` and these image names."""
    if options.matcher != "auto":
        return options.matcher
    if len(names) <= options.exhaustive_limit or not looks_like_video(names):
        return "exhaustive"
    return "sequential"


@dataclass
class SfmResult:
    """What :func:`run_sfm` produced.

    ``images``: the readable input images; ``registered``/``left_out``: names; ``points``: sparse
    points of the kept model; ``models``: how many models the mapper made and ``merged`` how
    many of them were joined into the kept one; ``matcher`` and ``camera_model`` used;
    ``focal_lengths`` of the kept model's cameras; ``model_dir``/``image_dir``: the undistorted
    pinhole model and images; ``seconds``: per step.
    """

    images: list[str]
    registered: list[str]
    left_out: list[str]
    points: int
    models: int
    merged: int
    matcher: str
    camera_model: str
    focal_lengths: list[float]
    model_dir: Path
    image_dir: Path
    unreadable: list[str] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "images": len(self.images),
            "registered": len(self.registered),
            "left_out": self.left_out,
            "unreadable": self.unreadable,
            "sparse_points": self.points,
            "models": self.models,
            "merged": self.merged,
            "matcher": self.matcher,
            "camera_model": self.camera_model,
            "focal_lengths": [round(f, 3) for f in self.focal_lengths],
            "seconds": {k: round(v, 3) for k, v in self.seconds.items()},
        }


@contextlib.contextmanager
def colmap_logging(verbose: bool) -> Iterator[None]:
    """Silence COLMAP's INFO/WARNING log lines inside the block unless ``verbose``."""
    import pycolmap

    previous = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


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


def _mapping_options(options: SfmOptions):
    import pycolmap

    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = options.num_threads
    mapping.random_seed = options.seed
    mapping.min_model_size = MIN_IMAGES
    # Small object captures give few matches per pair; these thresholds let the mapper start
    # and grow on them (COLMAP's defaults are 100 and 30 inliers, 0.25 ratio, 16 degrees).
    mapping.mapper.init_min_num_inliers = 30
    mapping.mapper.abs_pose_min_num_inliers = 12
    mapping.mapper.abs_pose_min_inlier_ratio = 0.1
    mapping.mapper.init_min_tri_angle = 8.0
    mapping.triangulation.ignore_two_view_tracks = False
    if options.intrinsics is not None:  # a calibrated camera: bundle adjustment keeps it
        mapping.ba_refine_focal_length = False
        mapping.ba_refine_principal_point = False
        mapping.ba_refine_extra_params = False
    return mapping


def _camera_mode(options: SfmOptions, folder: ImageFolder):
    import pycolmap

    if options.camera_mode == "single" or options.intrinsics is not None:
        return pycolmap.CameraMode.SINGLE
    if options.camera_mode == "per-image":
        return pycolmap.CameraMode.PER_IMAGE
    same_size = len({folder.sizes[n] for n in folder.names}) == 1
    return pycolmap.CameraMode.SINGLE if same_size else pycolmap.CameraMode.PER_IMAGE


def _first_camera_model(options: SfmOptions) -> str:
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
    reader.camera_model = _first_camera_model(options)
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


def incremental_models(database: Path, image_dir: Path, models_dir: Path, options: SfmOptions) -> list:
    """Run the incremental mapper; its models, largest first."""
    import pycolmap

    pycolmap.set_random_seed(options.seed)
    if models_dir.exists():
        shutil.rmtree(models_dir)
    models_dir.mkdir(parents=True)
    found = pycolmap.incremental_mapping(database, image_dir, models_dir, _mapping_options(options))
    return sorted(found.values(), key=lambda rec: rec.num_reg_images(), reverse=True)


def set_camera_model(database: Path, model_name: str) -> None:
    """Give every camera of a database ``model_name``, keeping size and focal-length prior."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        for camera in db.read_all_cameras():
            new = pycolmap.Camera.create_from_model_name(
                camera.camera_id, model_name, camera.mean_focal_length(), camera.width, camera.height
            )
            new.has_prior_focal_length = camera.has_prior_focal_length
            db.update_camera(new)
    finally:
        db.close()


def _model_quality(models: list) -> tuple[int, int]:
    """``(registered images, observations)`` of the largest model: how much of the data it explains."""
    if not models:
        return 0, 0
    return models[0].num_reg_images(), models[0].compute_num_observations()


def map_images(database: Path, folder: ImageFolder, sfm_dir: Path, options: SfmOptions) -> tuple[list, str]:
    """Incremental mapping with the chosen camera model; ``(models largest first, model name)``.

    With ``camera_model="auto"`` the mapper runs twice on the same features and matches, with
    ``SIMPLE_RADIAL`` and with ``SIMPLE_PINHOLE`` cameras, and the run whose largest model
    registers more images, then explains more image observations, wins. (With narrow lenses the
    distortion parameter can absorb a wrong focal length and lead the radial run into a
    consistent-looking but wrong model with few points.)
    """
    first = _first_camera_model(options)
    models = incremental_models(database, folder.root, sfm_dir / "models", options)
    if options.camera_model != "auto" or options.intrinsics is not None:
        return models, first
    retry_db = sfm_dir / "database_pinhole.db"
    shutil.copyfile(database, retry_db)
    set_camera_model(retry_db, AUTO_SECOND_MODEL)
    retry = incremental_models(retry_db, folder.root, sfm_dir / "models_pinhole", options)
    if _model_quality(retry) > _model_quality(models):
        shutil.move(retry_db, database)
        shutil.rmtree(sfm_dir / "models")
        shutil.move(sfm_dir / "models_pinhole", sfm_dir / "models")
        return retry, AUTO_SECOND_MODEL
    retry_db.unlink()
    shutil.rmtree(sfm_dir / "models_pinhole")
    return models, first


def _poses(reconstruction) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Image id -> world-to-camera (R (3, 3), t (3,)) for the registered images."""
    poses = {}
    for image_id in reconstruction.reg_image_ids():
        matrix = reconstruction.images[image_id].cam_from_world().matrix()
        poses[image_id] = (matrix[:, :3].copy(), matrix[:, 3].copy())
    return poses


def _point_ids(image) -> np.ndarray:
    """(num_points2D,) int64: the 3D point id of each feature of a pycolmap image, -1 where none."""
    return np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], dtype=np.int64)


def tied_points(base, other, database: Path) -> tuple[np.ndarray, np.ndarray]:
    """3D points of ``other`` (N, 3) and of ``base`` (N, 3) that belong together.

    Two points are tied when one image feature observes both (an image registered in both
    models) or when a verified match of the database joins a feature of a ``base`` image
    observing one to a feature of an ``other`` image observing the other.
    """
    import pycolmap

    ids_base = {i: _point_ids(base.images[i]) for i in base.reg_image_ids()}
    ids_other = {i: _point_ids(other.images[i]) for i in other.reg_image_ids()}
    links: set[tuple[int, int]] = set()

    def tie(point_base: np.ndarray, point_other: np.ndarray) -> None:
        keep = (point_base >= 0) & (point_other >= 0)
        links.update(zip(point_other[keep].tolist(), point_base[keep].tolist()))

    for image_id in set(ids_base) & set(ids_other):
        tie(ids_base[image_id], ids_other[image_id])
    db = pycolmap.Database.open(database)
    try:
        pair_ids, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    for pair_id, geometry in zip(pair_ids, geometries):
        first, second = pycolmap.pair_id_to_image_pair(pair_id)
        matches = np.asarray(geometry.inlier_matches, dtype=np.int64).reshape(-1, 2)
        for a, b, col_a, col_b in ((first, second, 0, 1), (second, first, 1, 0)):
            if a in ids_base and b in ids_other and len(matches):
                tie(ids_base[a][matches[:, col_a]], ids_other[b][matches[:, col_b]])
    if not links:
        return np.zeros((0, 3)), np.zeros((0, 3))
    src = np.array([other.points3D[o].xyz for o, _ in sorted(links)], dtype=np.float64)
    dst = np.array([base.points3D[b].xyz for _, b in sorted(links)], dtype=np.float64)
    return src, dst


def merge_into(base, other, database: Path, max_rotation_deg: float = 5.0, max_error: float = 0.05):
    """Poses of ``other``'s images expressed in ``base``'s world, or ``None`` if they cannot be.

    The models must share at least one registered image. The similarity takes its rotation and
    translation from shared cameras (:func:`similarity_from_poses`) and its scale from the 3D
    points tied between the models (:func:`tied_points`): the median ratio of their distances to
    the shared cameras' mean centre; with fewer than ``MIN_MERGE_POINTS`` tied points, from the
    spread of two or more shared cameras. A fit is accepted when the cameras it used land within
    ``max_rotation_deg`` of their orientation and ``max_error`` of their centre in ``base``, and
    the tied points within ``max_error`` of their partners (median), relative to the spread of
    ``base``'s cameras. All shared cameras are tried first, then each one alone, since a camera
    at the weak end of a partial model can be off. Returns image id -> (R, t) for the images of
    ``other`` not in ``base``.
    """
    base_poses, other_poses = _poses(base), _poses(other)
    shared = sorted(set(base_poses) & set(other_poses))
    if not shared:
        return None
    src, dst = tied_points(base, other, database)
    all_centers = camera_centers(np.array([r for r, _ in base_poses.values()]),
                                 np.array([t for _, t in base_poses.values()]))
    size = max(float(np.linalg.norm(all_centers - all_centers.mean(axis=0), axis=1).mean()), 1e-12)
    subsets = [shared] + ([[i] for i in shared] if len(shared) > 1 else [])
    for subset in subsets:
        rot_base = np.array([base_poses[i][0] for i in subset])
        rot_other = np.array([other_poses[i][0] for i in subset])
        cen_base = camera_centers(rot_base, np.array([base_poses[i][1] for i in subset]))
        cen_other = camera_centers(rot_other, np.array([other_poses[i][1] for i in subset]))
        scale = None
        if len(src) >= MIN_MERGE_POINTS:
            dist_src = np.linalg.norm(src - cen_other.mean(axis=0), axis=1)
            dist_dst = np.linalg.norm(dst - cen_base.mean(axis=0), axis=1)
            ok = dist_src > 0
            scale = float(np.median(dist_dst[ok] / dist_src[ok])) if ok.any() else None
        try:
            sim = similarity_from_poses(rot_other, cen_other, rot_base, cen_base, scale=scale)
        except ValueError:
            continue
        rot_err = rotation_angle_deg(np.swapaxes(rot_base, 1, 2) @ (rot_other @ sim.rotation.T))
        cen_err = np.linalg.norm(sim.apply(cen_other) - cen_base, axis=1) / size
        if rot_err.max() > max_rotation_deg or cen_err.max() > max_error:
            continue
        if len(src) >= MIN_MERGE_POINTS and np.median(np.linalg.norm(sim.apply(src) - dst, axis=1)) / size > max_error:
            continue
        return {i: sim.transform_pose(*pose) for i, pose in other_poses.items() if i not in base_poses}
    return None


def merge_models(models: list, database: Path, image_dir: Path, out_dir: Path, options: SfmOptions):
    """The largest model with every partial model that can be placed in it (:func:`merge_into`)
    joined in, one at a time; after each join the points are triangulated again from the
    database, and the result is finally refined by the mapper (bundle adjustment, and a last
    chance for the images still outside).

    Returns ``(reconstruction, number of models joined)``; the largest model itself when none fits.
    """
    import pycolmap

    current, rest, joined = models[0], list(models[1:]), 0
    if out_dir.exists():
        shutil.rmtree(out_dir)
    while rest:
        placed, other = None, None
        for other in rest:
            placed = merge_into(current, other, database)
            if placed:
                break
        if not placed:
            break
        rest.remove(other)
        poses = _poses(current)
        cameras = {i: current.cameras[current.images[i].camera_id] for i in poses}
        names = {i: current.images[i].name for i in poses}
        for image_id, pose in placed.items():
            poses[image_id] = pose
            camera_id = other.images[image_id].camera_id
            owner = current if current.exists_camera(camera_id) else other
            cameras[image_id] = owner.cameras[camera_id]
            names[image_id] = other.images[image_id].name
        step_dir = out_dir / f"join{joined}"
        step_dir.mkdir(parents=True)
        current = pycolmap.triangulate_points(
            _with_poses(poses, cameras, names), database, image_dir, step_dir,
            clear_points=True, options=_mapping_options(options), refine_intrinsics=options.intrinsics is None,
        )
        current.write(step_dir)
        joined += 1
    if not joined:
        return current, 0
    refined = out_dir / "refined"
    refined.mkdir(parents=True)
    continued = pycolmap.incremental_mapping(
        database, image_dir, refined, _mapping_options(options), input_path=out_dir / f"join{joined - 1}"
    )
    if continued:
        best = max(continued.values(), key=lambda rec: rec.num_reg_images())
        if best.num_reg_images() >= current.num_reg_images():
            current = best
    return current, joined


def _with_poses(poses: dict, cameras: dict, names: dict):
    """A fresh reconstruction holding only cameras and posed images (trivial rigs and frames).

    ``poses``: image id -> world-to-camera (R, t); ``cameras``: image id -> pycolmap camera;
    ``names``: image id -> file name.
    """
    import pycolmap

    rec = pycolmap.Reconstruction()
    for camera in cameras.values():
        if not rec.exists_camera(camera.camera_id):
            rec.add_camera_with_trivial_rig(camera)
    for image_id, (rotation, translation) in sorted(poses.items()):
        image = pycolmap.Image(name=names[image_id], camera_id=cameras[image_id].camera_id, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), translation))
    return rec


def undistort(model_dir: Path, image_dir: Path, out_dir: Path, num_threads: int = -1) -> None:
    """pycolmap's undistortion of a model and its images to pinhole cameras in ``out_dir``
    (``images/``, ``sparse/``)."""
    import pycolmap

    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    pycolmap.undistort_images(out_dir, model_dir, image_dir, num_threads=num_threads)


@contextlib.contextmanager
def _pycolmap_errors(seconds: dict[str, float]) -> Iterator[None]:
    """Turn an error raised inside pycolmap into a :class:`ReconstructionError` naming the step."""
    try:
        yield
    except (ValueError, RuntimeError) as exc:
        step = next(reversed(seconds), "start")
        first_line = (str(exc).strip().splitlines() or [exc.__class__.__name__])[0]
        raise ReconstructionError(f"structure from motion failed during {step}: {first_line}") from exc


def run_sfm(
    image_dir: str | Path,
    sfm_dir: str | Path,
    options: SfmOptions | None = None,
    on_step: Callable[[str], None] | None = None,
    folder: ImageFolder | None = None,
) -> SfmResult:
    """Poses for the photos of ``image_dir``, written under ``sfm_dir`` (see the module doc).

    ``on_step(name)`` is called as each step begins (``features``, ``matching``, ``mapping``,
    ``merging``, ``undistortion``). Raises :class:`InputError` for unusable input and
    :class:`ReconstructionError` when fewer than 3 images register.
    """
    options = options or SfmOptions()
    options.validate()
    folder = folder or scan_images(image_dir)
    sfm_dir = Path(sfm_dir)
    database = sfm_dir / "database.db"
    matcher = choose_matcher(options, folder.names)
    seconds: dict[str, float] = {}

    def step(name: str) -> None:
        if on_step is not None:
            on_step(name)
        seconds[name] = time.perf_counter()

    def done(name: str) -> None:
        seconds[name] = time.perf_counter() - seconds[name]

    with colmap_logging(options.verbose), _pycolmap_errors(seconds):
        step("features")
        extract_features(folder, database, options)
        done("features")
        step("matching")
        match(database, options, matcher)
        done("matching")
        step("mapping")
        models, camera_model = map_images(database, folder, sfm_dir, options)
        done("mapping")
        if not models or models[0].num_reg_images() < MIN_IMAGES:
            best = models[0].num_reg_images() if models else 0
            raise ReconstructionError(
                f"structure from motion registered {best} of {len(folder.names)} images: the photos do not "
                "overlap enough or show too little texture; take more photos, each overlapping its "
                "neighbours by about two thirds, or try a larger --max-image-size"
            )
        step("merging")
        kept, joined = models[0], 0
        if options.merge_models and len(models) > 1:
            kept, joined = merge_models(models, database, folder.root, sfm_dir / "merged", options)
        sparse = sfm_dir / "sparse"
        if sparse.exists():
            shutil.rmtree(sparse)
        sparse.mkdir(parents=True)
        kept.write(sparse)
        done("merging")
        step("undistortion")
        undistort(sparse, folder.root, sfm_dir / "undistorted", options.num_threads)
        done("undistortion")
    registered = sorted(kept.images[i].name for i in kept.reg_image_ids())
    return SfmResult(
        images=folder.names,
        registered=registered,
        left_out=sorted(set(folder.names) - set(registered)),
        points=int(kept.num_points3D()),
        models=len(models),
        merged=joined,
        matcher=matcher,
        camera_model=camera_model,
        focal_lengths=[float(c.mean_focal_length()) for c in kept.cameras.values()],
        model_dir=sfm_dir / "undistorted" / "sparse",
        image_dir=sfm_dir / "undistorted" / "images",
        unreadable=folder.unreadable,
        seconds=seconds,
    )
