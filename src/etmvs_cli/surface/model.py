"""The model a person takes away: the cleaned mesh decimated to a face budget, textured from the
workspace's photos, written as ``model.obj`` (+ ``.mtl``, ``.png``) and ``model.glb``."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.poses.georeference import cameras_up
from etmvs_cli.surface.texture import TextureOptions, TexturedMesh, TextureView, texture_mesh

#: faces of the model by default: a GLB that a phone browser opens (a few MB of geometry)
DEFAULT_FACES = 200_000


@dataclass
class ModelOptions:
    """- ``faces``: decimate (quadric error) to at most this many faces before texturing.
    - ``texture``: see :class:`~etmvs_cli.surface.texture.TextureOptions`."""

    faces: int = DEFAULT_FACES
    texture: TextureOptions = field(default_factory=TextureOptions)

    def validate(self) -> None:
        if self.faces < 4:
            raise InputError(f"--faces must be at least 4, got {self.faces}")
        self.texture.validate()


@dataclass
class ModelResult:
    paths: dict[str, Path]
    mesh: TexturedMesh
    details: dict


def scene_views(scene_dir: str | Path, exclude: Sequence[int] = ()) -> list[TextureView]:
    """The photos and cameras of an MVSNet-layout scene (``images/%08d.jpg``, ``cams/``), as
    texture sources, in view order, without the views in ``exclude``."""
    from PIL import Image

    from etmvs_cli.io.mvsnet import read_cam

    scene_dir = Path(scene_dir)
    views = []
    for cam_path in sorted((scene_dir / "cams").glob("*_cam.txt")):
        view = int(cam_path.name.split("_")[0])
        if view in exclude:
            continue
        image_path = scene_dir / "images" / f"{view:08d}.jpg"
        if not image_path.is_file():
            raise InputError("the scene has a camera but no image for this view", image_path)
        cam = read_cam(cam_path, dtype=np.float64)
        with Image.open(image_path) as image:
            width, height = image.size
        views.append(TextureView(image_path, cam.intrinsic, cam.extrinsic, width, height))
    if not views:
        raise InputError("no cameras in the scene", scene_dir / "cams")
    return views


def decimate(mesh, faces: int):
    """``mesh`` (open3d) with at most ``faces`` faces (quadric error decimation); -> (mesh, seconds)."""
    started = time.perf_counter()
    if len(mesh.triangles) > faces:
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=faces)
        mesh.remove_unreferenced_vertices()
        mesh.remove_degenerate_triangles()
    return mesh, time.perf_counter() - started


def build_model(mesh_path: str | Path, scene_dir: str | Path, out_dir: str | Path, options: ModelOptions | None = None,
                progress: Callable[[int, int], None] | None = None, extras: dict | None = None) -> ModelResult:
    """Decimate the mesh at ``mesh_path``, texture it from the scene's photos and write
    ``out_dir/model.{obj,mtl,png,glb}``; ``extras``: JSON-able facts for the glTF asset's extras
    (the frame's georeference)."""
    import open3d as o3d

    from etmvs_cli.surface.export import viewer_orbit, write_glb, write_obj

    options = options or ModelOptions()
    options.validate()
    mesh_path = Path(mesh_path)
    if not mesh_path.is_file():
        raise InputError("no mesh to make a model of (run the mesh stage first)", mesh_path)
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    if len(mesh.triangles) == 0:
        raise InputError("the mesh has no face", mesh_path)
    views = scene_views(scene_dir)
    faces_before = len(mesh.triangles)
    mesh, decimate_seconds = decimate(mesh, options.faces)
    colours = np.asarray(mesh.vertex_colors) * 255 if mesh.has_vertex_colors() else None
    textured, report = texture_mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), views, options.texture,
                                    progress, colours)
    started = time.perf_counter()
    out_dir = Path(out_dir)
    obj, mtl, png = write_obj(out_dir, textured)
    up = cameras_up(np.stack([view.extrinsic[:3, :3] for view in views]))
    glb = write_glb(out_dir / "model.glb", textured, up=up,
                    extras={"faces": len(textured.triangles), "source": mesh_path.name, **(extras or {})})
    paths = {"obj": obj, "mtl": mtl, "texture": png, "glb": glb}
    details = {"faces_before": faces_before, "faces": len(textured.triangles), "vertices": len(textured.vertices),
               "texture_size": options.texture.size, "decimate_seconds": round(decimate_seconds, 3),
               "texture": report.as_dict(), "write_seconds": round(time.perf_counter() - started, 3),
               "bytes": {name: path.stat().st_size for name, path in paths.items()},
               "viewer_orbit_degrees": [round(angle, 2) for angle in viewer_orbit(
                   up, views[0].centre, 0.5 * (textured.vertices.min(axis=0) + textured.vertices.max(axis=0)))]}
    return ModelResult(paths=paths, mesh=textured, details=details)
