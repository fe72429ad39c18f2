"""Incremental and global mapping (with the ``auto`` camera-model retry), growing a model after a
second matching pass, and merging of partial models."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from etmvs_cli.geometry.alignment import camera_centers, rotation_angle_deg, similarity_from_poses
from etmvs_cli.poses.images import MIN_IMAGES, ImageFolder
from etmvs_cli.poses.options import AUTO_SECOND_MODEL, SfmOptions
from etmvs_cli.poses.features import first_camera_model

#: Tied 3D points needed to take a partial model's scale from its points.
MIN_MERGE_POINTS = 5


def _mapping_options(options: SfmOptions, relaxed: bool = True):
    """The incremental mapper's options: COLMAP's thresholds, or with ``relaxed`` the lower ones
    that let it start and grow on small object captures with few matches per pair."""
    import pycolmap

    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = options.num_threads
    mapping.random_seed = options.seed
    mapping.min_model_size = MIN_IMAGES
    if relaxed:  # COLMAP's defaults are 100 and 30 inliers, 0.25 ratio, 16 degrees, two-view tracks ignored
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


def choose_mapper(options: SfmOptions, count: int) -> str:
    """``incremental`` or ``global`` for ``options.mapper`` and ``count`` images."""
    if options.mapper != "auto":
        return options.mapper
    return "global" if count >= options.global_from else "incremental"


def _global_options(options: SfmOptions):
    import pycolmap

    pipeline = pycolmap.GlobalPipelineOptions()
    pipeline.num_threads = options.num_threads
    pipeline.random_seed = options.seed
    pipeline.min_model_size = MIN_IMAGES
    pipeline.mapper.num_threads = options.num_threads
    pipeline.mapper.random_seed = options.seed
    if options.intrinsics is not None:
        adjustment = pipeline.mapper.bundle_adjustment
        adjustment.refine_focal_length = adjustment.refine_principal_point = adjustment.refine_extra_params = False
    return pipeline


def mapper_models(mapper: str, database: Path, image_dir: Path, models_dir: Path, options: SfmOptions,
                  relaxed: bool = True) -> list:
    """Run the ``incremental`` (with ``relaxed`` thresholds, :func:`_mapping_options`) or
    ``global`` mapper; its models, largest first."""
    import pycolmap

    pycolmap.set_random_seed(options.seed)
    if models_dir.exists():
        shutil.rmtree(models_dir)
    models_dir.mkdir(parents=True)
    if mapper == "global":
        found = pycolmap.global_mapping(database, image_dir, models_dir, _global_options(options))
    else:
        found = pycolmap.incremental_mapping(database, image_dir, models_dir, _mapping_options(options, relaxed))
    return sorted(found.values(), key=lambda rec: rec.num_reg_images(), reverse=True)


def continue_mapping(model, database: Path, image_dir: Path, work_dir: Path, options: SfmOptions):
    """``model`` grown by the incremental mapper from the database's matches as they are now (the
    images it left out registered where they can be); ``model`` itself if that registers no more."""
    import pycolmap

    if work_dir.exists():
        shutil.rmtree(work_dir)
    start, grown = work_dir / "start", work_dir / "grown"
    start.mkdir(parents=True)
    grown.mkdir()
    model.write(start)
    pycolmap.set_random_seed(options.seed)
    found = pycolmap.incremental_mapping(database, image_dir, grown, _mapping_options(options), input_path=start)
    best = max(found.values(), key=lambda rec: rec.num_reg_images(), default=None)
    return best if best is not None and best.num_reg_images() > model.num_reg_images() else model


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


def focal_lengths_known(database: Path) -> bool:
    """Whether every camera of ``database`` has a focal-length prior (from the photos' EXIF)."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        return all(camera.has_prior_focal_length for camera in db.read_all_cameras())
    finally:
        db.close()


def _model_quality(models: list) -> tuple[int, int]:
    """``(registered images, observations)`` of the largest model: how much of the data it explains."""
    if not models:
        return 0, 0
    return models[0].num_reg_images(), models[0].compute_num_observations()


def _registers_all(models: list, count: int) -> bool:
    return bool(models) and models[0].num_reg_images() == count


def mapped_with_thresholds(mapper: str, database: Path, folder: ImageFolder, models_dir: Path,
                           options: SfmOptions) -> tuple[list, str]:
    """The incremental mapper with COLMAP's thresholds and, where its largest model leaves photos
    out, again with the relaxed ones (:func:`_mapping_options`), keeping the run that registers
    more, then explains more; ``(models largest first, "default" or "relaxed")``. COLMAP's
    thresholds give the more accurate and faster model where every photo registers with them
    (castle-P19: docs/reconstruct.md); the relaxed ones are for weak links."""
    models = mapper_models(mapper, database, folder.root, models_dir, options, relaxed=False)
    if mapper != "incremental" or _registers_all(models, len(folder.names)):
        return models, "default"
    relaxed_dir = models_dir.with_name(models_dir.name + "_relaxed")
    relaxed = mapper_models(mapper, database, folder.root, relaxed_dir, options, relaxed=True)
    if _model_quality(relaxed) > _model_quality(models):
        shutil.rmtree(models_dir)
        shutil.move(relaxed_dir, models_dir)
        return relaxed, "relaxed"
    shutil.rmtree(relaxed_dir)
    return models, "default"


#: A radial camera whose focal length lands this far from the prior (either way) is suspect.
FOCAL_PRIOR_RATIO = 2.0
#: ... and so is one whose radial parameter is larger than this.
MAX_PLAUSIBLE_RADIAL = 0.5


def radial_model_is_suspect(models: list, count: int) -> bool:
    """Whether a ``SIMPLE_RADIAL`` mapping of ``count`` photos without a focal-length prior may
    have gone wrong: it leaves photos out, or a camera's focal length is more than
    :data:`FOCAL_PRIOR_RATIO` times off COLMAP's guess (1.2 x the image's long side), or its
    radial distortion is implausibly strong. (On the dino's narrow lens the wrong radial model
    had a focal length of 180 px for a guess of 768.)"""
    if not _registers_all(models, count):
        return True
    for camera in models[0].cameras.values():
        guess = 1.2 * max(camera.width, camera.height)
        ratio = camera.mean_focal_length() / guess
        radial = abs(float(camera.params[-1])) if camera.model.name == "SIMPLE_RADIAL" else 0.0
        if not (1 / FOCAL_PRIOR_RATIO <= ratio <= FOCAL_PRIOR_RATIO) or radial > MAX_PLAUSIBLE_RADIAL:
            return True
    return False


def map_images(database: Path, folder: ImageFolder, sfm_dir: Path, options: SfmOptions,
               mapper: str = "incremental") -> tuple[list, str, str]:
    """Mapping (``mapper``) with the chosen camera model; ``(models largest first, model name,
    thresholds)`` (see :func:`mapped_with_thresholds`).

    With ``camera_model="auto"`` and photos without an EXIF focal length, where the
    ``SIMPLE_RADIAL`` model is suspect (:func:`radial_model_is_suspect`), the mapper runs again on
    the same features and matches with ``SIMPLE_PINHOLE`` cameras, and the run whose largest
    model registers more images, then explains more image observations, wins. (Without a
    focal-length prior, with narrow lenses, the distortion parameter can absorb a wrong focal
    length and lead the radial run into a consistent-looking but wrong model with few points.)
    Photos whose EXIF gives the focal length are mapped with ``SIMPLE_RADIAL`` alone.
    """
    first = first_camera_model(options)
    models, thresholds = mapped_with_thresholds(mapper, database, folder, sfm_dir / "models", options)
    if (options.camera_model != "auto" or options.intrinsics is not None or focal_lengths_known(database)
            or not radial_model_is_suspect(models, len(folder.names))):
        return models, first, thresholds
    retry_db = sfm_dir / "database_pinhole.db"
    shutil.copyfile(database, retry_db)
    set_camera_model(retry_db, AUTO_SECOND_MODEL)
    retry, retry_thresholds = mapped_with_thresholds(mapper, retry_db, folder, sfm_dir / "models_pinhole", options)
    if _model_quality(retry) > _model_quality(models):
        shutil.move(retry_db, database)
        shutil.rmtree(sfm_dir / "models")
        shutil.move(sfm_dir / "models_pinhole", sfm_dir / "models")
        return retry, AUTO_SECOND_MODEL, retry_thresholds
    retry_db.unlink()
    shutil.rmtree(sfm_dir / "models_pinhole")
    return models, first, thresholds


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


#: A camera's principal point is freed only where at least this many registered photos share it.
MIN_IMAGES_FOR_PRINCIPAL_POINT = 8
#: ... and the freed principal point is kept only where it moves less than this share of the
#: image's width and height (a narrow lens lets it trade off against the rotations instead).
MAX_PRINCIPAL_POINT_SHIFT = 0.05


def refine_principal_points(reconstruction, options: SfmOptions):
    """``(model, record)``: a last bundle adjustment of ``reconstruction`` that refines the
    principal points too, where every camera is shared by at least
    :data:`MIN_IMAGES_FOR_PRINCIPAL_POINT` registered photos and none moves by more than
    :data:`MAX_PRINCIPAL_POINT_SHIFT` of its image; otherwise ``reconstruction`` as it was.

    COLMAP keeps the principal point at the image centre; real lenses put it some pixels off, and
    the rotations then take up the difference: on castle-P19 (the true principal point 15 and 17
    px off the centre of a 3072 x 2048 photo) freeing it takes the median rotation error from
    0.70 to 0.17 degrees and the camera centres from 11.8 to 4.0 cm (docs/reconstruct.md).
    """
    import pycolmap

    record = {"refined": False}
    if options.intrinsics is not None:
        return reconstruction, record | {"reason": "intrinsics given"}
    per_camera: dict[int, int] = {}
    for image in reconstruction.images.values():
        if image.has_pose:
            per_camera[image.camera_id] = per_camera.get(image.camera_id, 0) + 1
    if min(per_camera.values(), default=0) < MIN_IMAGES_FOR_PRINCIPAL_POINT:
        return reconstruction, record | {"reason": f"a camera is shared by fewer than {MIN_IMAGES_FOR_PRINCIPAL_POINT} photos"}
    trial = pycolmap.Reconstruction(reconstruction)
    adjustment = pycolmap.BundleAdjustmentOptions()
    adjustment.refine_principal_point = True
    adjustment.print_summary = False
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in trial.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    # the adjuster itself, not pycolmap.bundle_adjustment, which resets COLMAP's log level
    pycolmap.create_default_bundle_adjuster(adjustment, config, trial).solve()
    shift = 0.0
    for camera_id, camera in trial.cameras.items():
        if camera_id not in per_camera:
            continue
        before = reconstruction.cameras[camera_id]
        shift = max(shift, abs(camera.principal_point_x - before.principal_point_x) / camera.width,
                    abs(camera.principal_point_y - before.principal_point_y) / camera.height)
    record["principal_point_shift"] = round(shift, 5)
    if shift > MAX_PRINCIPAL_POINT_SHIFT:
        return reconstruction, record | {"reason": f"the principal point moved by {shift:.1%} of the image"}
    return trial, record | {"refined": True}
