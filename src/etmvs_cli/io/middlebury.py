"""Middlebury multi-view stereo camera files (``*_par.txt``).

The first line is the number of images; each further line is
``name k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 ... r33 t1 t2 t3`` and the image's projection
is ``K [R | t]`` (Seitz et al., "A comparison and evaluation of multi-view stereo
reconstruction algorithms", CVPR 2006).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError


@dataclass
class MiddleburyCamera:
    """One line of a ``*_par.txt`` file: ``K`` (3, 3), world-to-camera ``R`` (3, 3), ``t`` (3,)."""

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray

    @property
    def extrinsic(self) -> np.ndarray:
        """(4, 4) world-to-camera matrix ``[[R, t], [0, 0, 0, 1]]`` (float64)."""
        out = np.eye(4)
        out[:3, :3] = self.R
        out[:3, 3] = self.t
        return out


def read_par(path: str | Path) -> list[MiddleburyCamera]:
    """Parse a Middlebury ``*_par.txt`` file; :class:`InputError` naming the file and line if it is malformed."""
    path = Path(path)
    try:
        lines = [line.split() for line in path.read_text().splitlines()]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read camera file ({exc.__class__.__name__})", path) from None
    lines = [words for words in lines if words]
    if not lines:
        raise InputError("empty camera file", path)
    try:
        count = int(lines[0][0])
    except ValueError:
        raise InputError("first line must be the number of images (Middlebury *_par.txt expected)", path) from None
    if len(lines) - 1 < count:
        raise InputError(f"announces {count} images but holds {len(lines) - 1} camera lines", path)
    cameras = []
    for number, words in enumerate(lines[1 : 1 + count], start=2):
        if len(words) != 22:
            raise InputError(f"line {number}: expected a name and 21 numbers, got {len(words)} fields", path)
        try:
            values = np.array([float(w) for w in words[1:]], dtype=np.float64)
        except ValueError:
            raise InputError(f"line {number}: malformed number", path) from None
        if not np.isfinite(values).all():
            raise InputError(f"line {number}: non-finite number", path)
        rotation = values[9:18].reshape(3, 3)
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) or np.linalg.det(rotation) <= 0:
            raise InputError(f"line {number}: R is not a rotation matrix", path)
        cameras.append(MiddleburyCamera(words[0], values[:9].reshape(3, 3), rotation, values[18:21].copy()))
    return cameras
