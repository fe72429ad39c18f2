"""Procedural scenes: textured shapes on a ground plane, in scene units of about a millimetre.

Three kinds, matching the camera rigs of :mod:`etmvs_cli.training.synth.rigs`:

- ``object``: a cluster of 2-7 shapes (about 150-350 units across) on a table plane, optionally
  with a backdrop wall, seen from a sphere cap as in DTU;
- ``room``: a floor, one to three distant walls and 5-14 shapes spread over a few metres,
  walked past by a hand-held camera;
- ``turntable``: the object cluster alone, no table, against the dark background, as on a
  turntable or a stand seen by the ``ring`` rig.

Shapes overlap and hide each other, so views see occlusions and thin structures. Each surface
carries a texture from :func:`etmvs_cli.training.synth.textures.draw_texture` (procedural or cut
from a photograph), mapped in 3-D
(triplanar), so a point looks the same from every view up to the lighting.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from etmvs_cli.training.synth.textures import TextureStyle, draw_texture

SCENE_KINDS = ("object", "room", "turntable")


@dataclass
class Surface:
    """One textured triangle mesh in world coordinates.

    ``vertices`` (N, 3) float32, ``triangles`` (M, 3) int32; ``vertex_normals`` (N, 3) when the
    surface is shaded smooth, else ``None`` (face normals). ``texture`` (T, T, 3) albedo;
    ``texture_frame`` (3, 4) maps a world point to texture space (one unit = one tile) for the
    triplanar look-up. ``specular`` strength and ``shininess`` of a Blinn-Phong highlight.
    ``foreground``: part of the object of interest (DTU-style masks keep only these).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    vertex_normals: np.ndarray | None
    texture: np.ndarray
    texture_frame: np.ndarray
    specular: float
    shininess: float
    foreground: bool


@dataclass
class SynthScene:
    """Everything the renderer needs: surfaces, the region of interest and the lighting.

    ``centre`` (3,) and ``radius``: a sphere holding the foreground, which rigs aim at.
    ``light_direction`` (3,) unit vector towards the main light; ``background`` (3,) colour of
    rays that hit nothing.
    """

    kind: str
    surfaces: list[Surface] = field(default_factory=list)
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 1.0
    light_direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    ambient: float = 0.3
    background: np.ndarray = field(default_factory=lambda: np.zeros(3))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random (3, 3) rotation matrix."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _blob(rng: np.random.Generator) -> o3d.geometry.TriangleMesh:
    """A unit sphere with smooth random radial bumps."""
    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=40)
    v = np.asarray(mesh.vertices)
    bump = np.zeros(len(v))
    for _ in range(int(rng.integers(2, 6))):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        bump += rng.uniform(-0.25, 0.35) * np.exp((v @ direction - 1.0) * rng.uniform(1.5, 6.0))
    mesh.vertices = o3d.utility.Vector3dVector(v * (1.0 + bump)[:, None])
    return mesh


def _unit_shape(rng: np.random.Generator, kind: str) -> tuple[o3d.geometry.TriangleMesh, bool]:
    """A shape of about unit size centred at the origin, and whether to shade it smooth."""
    if kind == "box":
        return o3d.geometry.TriangleMesh.create_box(1, 1, 1).translate((-0.5, -0.5, -0.5)), False
    if kind == "sphere":
        return o3d.geometry.TriangleMesh.create_sphere(0.5, resolution=40), True
    if kind == "cylinder":
        return o3d.geometry.TriangleMesh.create_cylinder(0.5, 1.0, resolution=48, split=1), False
    if kind == "cone":
        return o3d.geometry.TriangleMesh.create_cone(0.5, 1.0, resolution=48).translate((0, 0, -0.5)), False
    if kind == "torus":
        ratio = rng.uniform(0.15, 0.4)
        return o3d.geometry.TriangleMesh.create_torus(0.5 - ratio * 0.5, ratio * 0.5, 48, 24), True
    if kind == "polyhedron":
        make = [o3d.geometry.TriangleMesh.create_tetrahedron, o3d.geometry.TriangleMesh.create_octahedron,
                o3d.geometry.TriangleMesh.create_icosahedron][int(rng.integers(0, 3))]
        return make(0.5), False
    if kind == "blob":
        return _blob(rng).scale(0.5, center=(0, 0, 0)), True
    if kind == "plate":  # a thin sheet: a hard, thin structure
        return o3d.geometry.TriangleMesh.create_box(1, 1, 0.04).translate((-0.5, -0.5, -0.02)), False
    raise ValueError(f"unknown shape {kind!r}")


