"""Posed images and (optionally) sparse points: what every pose source hands to view selection.

Structure from motion, an imported COLMAP model, a Middlebury ``*_par.txt`` file and an MVSNet
``cams/`` folder all become a :class:`SparseModel`; :mod:`etmvs_cli.poses.scene_writer` turns one into
an MVSNet-layout scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path


@dataclass
class SparseModel:
    """V posed pinhole images and P sparse points.

    ``names`` (V,) image file names under ``image_dir``; ``intrinsics`` (V, 3, 3) and
    ``extrinsics`` (V, 4, 4, world-to-camera) float64, for images of ``sizes`` (V, 2) =
    ``(width, height)``; ``points`` (P, 3) float64 (P may be 0); ``observations`` V int64 arrays,
    the indices of the points each image sees; ``depth_ranges`` (V, 2) when the source gives them
    (an MVSNet cam file's depth line), else ``None``; ``source`` says where the poses came from;
    ``mask_dir``: where the images' masks are (``NAME.png``, :mod:`etmvs_cli.masks`), if any.
    ``lens_model``: where the images of ``image_dir`` still have their lens distortion, the COLMAP
    model (a folder) whose cameras took them; ``intrinsics`` and ``sizes`` are then those of the
    undistorted pinhole cameras, and the scene writer undistorts each image
    (:mod:`etmvs_cli.poses.undistortion`). ``None``: the images are pinhole images already.
    """

    names: list[str]
    image_dir: Path
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    sizes: np.ndarray
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    observations: list[np.ndarray] = field(default_factory=list)
    depth_ranges: np.ndarray | None = None
    source: str = ""
    mask_dir: Path | None = None
    lens_model: Path | None = None

    def __post_init__(self) -> None:
        count = len(self.names)
        self.image_dir = Path(self.image_dir)
        self.mask_dir = None if self.mask_dir is None else Path(self.mask_dir)
        self.lens_model = None if self.lens_model is None else Path(self.lens_model)
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64).reshape(count, 3, 3)
        self.extrinsics = np.asarray(self.extrinsics, dtype=np.float64).reshape(count, 4, 4)
        self.sizes = np.asarray(self.sizes, dtype=np.int64).reshape(count, 2)
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        if not self.observations:
            self.observations = [np.zeros(0, dtype=np.int64) for _ in range(count)]
        if len(self.observations) != count:
            raise ValueError(f"{len(self.observations)} observation lists for {count} images")
        self.observations = [np.asarray(o, dtype=np.int64) for o in self.observations]
        if self.depth_ranges is not None:
            self.depth_ranges = np.asarray(self.depth_ranges, dtype=np.float64).reshape(count, 2)

    @property
    def num_views(self) -> int:
        return len(self.names)

    @property
    def centers(self) -> np.ndarray:
        """(V, 3) camera centres ``-R^T t``."""
        rotations, translations = self.extrinsics[:, :3, :3], self.extrinsics[:, :3, 3]
        return -np.einsum("vji,vj->vi", rotations, translations)

    def image_path(self, view: int) -> Path:
        return self.image_dir / self.names[view]

    def mask_path(self, view: int) -> Path | None:
        """The mask of ``view``, or ``None`` where it has none."""
        if self.mask_dir is None:
            return None
        path = self.mask_dir / f"{self.names[view]}.png"
        return path if path.is_file() else None

    def save(self, path: str | Path) -> None:
        """Write the model to one ``.npz`` file, atomically."""
        lengths = np.array([len(o) for o in self.observations], dtype=np.int64)
        arrays = {
            "names": np.array(self.names, dtype=str),
            "image_dir": np.array(str(self.image_dir)),
            "source": np.array(self.source),
            "intrinsics": self.intrinsics,
            "extrinsics": self.extrinsics,
            "sizes": self.sizes,
            "points": self.points,
            "observation_lengths": lengths,
            "observations": np.concatenate(self.observations) if len(lengths) else np.zeros(0, np.int64),
        }
        if self.depth_ranges is not None:
            arrays["depth_ranges"] = self.depth_ranges
        if self.mask_dir is not None:
            arrays["mask_dir"] = np.array(str(self.mask_dir))
        if self.lens_model is not None:
            arrays["lens_model"] = np.array(str(self.lens_model))
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> SparseModel:
        """Read a model written by :meth:`save`; :class:`InputError` if the file is not one."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                lengths = data["observation_lengths"]
                flat = data["observations"]
                splits = np.split(flat, np.cumsum(lengths)[:-1]) if len(lengths) else []
                return cls(
                    names=[str(n) for n in data["names"]],
                    image_dir=Path(str(data["image_dir"])),
                    intrinsics=data["intrinsics"],
                    extrinsics=data["extrinsics"],
                    sizes=data["sizes"],
                    points=data["points"],
                    observations=list(splits),
                    depth_ranges=data["depth_ranges"] if "depth_ranges" in data else None,
                    source=str(data["source"]),
                    mask_dir=Path(str(data["mask_dir"])) if "mask_dir" in data else None,
                    lens_model=Path(str(data["lens_model"])) if "lens_model" in data else None,
                )
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"not a saved pose model ({exc.__class__.__name__})", path) from None
