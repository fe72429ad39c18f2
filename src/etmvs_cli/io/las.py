"""LAS 1.4 and LAZ point clouds (ASPRS), through laspy: the formats that CloudCompare, QGIS,
PDAL and Potree open, made for clouds too large for PLY viewers.

Points are stored in point format 7 (x, y, z as scaled 32-bit integers, 16-bit RGB) with the
normals as three extra float dimensions ``NormalX``, ``NormalY``, ``NormalZ`` (PDAL's names).
The scale and offset (:class:`LasFrame`) are chosen from the cloud's bounds so that the whole
extent fits the integers with room to spare, finer than float32 resolves over the same extent;
files written with one frame can be appended to one another record for record.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path

LAS_SUFFIXES = (".las", ".laz")
NORMAL_DIMENSIONS = ("NormalX", "NormalY", "NormalZ")
INSTALL_HINT = 'pip install "etmvs[las]"'
#: integer steps over the largest extent of a cloud; below 2^31 with a factor two to spare
_STEPS = 1e9


def import_laspy(compressed: bool = False) -> ModuleType:
    """laspy (with a LAZ backend where ``compressed``), or :class:`InputError` with the install hint."""
    try:
        import laspy
    except ImportError:
        raise InputError(f"LAS and LAZ output needs laspy: {INSTALL_HINT}") from None
    if compressed and not laspy.LazBackend.detect_available():
        raise InputError(f"LAZ output needs a LAZ backend (lazrs): {INSTALL_HINT}")
    return laspy


@dataclass(frozen=True)
class LasFrame:
    """The integer grid of a LAS file: world = integer * ``scales`` + ``offsets``, (3,) each."""

    offsets: tuple[float, float, float]
    scales: tuple[float, float, float]

    @classmethod
    def for_bounds(cls, lower: np.ndarray, upper: np.ndarray) -> LasFrame:
        """A frame centred on the box ``lower``-``upper`` (3,) with one power-of-ten step on every
        axis, about 10^-9 of the largest side."""
        lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
        extent = float(np.max(upper - lower)) if len(lower) else 0.0
        step = 10.0 ** math.ceil(math.log10(extent / _STEPS)) if extent > 0 else 1e-9
        centre = np.round((lower + upper) / 2 / step) * step
        return cls(offsets=tuple(float(c) for c in centre), scales=(step, step, step))

    @classmethod
    def for_points(cls, points: np.ndarray) -> LasFrame:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not len(points):
            return cls.for_bounds(np.zeros(3), np.zeros(3))
        return cls.for_bounds(points.min(axis=0), points.max(axis=0))


class LasAppender:
    """Writes one LAS or LAZ file in parts (:meth:`append`), each part's points converted on the way."""

    def __init__(self, writer, header, laspy: ModuleType, normals: bool):
        self._writer, self._header, self._laspy, self._normals = writer, header, laspy, normals

    def append(self, points: np.ndarray, colors: np.ndarray | None = None, normals: np.ndarray | None = None) -> None:
        """Add ``points`` (N, 3), ``colors`` (N, 3) uint8, ``normals`` (N, 3) (where the file has them)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        record = self._laspy.ScaleAwarePointRecord.zeros(len(points), header=self._header)
        record.x, record.y, record.z = points[:, 0], points[:, 1], points[:, 2]
        if colors is not None:
            rgb = np.asarray(colors, dtype=np.uint16).reshape(-1, 3) * 257  # 8 to 16 bits: 255 -> 65535
            record.red, record.green, record.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        if self._normals and normals is not None:
            normals = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
            for axis, name in enumerate(NORMAL_DIMENSIONS):
                record[name] = normals[:, axis]
        self._writer.write_points(record)

    def append_file(self, path: str | Path, chunk: int = 1 << 21) -> None:
        """Copy every point of a LAS or LAZ file written in the same frame and point layout."""
        with self._laspy.open(str(path)) as reader:
            for part in reader.chunk_iterator(chunk):
                self._writer.write_points(part)


@contextmanager
def las_appender(path: str | Path, frame: LasFrame, normals: bool) -> Iterator[LasAppender]:
    """Open ``path`` (``.las`` or ``.laz``) for writing in parts; the file appears, complete,
    when the block ends without error (atomically)."""
    path = Path(path)
    if path.suffix.lower() not in LAS_SUFFIXES:
        raise InputError(f"a LAS cloud is named .las or .laz, got {path.suffix!r}", path)
    compressed = path.suffix.lower() == ".laz"
    laspy = import_laspy(compressed)
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.offsets = np.asarray(frame.offsets)
    header.scales = np.asarray(frame.scales)
    header.generating_software = "etmvs"
    if normals:
        header.add_extra_dims([laspy.ExtraBytesParams(name=name, type=np.float32) for name in NORMAL_DIMENSIONS])
    with atomic_path(path) as tmp:
        with laspy.open(str(tmp), mode="w", header=header, do_compress=compressed) as writer:
            yield LasAppender(writer, header, laspy, normals)


def write_las(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None,
              normals: np.ndarray | None = None, frame: LasFrame | None = None) -> None:
    """Write points (N, 3), colours (N, 3) uint8 and normals (N, 3) as one LAS or LAZ file."""
    with las_appender(path, frame or LasFrame.for_points(points), normals is not None) as out:
        out.append(points, colors, normals)


def read_las(path: str | Path) -> dict[str, np.ndarray]:
    """``{"points": (N, 3) float64, "colors": (N, 3) uint8}`` and ``"normals"`` (N, 3) where the
    file has them."""
    path = Path(path)
    laspy = import_laspy(path.suffix.lower() == ".laz")
    try:
        data = laspy.read(str(path))
    except (OSError, laspy.errors.LaspyException) as exc:
        raise InputError(f"cannot read LAS file: {exc}", path) from None
    out = {"points": np.stack([np.asarray(data.x), np.asarray(data.y), np.asarray(data.z)], axis=1),
           "colors": (np.stack([data.red, data.green, data.blue], axis=1) // 257).astype(np.uint8)}
    names = set(data.point_format.extra_dimension_names)
    if set(NORMAL_DIMENSIONS) <= names:
        out["normals"] = np.stack([np.asarray(data[name]) for name in NORMAL_DIMENSIONS], axis=1)
    return out
