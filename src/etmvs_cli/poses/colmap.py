"""COLMAP through pycolmap: its log level, and sparse models (text or binary) read as :class:`SparseModel`."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.poses.model import SparseModel

#: Camera models whose images need no undistortion.
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
_MODEL_FILES = ("cameras", "images", "points3D")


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



def is_colmap_model(path: str | Path) -> bool:
    """Whether ``path`` is a folder with ``cameras``, ``images`` and ``points3D`` (.bin or .txt)."""
    path = Path(path)
    return any(all((path / f"{name}{ext}").is_file() for name in _MODEL_FILES) for ext in (".bin", ".txt"))


def find_colmap_model(path: str | Path) -> Path:
    """The model folder at ``path``, or under it at ``sparse/``, ``sparse/0`` or ``0``.

    Raises :class:`InputError` when none of these holds a model.
    """
    path = Path(path)
    for candidate in (path, path / "sparse", path / "sparse" / "0", path / "0"):
        if is_colmap_model(candidate):
            return candidate
    raise InputError(
        "not a COLMAP model: expected cameras, images and points3D (.bin or .txt) here or in sparse/ or sparse/0",
        path,
    )


def load_reconstruction(model_dir: str | Path):
    """A ``pycolmap.Reconstruction`` read from ``model_dir``; :class:`InputError` if it is unreadable."""
    import pycolmap

    model_dir = find_colmap_model(model_dir)
    try:
        return pycolmap.Reconstruction(model_dir)
    except (ValueError, RuntimeError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        raise InputError(f"cannot read COLMAP model ({first_line})", model_dir) from None


def camera_models(reconstruction) -> set[str]:
    """Names of the camera models a reconstruction uses, e.g. ``{"SIMPLE_RADIAL"}``."""
    return {camera.model.name for camera in reconstruction.cameras.values()}


def reconstruction_to_sparse_model(reconstruction, image_dir: str | Path, source: str = "colmap") -> SparseModel:
    """The registered images of a pinhole ``pycolmap.Reconstruction`` and its points.

    Images are ordered by name, so view ids do not depend on COLMAP's image ids. Raises
    :class:`InputError` if a camera is not ``SIMPLE_PINHOLE`` or ``PINHOLE`` (undistort first).
    """
    distorted = camera_models(reconstruction) - set(PINHOLE_MODELS)
    if distorted:
        raise InputError(
            f"the model's cameras ({', '.join(sorted(distorted))}) have lens distortion; "
            "undistort the images first (etmvs import does it when given --images)"
        )
    images = sorted(
        (image for image in reconstruction.images.values() if image.has_pose), key=lambda image: image.name
    )
    if not images:
        raise InputError("the COLMAP model has no registered image")
    point_ids = sorted(reconstruction.point3D_ids())
    point_index = {point_id: index for index, point_id in enumerate(point_ids)}
    points = np.array([reconstruction.points3D[pid].xyz for pid in point_ids], dtype=np.float64).reshape(-1, 3)
    view_of_image = {image.image_id: view for view, image in enumerate(images)}
    observed: list[list[int]] = [[] for _ in images]
    for pid in point_ids:
        index = point_index[pid]
        for element in reconstruction.points3D[pid].track.elements:
            view = view_of_image.get(element.image_id)
            if view is not None:
                observed[view].append(index)
    intrinsics, extrinsics, sizes = [], [], []
    for image in images:
        camera = reconstruction.cameras[image.camera_id]
        intrinsics.append(camera.calibration_matrix())
        extrinsic = np.eye(4)
        extrinsic[:3, :4] = image.cam_from_world().matrix()
        extrinsics.append(extrinsic)
        sizes.append((camera.width, camera.height))
    return SparseModel(
        names=[image.name for image in images],
        image_dir=Path(image_dir),
        intrinsics=np.array(intrinsics),
        extrinsics=np.array(extrinsics),
        sizes=np.array(sizes),
        points=points,
        observations=[np.unique(np.array(o, dtype=np.int64)) for o in observed],
        source=source,
    )


def read_colmap_model(model_dir: str | Path, image_dir: str | Path, source: str = "colmap") -> SparseModel:
    """Read an undistorted (pinhole) COLMAP model, text or binary, as a :class:`SparseModel`."""
    return reconstruction_to_sparse_model(load_reconstruction(model_dir), image_dir, source)
