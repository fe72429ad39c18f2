"""A textured mesh as files: Wavefront OBJ with its MTL and PNG texture, and binary glTF 2.0
(GLB: one file, the texture embedded).

Both hold the mesh in the workspace's coordinates (those of ``fused.ply`` and ``mesh.ply``).
The GLB's one node also carries a rotation that turns the cameras' mean "up" to glTF's +Y, so
that viewers show the model upright; its material is unlit (``KHR_materials_unlit``), since the
photos' light is already in the texture.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path
from etmvs_cli.surface.texture import TexturedMesh

GLB_MAGIC = 0x46546C67  # "glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
#: JPEG quality of the texture embedded in the GLB (the OBJ's texture is a lossless PNG)
GLB_JPEG_QUALITY = 90


def _encode(texture_rgb: np.ndarray, suffix: str, params: list[int] | None = None) -> bytes:
    ok, data = cv2.imencode(suffix, np.ascontiguousarray(texture_rgb[:, :, ::-1]), params or [])
    if not ok:
        raise InputError(f"cannot encode the texture as {suffix}")
    return data.tobytes()


def _write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_obj(folder: str | Path, mesh: TexturedMesh, name: str = "model") -> list[Path]:
    """``folder/name.obj``, ``name.mtl`` and ``name.png``; returns the three paths. OBJ's texture
    coordinates have v up, so v is flipped from the mesh's (glTF's) convention."""
    folder = Path(folder)
    obj, mtl, png = folder / f"{name}.obj", folder / f"{name}.mtl", folder / f"{name}.png"
    _write_bytes(png, _encode(mesh.texture, ".png", [cv2.IMWRITE_PNG_COMPRESSION, 6]))
    _write_bytes(mtl, (f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {png.name}\n").encode())
    uv = np.column_stack([mesh.uvs[:, 0], 1.0 - mesh.uvs[:, 1]])
    faces = mesh.triangles + 1
    with atomic_path(obj) as tmp, open(tmp, "w") as handle:
        handle.write(f"# etmvs textured mesh: {len(mesh.vertices)} vertices, {len(mesh.triangles)} faces\n")
        handle.write(f"mtllib {mtl.name}\nusemtl {name}\n")
        np.savetxt(handle, mesh.vertices, fmt="v %.6f %.6f %.6f")
        np.savetxt(handle, uv, fmt="vt %.6f %.6f")
        np.savetxt(handle, mesh.normals, fmt="vn %.4f %.4f %.4f")
        np.savetxt(handle, np.repeat(faces, 3, axis=1), fmt="f %d/%d/%d %d/%d/%d %d/%d/%d")
    return [obj, mtl, png]


def upright_rotation(up: np.ndarray) -> np.ndarray:
    """(3,) an "up" direction -> (4,) unit quaternion (x, y, z, w) turning it onto +Y."""
    up = np.asarray(up, np.float64)
    up = up / max(np.linalg.norm(up), 1e-30)
    target = np.array([0.0, 1.0, 0.0])
    axis = np.cross(up, target)
    cosine = float(np.dot(up, target))
    if np.linalg.norm(axis) < 1e-9:
        return np.array([0.0, 0.0, 0.0, 1.0]) if cosine > 0 else np.array([1.0, 0.0, 0.0, 0.0])
    half = np.arccos(np.clip(cosine, -1.0, 1.0)) / 2
    return np.append(axis / np.linalg.norm(axis) * np.sin(half), np.cos(half))


def viewer_orbit(up: np.ndarray, camera_centre: np.ndarray, model_centre: np.ndarray) -> tuple[float, float]:
    """Where a viewer's orbiting camera should start to see the model as a camera at
    ``camera_centre`` saw it, once turned by :func:`upright_rotation` of ``up``: (azimuth about
    +Y from +Z towards +X, polar angle from +Y), in degrees (model-viewer's camera-orbit)."""
    from scipy.spatial.transform import Rotation

    direction = Rotation.from_quat(upright_rotation(up)).apply(np.asarray(camera_centre) - np.asarray(model_centre))
    length = max(float(np.linalg.norm(direction)), 1e-30)
    return (float(np.degrees(np.arctan2(direction[0], direction[2]))),
            float(np.degrees(np.arccos(np.clip(direction[1] / length, -1.0, 1.0)))))


def glb_bytes(mesh: TexturedMesh, up: np.ndarray | None = None, extras: dict | None = None) -> bytes:
    """The mesh as a GLB: positions (with their bounds), normals, texture coordinates, 32-bit
    indices and the texture as JPEG, in one buffer. ``up`` (3,): the direction to show as up.
    ``extras``: JSON-able facts carried in the asset's ``extras``."""
    positions = np.ascontiguousarray(mesh.vertices, np.float32)
    arrays = [positions, np.ascontiguousarray(mesh.normals, np.float32),
              np.ascontiguousarray(mesh.uvs, np.float32), np.ascontiguousarray(mesh.triangles, np.uint32)]
    image = _encode(mesh.texture, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, GLB_JPEG_QUALITY])
    blobs, views, offset = [], [], 0
    for index, blob in enumerate([a.tobytes() for a in arrays] + [image]):
        view = {"buffer": 0, "byteOffset": offset, "byteLength": len(blob)}
        if index < 3:
            view["target"] = 34962  # ARRAY_BUFFER
        elif index == 3:
            view["target"] = 34963  # ELEMENT_ARRAY_BUFFER
        views.append(view)
        padded = blob + b"\0" * (-len(blob) % 4)
        blobs.append(padded)
        offset += len(padded)
    count = len(positions)
    accessors = [
        {"bufferView": 0, "componentType": 5126, "count": count, "type": "VEC3",
         "min": positions.min(axis=0).tolist(), "max": positions.max(axis=0).tolist()},
        {"bufferView": 1, "componentType": 5126, "count": count, "type": "VEC3"},
        {"bufferView": 2, "componentType": 5126, "count": count, "type": "VEC2"},
        {"bufferView": 3, "componentType": 5125, "count": int(mesh.triangles.size), "type": "SCALAR"},
    ]
    node = {"mesh": 0, "name": "model"}
    if up is not None:
        node["rotation"] = upright_rotation(up).tolist()
    document = {
        "asset": {"version": "2.0", "generator": "etmvs", **({"extras": extras} if extras else {})},
        "extensionsUsed": ["KHR_materials_unlit"],
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [node],
        "meshes": [{"name": "model", "primitives": [{
            "attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2}, "indices": 3, "material": 0, "mode": 4}]}],
        "materials": [{"name": "photos", "doubleSided": True, "extensions": {"KHR_materials_unlit": {}},
                       "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                                "roughnessFactor": 1.0}}],
        "textures": [{"sampler": 0, "source": 0}],
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}],
        "images": [{"bufferView": 4, "mimeType": "image/jpeg"}],
        "accessors": accessors, "bufferViews": views, "buffers": [{"byteLength": offset}],
    }
    text = json.dumps(document, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary = b"".join(blobs)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join([struct.pack("<III", GLB_MAGIC, 2, total), struct.pack("<II", len(text), CHUNK_JSON), text,
                     struct.pack("<II", len(binary), CHUNK_BIN), binary])


def write_glb(path: str | Path, mesh: TexturedMesh, up: np.ndarray | None = None,
              extras: dict | None = None) -> Path:
    """Write :func:`glb_bytes` atomically to ``path``."""
    path = Path(path)
    _write_bytes(path, glb_bytes(mesh, up, extras))
    return path


def read_glb_json(path: str | Path) -> dict:
    """The JSON chunk of a GLB (for a check or a test); :class:`InputError` if it is none."""
    data = Path(path).read_bytes()
    if len(data) < 20 or struct.unpack_from("<I", data)[0] != GLB_MAGIC:
        raise InputError("not a binary glTF file", path)
    length, kind = struct.unpack_from("<II", data, 12)
    if kind != CHUNK_JSON:
        raise InputError("binary glTF without a JSON chunk first", path)
    return json.loads(data[20:20 + length])
