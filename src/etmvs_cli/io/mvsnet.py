"""The MVSNet file formats: cam files, ``pair.txt`` and PFM depth maps.

Cam file::

    extrinsic
    <4 x 4 world-to-camera matrix>

    intrinsic
    <3 x 3 matrix>

    depth_min depth_interval [num_depth [depth_max]]

``pair.txt``: the number of views, then for each view its id on one line and
``n src1 score1 src2 score2 ...`` on the next.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from etmvs_cli.checks import check_cam_values, check_pair_entries
from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path


@dataclass
class CamFile:
    """The content of one MVSNet cam file.

    ``extrinsic`` (4, 4) world-to-camera and ``intrinsic`` (3, 3), in the dtype they were parsed
    with (float32 by default, as the reference implementation parses them); the depth line's
    values as Python floats (``num_depth`` and ``depth_max`` are ``None`` when absent).
    """

    extrinsic: np.ndarray
    intrinsic: np.ndarray
    depth_min: float
    depth_interval: float
    num_depth: float | None = None
    depth_max: float | None = None

    @property
    def depth_line(self) -> list[float]:
        """The values of the depth line, as read."""
        values = [self.depth_min, self.depth_interval]
        if self.num_depth is not None:
            values.append(self.num_depth)
            if self.depth_max is not None:
                values.append(self.depth_max)
        return values

    @property
    def projection(self) -> np.ndarray:
        """(4, 4) ``[[K @ E[:3, :4]], [0 0 0 1]]`` in the cam file's dtype."""
        proj = self.extrinsic.copy()
        proj[:3, :4] = self.intrinsic @ self.extrinsic[:3, :4]
        return proj


def read_cam(path: str | Path, dtype: type = np.float32) -> CamFile:
    """Parse an MVSNet cam file; raise :class:`InputError` naming the file if it is malformed."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read cam file ({exc.__class__.__name__})", path) from None
    tokens = text.split()
    try:
        e = tokens.index("extrinsic")
        i = tokens.index("intrinsic")
    except ValueError:
        raise InputError("not a cam file: 'extrinsic' or 'intrinsic' header missing", path) from None
    try:
        extrinsic = np.array([float(t) for t in tokens[e + 1 : e + 17]], dtype=np.float64)
        intrinsic = np.array([float(t) for t in tokens[i + 1 : i + 10]], dtype=np.float64)
        depth_line = [float(t) for t in tokens[i + 10 :]]
    except ValueError as exc:
        raise InputError(f"malformed number in cam file ({exc})", path) from None
    if extrinsic.size != 16 or intrinsic.size != 9:
        raise InputError("cam file needs a 4 x 4 extrinsic and a 3 x 3 intrinsic matrix", path)
    if len(depth_line) < 2:
        raise InputError("cam file lacks the 'depth_min depth_interval' line", path)
    check_cam_values(extrinsic.reshape(4, 4), intrinsic.reshape(3, 3), depth_line, path)
    return CamFile(
        extrinsic=extrinsic.reshape(4, 4).astype(dtype),
        intrinsic=intrinsic.reshape(3, 3).astype(dtype),
        depth_min=depth_line[0],
        depth_interval=depth_line[1],
        num_depth=depth_line[2] if len(depth_line) > 2 else None,
        depth_max=depth_line[3] if len(depth_line) > 3 else None,
    )


def format_cam(cam: CamFile) -> str:
    lines = ["extrinsic"]
    lines += [" ".join(f"{v:.10f}" for v in row) for row in np.asarray(cam.extrinsic, np.float64)]
    lines += ["", "intrinsic"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in np.asarray(cam.intrinsic, np.float64)]
    depth = [f"{cam.depth_min:g}", f"{cam.depth_interval:g}"]
    if cam.num_depth is not None:
        depth.append(f"{cam.num_depth:g}")
        if cam.depth_max is not None:
            depth.append(f"{cam.depth_max:g}")
    lines += ["", " ".join(depth), ""]
    return "\n".join(lines)


def write_cam(path: str | Path, cam: CamFile) -> None:
    """Write a cam file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(format_cam(cam))


@dataclass
class PairEntry:
    """One view of ``pair.txt``: its id, its ranked sources and their scores."""

    ref: int
    sources: list[int] = field(default_factory=list)
    scores: list[float] = field(default_factory=list)


