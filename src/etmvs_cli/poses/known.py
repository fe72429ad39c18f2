"""Posed images from elsewhere, skipping structure from motion: a COLMAP model, a Middlebury
``*_par.txt`` file, or an MVSNet ``cams/`` folder, each read as a :class:`SparseModel`."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.poses.colmap import PINHOLE_MODELS, camera_models, is_colmap_model, load_reconstruction
from etmvs_cli.poses.colmap import reconstruction_to_sparse_model
from etmvs_cli.io.middlebury import read_par
from etmvs_cli.io.mvsnet import read_cam
from etmvs_cli.poses.model import SparseModel

FORMATS = ("auto", "colmap", "middlebury", "cams", "tum")
NUM_PLANES = 192


def detect_format(path: str | Path) -> str:
    """``colmap``, ``middlebury``, ``cams`` or ``tum`` for what ``path`` holds; :class:`InputError` if none."""
    path = Path(path)
    if path.is_file():
        if path.name.endswith("_par.txt"):
            return "middlebury"
        raise InputError("a file to import must be a Middlebury *_par.txt camera file", path)
    if not path.is_dir():
        raise InputError("no such file or folder", path)
    if any(is_colmap_model(p) for p in (path, path / "sparse", path / "sparse" / "0", path / "0")):
        return "colmap"
    if (path / "cams").is_dir():
        return "cams"
    if list(path.glob("*_par.txt")):
        return "middlebury"
    if (path / "assoc.txt").is_file() and (path / "groundtruth.txt").is_file():
        return "tum"
    raise InputError(
        "cannot tell what to import: expected a COLMAP model (cameras/images/points3D), a folder "
        "with cams/ (MVSNet layout), a Middlebury *_par.txt file or a TUM RGB-D sequence "
        "(assoc.txt, groundtruth.txt)",
        path,
    )


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of an image file's stored pixels (the EXIF orientation aside, as COLMAP
    and the other pose sources take them); :class:`InputError` naming it if it does not decode."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise InputError("cannot read image (missing, truncated or not an image)", path)
    return int(image.shape[1]), int(image.shape[0])


def import_colmap(model_path: str | Path, image_dir: str | Path, work_dir: str | Path) -> SparseModel:
    """A COLMAP model (text or binary) and its images. For a model with lens distortion, the
    pinhole model is written to ``work_dir/undistorted/sparse`` and the model's cameras go with
    the result (``lens_model``): the scene writer undistorts each image as it writes it."""
    from etmvs_cli.poses.colmap import find_colmap_model
    from etmvs_cli.poses.undistortion import write_undistorted

    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise InputError("no such image folder (give the folder the model's image names refer to with --images)",
                         image_dir)
    reconstruction = load_reconstruction(model_path)
    names = [image.name for image in reconstruction.images.values() if image.has_pose]
    missing = [name for name in names if not (image_dir / name).is_file()]
    if missing:
        raise InputError(
            f"{len(missing)} image(s) of the model are not in this folder, e.g. {missing[0]}; "
            "give the folder the model's image names refer to with --images",
            image_dir,
        )
    if camera_models(reconstruction) <= set(PINHOLE_MODELS):
        return reconstruction_to_sparse_model(reconstruction, image_dir, source="colmap")
    out = Path(work_dir) / "undistorted"
    try:
        write_undistorted(reconstruction, None, out)
    except (ValueError, RuntimeError) as exc:
        first_line = (str(exc).strip().splitlines() or [exc.__class__.__name__])[0]
        raise InputError(f"pycolmap could not undistort the model's cameras ({first_line})", model_path) from None
    model = reconstruction_to_sparse_model(load_reconstruction(out / "sparse"), image_dir, source="colmap")
    model.lens_model = find_colmap_model(model_path)
    return model


def import_middlebury(par_path: str | Path, image_dir: str | Path | None = None) -> SparseModel:
    """A Middlebury ``*_par.txt`` file; images from ``image_dir`` (default: the file's folder).

    The projection of each image is ``K [R | t]``: ``K`` is the intrinsic and ``[R | t]`` the
    world-to-camera extrinsic as they stand. No sparse points and no depth range come with it.
    """
    par_path = Path(par_path)
    if par_path.is_dir():
        found = sorted(par_path.glob("*_par.txt"))
        if len(found) != 1:
            raise InputError(f"expected one *_par.txt file here, found {len(found)}", par_path)
        par_path = found[0]
    image_dir = Path(image_dir) if image_dir is not None else par_path.parent
    cameras = sorted(read_par(par_path), key=lambda c: c.name)
    sizes = [image_size(image_dir / camera.name) for camera in cameras]
    return SparseModel(
        names=[camera.name for camera in cameras],
        image_dir=image_dir,
        intrinsics=np.array([camera.K for camera in cameras]),
        extrinsics=np.array([camera.extrinsic for camera in cameras]),
        sizes=np.array(sizes),
        source="middlebury",
    )


def cam_depth_range(cam) -> tuple[float, float]:
    """``(d_min, d_max)`` of an MVSNet cam file's depth line (``depth_max`` if given, else
    ``depth_min + num_depth * interval`` with ``num_depth`` 192 when absent)."""
    if cam.depth_max is not None:
        return float(cam.depth_min), float(cam.depth_max)
    num = cam.num_depth if cam.num_depth is not None else NUM_PLANES
    return float(cam.depth_min), float(cam.depth_min + num * cam.depth_interval)


def import_cams(folder: str | Path, image_dir: str | Path | None = None) -> SparseModel:
    """An MVSNet-layout folder: ``cams/%08d_cam.txt`` and the images ``%08d.jpg`` (or .png) in
    ``image_dir`` (default ``folder/images``). Depth ranges come from the cam files."""
    folder = Path(folder)
    cam_dir = folder / "cams" if (folder / "cams").is_dir() else folder
    image_dir = Path(image_dir) if image_dir is not None else folder / "images"
    cam_paths = sorted(cam_dir.glob("*_cam.txt"))
    if not cam_paths:
        raise InputError("no *_cam.txt file in cams/", cam_dir)
    names, intrinsics, extrinsics, sizes, ranges = [], [], [], [], []
    for cam_path in cam_paths:
        stem = cam_path.name[: -len("_cam.txt")]
        image = next((image_dir / f"{stem}{s}" for s in (".jpg", ".png", ".jpeg", ".JPG", ".PNG")
                      if (image_dir / f"{stem}{s}").is_file()), None)
        if image is None:
            raise InputError(f"no image {stem}.jpg (or .png) for {cam_path.name}", image_dir)
        cam = read_cam(cam_path, dtype=np.float64)
        names.append(image.name)
        intrinsics.append(cam.intrinsic)
        extrinsics.append(cam.extrinsic)
        sizes.append(image_size(image))
        ranges.append(cam_depth_range(cam))
    return SparseModel(
        names=names,
        image_dir=image_dir,
        intrinsics=np.array(intrinsics),
        extrinsics=np.array(extrinsics),
        sizes=np.array(sizes),
        depth_ranges=np.array(ranges),
        source="cams",
    )


def import_tum(folder: str | Path, work_dir: str | Path) -> SparseModel:
    """A TUM RGB-D sequence (:mod:`etmvs_cli.io.tum_rgbd`): converted into ``work_dir/tum`` (the
    undistorted frames, their cams, and ``depth_gt/`` with the sensor's readings, for
    ``etmvs eval-depth``), then imported as an MVSNet folder, depth ranges from the readings."""
    from etmvs_cli.io.tum_rgbd import write_sequence_scene

    model = import_cams(write_sequence_scene(folder, Path(work_dir) / "tum"))
    model.source = "tum"
    return model


def import_poses(path: str | Path, work_dir: str | Path, fmt: str = "auto",
                 image_dir: str | Path | None = None) -> SparseModel:
    """Dispatch on ``fmt`` (``auto`` detects it, :func:`detect_format`); ``work_dir`` takes
    undistorted images when a COLMAP model needs them."""
    if fmt not in FORMATS:
        raise InputError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    fmt = detect_format(path) if fmt == "auto" else fmt
    if fmt == "colmap":
        if image_dir is None:
            raise InputError("importing a COLMAP model needs --images, the folder its image names refer to")
        return import_colmap(path, image_dir, work_dir)
    if fmt == "middlebury":
        return import_middlebury(path, image_dir)
    if fmt == "tum":
        return import_tum(path, work_dir)
    return import_cams(path, image_dir)
