"""Binary little-endian PLY point clouds: float x, y, z, optional normals, uchar colours."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path

_PLY_TYPES = {
    "char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
    "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1", "int16": "<i2", "uint16": "<u2",
    "int32": "<i4", "uint32": "<u4", "float32": "<f4", "float64": "<f8",
}


def write_ply(
    path: str | Path,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    comments: Sequence[str] = (),
) -> None:
    """Write points (N, 3), optional colours (N, 3) uint8 and normals (N, 3), with ``comments``
    in the header (one line each), atomically."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(points), dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = points.T
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        vertex["nx"], vertex["ny"], vertex["nz"] = normals.T
    if colors is not None:
        colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        vertex["red"], vertex["green"], vertex["blue"] = colors.T
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(_vertex_header(len(points), fields, comments))
            fh.write(vertex.tobytes())


def _vertex_header(count: int, fields: Sequence[tuple[str, str]], comments: Sequence[str]) -> bytes:
    type_names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", *_comment_lines(comments), f"element vertex {count}"]
    header += [f"property {type_names[t]} {name}" for name, t in fields]
    return "\n".join([*header, "end_header", ""]).encode("ascii")


def _binary_vertex_layout(path: Path) -> tuple[int, int, list[str]]:
    """Where a binary little-endian PLY file written by :func:`write_ply` keeps its vertices:
    (body offset, vertex count, the header's property lines)."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0 or b"format binary_little_endian" not in head[:end]:
        raise InputError("not a binary little-endian PLY file", path)
    lines = head[:end].decode("ascii", errors="replace").splitlines()
    counts = [int(line.split()[2]) for line in lines if line.startswith("element vertex")]
    if len(counts) != 1 or any(line.startswith("element") and not line.startswith("element vertex") for line in lines):
        raise InputError("PLY file has other elements than its vertices", path)
    return head.index(b"\n", end) + 1, counts[0], [line for line in lines if line.startswith("property")]


def concatenate_ply(parts: Sequence[str | Path], path: str | Path, comments: Sequence[str] = ()) -> int:
    """Write the vertices of the binary PLY files ``parts`` (the same properties each, as
    :func:`write_ply` writes them) one after the other into ``path``, atomically, streaming: the
    points are never all in memory. Returns the number of vertices."""
    layouts = [(Path(part), *_binary_vertex_layout(Path(part))) for part in parts]
    if not layouts:
        raise InputError("no PLY file to concatenate", path)
    properties = layouts[0][3]
    for part, _, _, own in layouts:
        if own != properties:
            raise InputError(f"PLY file has other properties than {layouts[0][0].name}", part)
    total = sum(count for _, _, count, _ in layouts)
    fields = [(line.split()[2], _PLY_TYPES[line.split()[1]]) for line in properties]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as out:
            out.write(_vertex_header(total, fields, comments))
            for part, offset, _, _ in layouts:
                with open(part, "rb") as source:
                    source.seek(offset)
                    shutil.copyfileobj(source, out, 1 << 22)
    return total


def _comment_lines(comments: Sequence[str]) -> list[str]:
    """``comment`` header lines: each on one line, in ASCII (others become ``?``)."""
    return [f"comment {' '.join(c.split())}".encode("ascii", "replace").decode("ascii") for c in comments]


def add_ply_comments(path: str | Path, comments: list[str]) -> None:
    """Insert ``comment`` lines (one line each, ASCII) after the ``format`` line of a PLY file's
    header, atomically; the body is copied unchanged."""
    path = Path(path)
    with open(path, "rb") as source:
        head = source.read(1 << 16)
        end = head.find(b"end_header")
        start = head.find(b"\n", head.find(b"format")) + 1
        if end < 0 or start <= 0 or not head.startswith(b"ply"):
            raise InputError("not a PLY file (no header)", path)
        lines = "".join(f"{line}\n" for line in _comment_lines(comments)).encode("ascii")
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as target:
                target.write(head[:start] + lines + head[start:])
                shutil.copyfileobj(source, target, 1 << 22)


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read the vertex element of a PLY file (binary little/big endian or ASCII).

    Returns ``{"points": (N, 3) float64}`` plus ``"colors"`` (N, 3) uint8 and ``"normals"``
    (N, 3) float64 when the file has them.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read PLY file ({exc.__class__.__name__})", path) from None
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise InputError("not a PLY file", path)
    body_start = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements, current = None, [], None
    for line in header:
        words = line.split()
        if not words:
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            current = [words[1], int(words[2]), []]
            elements.append(current)
        elif words[0] == "property" and current is not None:
            if words[1] == "list":
                current[2].append((words[-1], None))
            else:
                current[2].append((words[2], _PLY_TYPES.get(words[1])))
    if not elements or elements[0][0] != "vertex":
        raise InputError("PLY file has no vertex element first", path)
    _, count, props = elements[0]
    if any(t is None for _, t in props):
        raise InputError("unsupported PLY vertex property type", path)
    if fmt == "ascii":
        rows = data[body_start:].decode("ascii").split("\n")[:count]
        try:
            table = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64)
        except ValueError:
            raise InputError("malformed ASCII PLY body", path) from None
        if table.shape != (count, len(props)):
            raise InputError("truncated PLY file", path)
        columns = {name: table[:, j] for j, (name, _) in enumerate(props)}
    else:
        order = ">" if fmt == "binary_big_endian" else "<"
        dtype = np.dtype([(name, t.replace("<", order)) for name, t in props])
        if len(data) - body_start < dtype.itemsize * count:
            raise InputError("truncated PLY file", path)
        table = np.frombuffer(data, dtype=dtype, count=count, offset=body_start)
        columns = {name: table[name] for name, _ in props}
    if not {"x", "y", "z"} <= columns.keys():
        raise InputError("PLY vertices lack x, y, z", path)
    out = {"points": np.stack([columns[k] for k in "xyz"], axis=1).astype(np.float64)}
    if {"red", "green", "blue"} <= columns.keys():
        out["colors"] = np.stack([columns[k] for k in ("red", "green", "blue")], 1).astype(np.uint8)
    if {"nx", "ny", "nz"} <= columns.keys():
        out["normals"] = np.stack([columns[k] for k in ("nx", "ny", "nz")], 1).astype(np.float64)
    return out
