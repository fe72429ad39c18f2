"""Undistortion to pinhole cameras: COLMAP's cameras and resampling, one remap table per camera.

The pinhole camera of each lens is COLMAP's (``pycolmap.undistort_camera``, default options),
and a photo is resampled as COLMAP's undistorter does it: bilinearly, each pinhole pixel centre
sent through the lens model into the photo, black outside it. COLMAP evaluates the lens model for
every pixel of every photo (about 0.4 s a 6 MP photo on one core); here the table of where each
pinhole pixel falls is computed once per camera (0.8 s at 6 MP) and every photo of that camera is
then resampled by ``cv2.remap`` (30 ms), within one grey level of pycolmap's images (tested).

The scene writer undistorts each photo as it writes it (:func:`etmvs_cli.poses.scene_writer.write_scene`),
so a reconstruction decodes and encodes each photo once; :func:`write_undistorted_images` writes
COLMAP's undistorted image folder for ``etmvs sfm``.
"""

from __future__ import annotations

import copy
import shutil
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path, write_failed
from etmvs_cli.run.local import ordered_map, worker_count

#: Camera models without lens distortion: COLMAP's undistorter copies their photos as they are.
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


def pinhole_camera(camera):
    """COLMAP's undistorted pinhole camera (``pycolmap.Camera``, same id) of ``camera``: the
    camera itself where it has no distortion."""
    import pycolmap

    if camera.model.name in PINHOLE_MODELS:
        return copy.copy(camera)
    pinhole = pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(), camera)
    pinhole.camera_id = camera.camera_id
    return pinhole


def remap_table(camera, pinhole) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel of the ``pinhole`` camera's image falls in the photo of ``camera`` (both
    ``pycolmap.Camera``): ``(map_x, map_y)``, (H', W') float32 each, in ``cv2.remap``'s
    convention (pixel centres at integers; COLMAP's are at +0.5)."""
    width, height = int(pinhole.width), int(pinhole.height)
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64) + 0.5, np.arange(height, dtype=np.float64) + 0.5)
    rays = pinhole.cam_from_img(np.stack([xs.ravel(), ys.ravel()], axis=1))
    rays = np.concatenate([rays, np.ones((len(rays), 1))], axis=1)
    source = camera.img_from_cam(rays, check_cheirality=False) - 0.5
    return (source[:, 0].reshape(height, width).astype(np.float32),
            source[:, 1].reshape(height, width).astype(np.float32))


def resample(image: np.ndarray, table: tuple[np.ndarray, np.ndarray], nearest: bool = False) -> np.ndarray:
    """``image`` (H, W) or (H, W, C) resampled through ``table`` (:func:`remap_table`):
    bilinear, or the nearest pixel (for masks); zero outside the photo."""
    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.remap(image, table[0], table[1], interpolation=interpolation, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0)


class Undistorter:
    """The photos of a ``pycolmap.Reconstruction``'s registered images, undistorted to their
    pinhole cameras. Remap tables are made on first use and kept, one per camera."""

    def __init__(self, reconstruction) -> None:
        self._reconstruction = reconstruction
        self._cameras = {image.name: reconstruction.cameras[image.camera_id]
                         for image in reconstruction.images.values() if image.has_pose}
        self._pinholes: dict[int, object] = {}
        self._tables: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def names(self) -> list[str]:
        return sorted(self._cameras)

    def pinhole(self, name: str):
        """The pinhole camera of photo ``name`` after undistortion (:func:`pinhole_camera`)."""
        return self._pinhole_of(self._cameras[name])

    def _pinhole_of(self, camera):
        if camera.camera_id not in self._pinholes:
            self._pinholes[camera.camera_id] = pinhole_camera(camera)
        return self._pinholes[camera.camera_id]

    def table(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        camera = self._cameras[name]
        if camera.camera_id not in self._tables:
            self._tables[camera.camera_id] = remap_table(camera, self.pinhole(name))
        return self._tables[camera.camera_id]

    def prepare(self, names: list[str] | None = None) -> None:
        """Make the remap tables of the photos ``names`` (default: all) now, so that threads
        undistorting them afterwards only read the cache."""
        for name in self.names if names is None else names:
            if self._cameras[name].model.name not in PINHOLE_MODELS:
                self.table(name)

    def undistort(self, name: str, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """Photo ``name``'s pixels (H, W[, C], its camera's size) on its pinhole camera (H', W'[, C]).
        Raises :class:`ValueError` when the image is not of its camera's size."""
        camera = self._cameras[name]
        if image.shape[:2] != (camera.height, camera.width):
            raise ValueError(f"image is {image.shape[1]} x {image.shape[0]} but its camera is for "
                             f"{camera.width} x {camera.height}")
        if camera.model.name in PINHOLE_MODELS:
            return image
        return resample(image, self.table(name), nearest)

    def pinhole_reconstruction(self):
        """A copy of the reconstruction with the pinhole cameras and every image's 2D points moved
        to them (what COLMAP's undistorter writes as ``sparse/``); the 3D points are unchanged."""
        import pycolmap

        reconstruction = self._reconstruction
        pinhole = pycolmap.Reconstruction(reconstruction)
        for camera_id, camera in reconstruction.cameras.items():
            pinhole.cameras[camera_id] = self._pinhole_of(camera)
        for image in pinhole.images.values():
            points = image.points2D
            if not len(points):
                continue
            xy = np.array([point.xy for point in points], dtype=np.float64)
            rays = reconstruction.cameras[image.camera_id].cam_from_img(xy)
            moved = pinhole.cameras[image.camera_id].img_from_cam(np.concatenate([rays, np.ones((len(xy), 1))], axis=1),
                                                                   check_cheirality=False)
            for point, position in zip(points, moved):
                point.xy = position
        return pinhole


def write_undistorted_images(undistorter: Undistorter, image_dir: Path, out_dir: Path, num_threads: int = -1) -> None:
    """Every registered photo of ``image_dir`` undistorted into ``out_dir`` under its own name
    (JPEG at quality 95 for JPEG names, else the format of the name), on ``num_threads`` threads
    (-1: one per core). Raises :class:`InputError` naming a photo that does not decode or is not
    its camera's size."""

    def one(name: str) -> None:
        image = cv2.imread(str(image_dir / name), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
        if image is None:
            raise InputError("cannot read image (missing, truncated or not an image)", image_dir / name)
        try:
            undistorted = undistorter.undistort(name, image)
        except ValueError as exc:
            raise InputError(str(exc), image_dir / name) from None
        target = out_dir / name
        with atomic_path(target) as tmp:
            if not cv2.imwrite(str(tmp), undistorted, [cv2.IMWRITE_JPEG_QUALITY, 95]):
                raise write_failed(target)

    undistorter.prepare()
    for _ in ordered_map(one, undistorter.names, worker_count(num_threads)):
        pass


def write_undistorted(reconstruction, image_dir: Path | None, out_dir: Path, num_threads: int = -1) -> Undistorter:
    """The pinhole model of ``reconstruction`` in ``out_dir/sparse`` (COLMAP binary) and, given
    ``image_dir``, its photos undistorted into ``out_dir/images``, as COLMAP's undistorter lays
    them out. Returns the :class:`Undistorter`."""
    undistorter = Undistorter(reconstruction)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    (out_dir / "sparse").mkdir(parents=True)
    undistorter.pinhole_reconstruction().write(out_dir / "sparse")
    if image_dir is not None:
        write_undistorted_images(undistorter, image_dir, out_dir / "images", num_threads)
    return undistorter