SHAPES = ("box", "sphere", "cylinder", "cone", "torus", "polyhedron", "blob", "plate")


def _texture_frame(rng: np.random.Generator, tile: float) -> np.ndarray:
    """(3, 4) world -> texture coordinates: a random rotation, offset and ``tile`` units per tile."""
    frame = np.zeros((3, 4))
    frame[:, :3] = random_rotation(rng) / tile
    frame[:, 3] = rng.uniform(0, 1, 3)
    return frame


def _surface(rng: np.random.Generator, mesh: o3d.geometry.TriangleMesh, smooth: bool, tile: float,
             foreground: bool, texture: TextureStyle) -> Surface:
    mesh.compute_vertex_normals()
    shiny = rng.random() < 0.35
    return Surface(
        vertices=np.asarray(mesh.vertices, dtype=np.float32),
        triangles=np.asarray(mesh.triangles, dtype=np.int32),
        vertex_normals=np.asarray(mesh.vertex_normals, dtype=np.float32) if smooth else None,
        texture=draw_texture(rng, texture),
        texture_frame=_texture_frame(rng, tile),
        specular=float(rng.uniform(0.1, 0.5)) if shiny else 0.0,
        shininess=float(rng.uniform(8.0, 64.0)),
        foreground=foreground,
    )


def _placed_shape(rng: np.random.Generator, size: float, position: np.ndarray) -> tuple[o3d.geometry.TriangleMesh, bool]:
    kind = SHAPES[int(rng.choice(len(SHAPES), p=[0.2, 0.14, 0.14, 0.1, 0.1, 0.1, 0.14, 0.08]))]
    mesh, smooth = _unit_shape(rng, kind)
    scale = size * rng.uniform(0.5, 1.3, 3)
    if kind in ("sphere", "torus") and rng.random() < 0.5:
        scale[:] = size
    mesh.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices) * scale)
    mesh.rotate(random_rotation(rng), center=(0, 0, 0))
    mesh.translate(position)
    return mesh, smooth


def _ground(half: float, height: float) -> o3d.geometry.TriangleMesh:
    """A square ``2 half`` wide at ``z = height`` (two triangles)."""
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(
        np.array([[-half, -half, height], [half, -half, height], [half, half, height], [-half, half, height]]))
    mesh.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
    return mesh


def _wall(centre: np.ndarray, normal: np.ndarray, width: float, height: float) -> o3d.geometry.TriangleMesh:
    """A vertical rectangle facing ``normal`` (horizontal), standing on ``centre``'s height."""
    normal = normal / np.linalg.norm(normal)
    side = np.cross([0.0, 0.0, 1.0], normal)
    up = np.array([0.0, 0.0, 1.0])
    corners = [centre - side * width / 2, centre + side * width / 2,
               centre + side * width / 2 + up * height, centre - side * width / 2 + up * height]
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(np.array(corners))
    mesh.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
    return mesh


def _light(rng: np.random.Generator) -> np.ndarray:
    elevation = np.radians(rng.uniform(25, 80))
    azimuth = rng.uniform(0, 2 * np.pi)
    return np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])


def build_scene(rng: np.random.Generator, kind: str, texture: TextureStyle = TextureStyle()) -> SynthScene:
    """Draw one scene of ``kind`` (one of :data:`SCENE_KINDS`) from ``rng``."""
    if kind == "object":
        return _object_scene(rng, texture)
    if kind == "turntable":
        return _object_scene(rng, texture, table=False)
    if kind == "room":
        return _room_scene(rng, texture)
    raise ValueError(f"scene kind must be one of {SCENE_KINDS}, got {kind!r}")