def read_pair(path: str | Path) -> list[PairEntry]:
    """Parse ``pair.txt``; raise :class:`InputError` naming the file if it is malformed."""
    path = Path(path)
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read pair file ({exc.__class__.__name__})", path) from None
    try:
        count = int(lines[0])
        if len(lines) < 1 + 2 * count:
            raise ValueError(f"the first line announces {count} views but {(len(lines) - 1) // 2} follow")
        entries = []
        for v in range(count):
            ref = int(lines[1 + 2 * v])
            values = lines[2 + 2 * v].split()
            n = int(values[0])
            if len(values) != 1 + 2 * n:
                raise ValueError(f"view {ref} announces {n} sources but lists {(len(values) - 1) / 2:g}")
            entries.append(
                PairEntry(
                    ref=ref,
                    sources=[int(values[1 + 2 * j]) for j in range(n)],
                    scores=[float(values[2 + 2 * j]) for j in range(n)],
                )
            )
    except (IndexError, ValueError) as exc:
        raise InputError(f"malformed pair file ({exc or 'truncated'})", path) from None
    check_pair_entries(entries, path)
    if len(lines) > 1 + 2 * count:
        raise InputError(f"the first line announces {count} views but more lines follow", path)
    return entries


def write_pair(path: str | Path, entries: list[PairEntry]) -> None:
    """Write ``pair.txt`` atomically."""
    lines = [str(len(entries))]
    for entry in entries:
        lines.append(str(entry.ref))
        scores = entry.scores or [0.0] * len(entry.sources)
        items = " ".join(f"{s} {sc:.3f}" for s, sc in zip(entry.sources, scores))
        lines.append(f"{len(entry.sources)} {items}".rstrip())
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


_PFM_HEADER = re.compile(rb"^(PF|Pf)\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", re.S)


def read_pfm_shape(path: str | Path) -> tuple[int, int]:
    """(height, width) of a PFM file, from its header alone."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(256)
    except OSError as exc:
        raise InputError(f"cannot read PFM file ({exc.__class__.__name__})", path) from None
    _, height, width, _, _ = _pfm_header(head, path)
    return height, width


def _pfm_header(data: bytes, path: Path) -> tuple[int, int, int, float, int]:
    """(channels, height, width, scale, data offset) of the PFM file starting with ``data``."""
    header_end = 0
    for _ in range(3):
        header_end = data.find(b"\n", header_end) + 1
        if header_end == 0:
            raise InputError("not a PFM file (truncated header)", path)
    match = _PFM_HEADER.match(data[:header_end])
    if match is None:
        raise InputError("not a PFM file (bad header)", path)
    channels = 3 if match.group(1) == b"PF" else 1
    return channels, int(match.group(3)), int(match.group(2)), float(match.group(4)), header_end


def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM file as float32, (H, W) for ``Pf`` or (H, W, 3) for ``PF``, top row first."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read PFM file ({exc.__class__.__name__})", path) from None
    # The header is three whitespace-separated lines
    channels, height, width, scale, header_end = _pfm_header(data, path)
    dtype = np.dtype("<f4" if scale < 0 else ">f4")
    expected = width * height * channels * 4
    available = len(data) - header_end
    if available < expected:
        raise InputError(f"truncated PFM file ({available} of {expected} data bytes)", path)
    array = np.frombuffer(data, dtype=dtype, count=expected // 4, offset=header_end)
    shape = (height, width, 3) if channels == 3 else (height, width)
    # one copy: flipped to top row first, native float32
    return np.flipud(array.reshape(shape)).astype(np.float32, order="C")


def read_npy(path: str | Path) -> np.ndarray:
    """An array from a ``.npy`` file (pickles refused); :class:`InputError` naming the file."""
    try:
        return np.asarray(np.load(path, allow_pickle=False))
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read .npy file ({exc})", path) from None


def read_depth_file(path: str | Path) -> np.ndarray:
    """A depth map as float32 from a PFM file or, for any other suffix, a ``.npy`` file.

    The array keeps the shape stored in the file; callers check it.
    """
    path = Path(path)
    depth = read_pfm(path) if path.suffix.lower() == ".pfm" else read_npy(path)
    return depth.astype(np.float32, copy=False)


def write_pfm(path: str | Path, array: np.ndarray) -> None:
    """Write a float32 (H, W) or (H, W, 3) array as little-endian PFM, atomically."""
    array = np.asarray(array, dtype=np.float32)
    if array.ndim == 2:
        kind = b"Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        kind = b"PF"
    else:
        raise ValueError(f"PFM holds (H, W) or (H, W, 3) arrays, got shape {array.shape}")
    height, width = array.shape[:2]
    header = kind + b"\n" + f"{width} {height}\n".encode() + b"-1\n"
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(np.flipud(array).astype("<f4").tobytes())
