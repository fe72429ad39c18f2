"""Point cloud files by their suffix: binary PLY (:mod:`etmvs_cli.io.ply`), LAS or LAZ
(:mod:`etmvs_cli.io.las`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.las import LAS_SUFFIXES, LasFrame, import_laspy, read_las, write_las
from etmvs_cli.io.ply import read_ply, write_ply

CLOUD_SUFFIXES = (".ply", *LAS_SUFFIXES)


def check_cloud_path(path: str | Path) -> None:
    """:class:`InputError` where ``path`` is not named like a cloud format we write, or names
    LAS or LAZ without laspy (or its LAZ backend) installed."""
    suffix = Path(path).suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise InputError(f"the point cloud is written as PLY, LAS or LAZ; name it {', '.join(CLOUD_SUFFIXES)}",
                         path)
    if suffix in LAS_SUFFIXES:
        import_laspy(compressed=suffix == ".laz")


def write_cloud(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None,
                normals: np.ndarray | None = None, comments: Sequence[str] = (),
                frame: LasFrame | None = None) -> None:
    """Write points (N, 3), colours (N, 3) uint8 and normals (N, 3) in the format of ``path``'s
    suffix, atomically; ``comments`` go into a PLY header, ``frame`` is a LAS file's grid (by
    default one fitted to the points)."""
    check_cloud_path(path)
    if Path(path).suffix.lower() in LAS_SUFFIXES:
        write_las(path, points, colors, normals, frame)
    else:
        write_ply(path, points, colors=colors, normals=normals, comments=comments)


def read_cloud(path: str | Path) -> dict[str, np.ndarray]:
    """``{"points", "colors"[, "normals"]}`` of a PLY, LAS or LAZ file."""
    if Path(path).suffix.lower() in LAS_SUFFIXES:
        return read_las(path)
    return read_ply(path)