def _object_scene(rng: np.random.Generator, texture: TextureStyle, table: bool = True) -> SynthScene:
    scene = SynthScene(kind="object" if table else "turntable", light_direction=_light(rng),
                       ambient=float(rng.uniform(0.15, 0.45)), background=rng.uniform(0.0, 0.25, 3))
    extent = rng.uniform(150.0, 350.0)
    count = int(rng.integers(2, 8))
    for index in range(count):
        size = extent * (rng.uniform(0.35, 0.7) if index == 0 else rng.uniform(0.12, 0.45))
        xy = rng.normal(0.0, extent * 0.22, 2) if index else rng.normal(0.0, extent * 0.05, 2)
        z = size * rng.uniform(0.2, 0.6) if rng.random() < 0.8 else rng.uniform(0.3, 1.0) * extent * 0.5
        mesh, smooth = _placed_shape(rng, size, np.array([xy[0], xy[1], z]))
        scene.surfaces.append(_surface(rng, mesh, smooth, rng.uniform(60, 300), True, texture))
    if table:
        ground = _ground(extent * 3.0, 0.0)
        scene.surfaces.append(_surface(rng, ground, False, rng.uniform(100, 400), False, texture))
    else:
        scene.background = scene.background * 0.02  # a dark studio backdrop
    scene.centre = np.array([0.0, 0.0, extent * 0.2])
    scene.radius = extent * 0.6
    return scene


def _room_scene(rng: np.random.Generator, texture: TextureStyle) -> SynthScene:
    scene = SynthScene(kind="room", light_direction=_light(rng), ambient=float(rng.uniform(0.25, 0.5)),
                       background=rng.uniform(0.3, 0.8, 3))
    extent = rng.uniform(1200.0, 3000.0)
    floor = _ground(extent * 3.5, 0.0)
    scene.surfaces.append(_surface(rng, floor, False, rng.uniform(200, 800), False, texture))
    for _ in range(int(rng.integers(1, 4))):
        azimuth = rng.uniform(0, 2 * np.pi)
        normal = -np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        wall = _wall(-normal * extent * rng.uniform(2.0, 3.0), normal, extent * 6.0, extent * rng.uniform(0.5, 1.2))
        scene.surfaces.append(_surface(rng, wall, False, rng.uniform(200, 800), False, texture))
    for _ in range(int(rng.integers(5, 15))):
        size = extent * rng.uniform(0.05, 0.25)
        xy = rng.uniform(-0.45, 0.45, 2) * extent
        z = size * rng.uniform(0.2, 0.6) if rng.random() < 0.75 else rng.uniform(0.1, 0.4) * extent
        mesh, smooth = _placed_shape(rng, size, np.array([xy[0], xy[1], z]))
        scene.surfaces.append(_surface(rng, mesh, smooth, rng.uniform(100, 500), True, texture))
    scene.centre = np.array([0.0, 0.0, extent * 0.1])
    scene.radius = extent * 0.35
    return scene


def add_backdrop(rng: np.random.Generator, scene: SynthScene, eyes: np.ndarray,
                 texture: TextureStyle = TextureStyle()) -> None:
    """Stand a textured wall behind an ``object`` scene, on the far side from the cameras.

    ``eyes`` (V, 3) are the camera centres; the wall faces their mean direction from the scene
    centre, so that no camera stands behind it.
    """
    toward = (eyes - scene.centre).mean(axis=0)
    toward[2] = 0.0
    if np.linalg.norm(toward) < 1e-9:
        return
    toward /= np.linalg.norm(toward)
    extent = scene.radius / 0.6
    base = scene.centre * np.array([1.0, 1.0, 0.0]) - toward * scene.radius * rng.uniform(1.5, 3.0)
    wall = _wall(base, toward, extent * 8, extent * 4)
    scene.surfaces.append(_surface(rng, wall, False, rng.uniform(100, 400), False, texture))
