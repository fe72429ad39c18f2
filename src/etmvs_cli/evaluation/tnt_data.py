"""The Tanks and Temples evaluation files of one scene, and its crop volume.

Layout read (``SCENE_DIR`` is named after the scene, e.g. ``Ignatius``), as the benchmark ships it::

    SCENE_DIR/X.ply                     ground-truth laser scan (metres)
    SCENE_DIR/X.json                    crop volume (open3d's SelectionPolygonVolume)
    SCENE_DIR/X_trans.txt               4 x 4 matrix: the reference SfM frame -> the scan's frame
    SCENE_DIR/X_COLMAP_SfM.log          the reference SfM's camera trajectory
    SCENE_DIR/X_mapping_reference.txt   the frames that trajectory samples from the video
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError

#: The distance threshold tau (metres) of each training scene, as the benchmark's toolbox sets it.
SCENE_TAU = {
    "Barn": 0.01,
    "Caterpillar": 0.005,
    "Church": 0.025,
    "Courthouse": 0.025,
    "Ignatius": 0.003,
    "Meetingroom": 0.01,
    "Truck": 0.005,
}

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class TNTSceneFiles:
    """Where the evaluation files of scene ``name`` are."""

    name: str
    ground_truth: Path
    crop: Path
    alignment: Path
    reference_log: Path
    mapping: Path

    @classmethod
    def locate(cls, scene_dir: str | Path) -> TNTSceneFiles:
        scene_dir = Path(scene_dir)
        if not scene_dir.is_dir():
            raise InputError("ground-truth scene folder not found", scene_dir)
        name = scene_dir.resolve().name
        return cls(name, scene_dir / f"{name}.ply", scene_dir / f"{name}.json", scene_dir / f"{name}_trans.txt",
                   scene_dir / f"{name}_COLMAP_SfM.log", scene_dir / f"{name}_mapping_reference.txt")

    def check_exist(self, align: bool) -> None:
        """Raise :class:`InputError` naming the first missing file (the alignment files only if ``align``)."""
        needed = [self.ground_truth, self.crop] + ([self.alignment, self.reference_log] if align else [])
        for path in needed:
            if not path.is_file():
                raise InputError(f"ground-truth file of scene {self.name} not found", path)


def read_alignment(path: str | Path) -> np.ndarray:
    """The 4 x 4 matrix of ``X_trans.txt``; :class:`InputError` when it is not one."""
    try:
        matrix = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError):
        raise InputError("malformed alignment: expected a 4 x 4 matrix of numbers", path) from None
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise InputError(f"malformed alignment: expected a 4 x 4 matrix, got shape {matrix.shape}", path)
    return matrix


@dataclass(frozen=True)
class CropVolume:
    """A prism: a polygon in the plane across ``axis`` (0, 1 or 2), between ``axis_min`` and ``axis_max``.

    ``polygon`` (K, 2) holds the vertices' two other coordinates, in axis order.
    """

    axis: int
    axis_min: float
    axis_max: float
    polygon: np.ndarray

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: which of ``points`` (N, 3) lie inside (boundaries as open3d decides them).

        Even-odd rule on a ray towards -u from each point: an edge whose v-range holds the point
        (half-open, lower end excluded) crosses it left of the point.
        """
        u_axis, v_axis = (a for a in range(3) if a != self.axis)
        height = points[:, self.axis]
        inside = (height >= self.axis_min) & (height <= self.axis_max)
        candidates = np.flatnonzero(inside)
        u, v = points[candidates, u_axis], points[candidates, v_axis]
        parity = np.zeros(len(candidates), dtype=bool)
        polygon = self.polygon
        for i in range(len(polygon)):
            (ui, vi), (uj, vj) = polygon[i], polygon[(i + 1) % len(polygon)]
            spans = ((vi < v) & (vj >= v)) | ((vj < v) & (vi >= v))
            rows = np.flatnonzero(spans)
            crossing = ui + (v[rows] - vi) / (vj - vi) * (uj - ui)
            parity[rows[crossing < u[rows]]] ^= True
        inside[candidates] = parity
        return inside


def read_crop_volume(path: str | Path) -> CropVolume:
    """Read an open3d ``SelectionPolygonVolume`` JSON file; :class:`InputError` when malformed."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        axis = _AXES[str(data["orthogonal_axis"]).lower()]
        axis_min, axis_max = float(data["axis_min"]), float(data["axis_max"])
        polygon = np.asarray(data["bounding_polygon"], dtype=np.float64)
    except OSError as exc:
        raise InputError(f"cannot read crop volume ({exc.__class__.__name__})", path) from None
    except (ValueError, KeyError, TypeError):
        raise InputError("malformed crop volume: expected JSON with orthogonal_axis (X, Y or Z), "
                         "axis_min, axis_max and bounding_polygon", path) from None
    if polygon.ndim != 2 or polygon.shape[1] != 3 or len(polygon) < 3 or not np.isfinite(polygon).all():
        raise InputError(f"malformed crop volume: bounding_polygon must hold at least 3 points (x, y, z), "
                         f"got shape {polygon.shape}", path)
    if not axis_min <= axis_max:
        raise InputError(f"malformed crop volume: axis_min {axis_min} above axis_max {axis_max}", path)
    keep = [a for a in range(3) if a != axis]
    return CropVolume(axis, axis_min, axis_max, polygon[:, keep])


def write_crop_volume(path: str | Path, axis: str, axis_min: float, axis_max: float, polygon: np.ndarray) -> None:
    """Write a crop volume in the benchmark's JSON layout (``polygon`` (K, 3), ``axis`` X, Y or Z)."""
    from etmvs_cli.io.atomic import write_text_atomic

    content = {"axis_max": float(axis_max), "axis_min": float(axis_min),
               "bounding_polygon": np.asarray(polygon, dtype=np.float64).tolist(),
               "class_name": "SelectionPolygonVolume", "orthogonal_axis": axis.upper(),
               "version_major": 1, "version_minor": 0}
    write_text_atomic(path, json.dumps(content, indent=1) + "\n")
