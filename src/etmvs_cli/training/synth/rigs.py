"""Camera rigs: where the synthetic views stand and what they look at.

- ``dtu``: cameras on a sphere cap around the scene centre, in rows of equal elevation, all
  looking at the centre without roll, like the robot-arm positions of the DTU data set;
- ``handheld``: a walk along a smooth path past or around the scene, each frame aimed at a
  slowly wandering point, with roll, distance and height changing from frame to frame;
- ``ring``: a turntable capture, like the Middlebury multi-view rings: a long lens (8-20 degrees
  across) at one elevation, neighbours 10-25 degrees apart around the object, which fills a
  narrow depth range.

Cameras follow the MVSNet/OpenCV convention: world-to-camera ``[R | t]``, ``+z`` forward,
``+x`` right, ``+y`` down; a pixel's integer coordinates ``(x, y)`` are where its ray passes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RIGS = ("dtu", "handheld", "ring")


@dataclass
class Camera:
    """A pinhole camera: ``intrinsic`` (3, 3) for a ``height x width`` image, ``extrinsic`` (4, 4)."""

    intrinsic: np.ndarray
    extrinsic: np.ndarray
    height: int
    width: int

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        rot, trans = self.extrinsic[:3, :3], self.extrinsic[:3, 3]
        return -rot.T @ trans


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """(4, 4) world-to-camera extrinsic of a camera at ``eye`` looking at ``target``, world ``+z`` up.

    ``roll`` in radians turns the image about the viewing direction.
    """
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    up = np.array([0.0, 0.0, 1.0])
    if abs(forward @ up) > 0.999:  # looking straight down or up: any horizontal right vector
        up = np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    cos_r, sin_r = np.cos(roll), np.sin(roll)
    right, down = cos_r * right + sin_r * down, -sin_r * right + cos_r * down
    rot = np.stack([right, down, forward])
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = rot
    extrinsic[:3, 3] = -rot @ eye
    return extrinsic


def pinhole(height: int, width: int, fov_x_deg: float, rng: np.random.Generator | None = None) -> np.ndarray:
    """(3, 3) intrinsic with square pixels, horizontal field of view ``fov_x_deg`` and the
    principal point near the image centre (moved by up to 2% of the size when ``rng`` is given)."""
    focal = (width / 2.0) / np.tan(np.radians(fov_x_deg) / 2.0)
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    if rng is not None:
        cx += rng.uniform(-0.02, 0.02) * width
        cy += rng.uniform(-0.02, 0.02) * height
    return np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])


def on_sphere(centre: np.ndarray, distance: float, azimuth: float, elevation: float) -> np.ndarray:
    """(3,) the point ``distance`` from ``centre`` at ``azimuth`` about world ``+z`` and
    ``elevation`` above the horizontal plane (radians)."""
    return centre + distance * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                         np.sin(elevation)])


def dtu_rig(rng: np.random.Generator, centre: np.ndarray, radius: float, views: int, height: int,
            width: int) -> list[Camera]:
    """``views`` cameras on a sphere cap around ``centre``, framing a sphere of ``radius``."""
    fov = rng.uniform(28.0, 48.0)
    intrinsic = pinhole(height, width, fov, rng)
    half_fov = np.radians(min(fov, fov * height / width)) / 2.0
    distance = radius / np.sin(half_fov) * rng.uniform(0.9, 1.3)
    rows = max(1, int(round(np.sqrt(views / 2.5))))
    per_row = int(np.ceil(views / rows))
    elevations = np.radians(np.linspace(rng.uniform(15, 30), rng.uniform(50, 70), rows))
    span = np.radians(rng.uniform(90, 170))
    start = rng.uniform(0, 2 * np.pi)
    cameras = []
    for index in range(views):
        row, column = divmod(index, per_row)
        row = min(row, rows - 1)
        azimuth = start + span * (column / max(per_row - 1, 1) - 0.5) + rng.normal(0, 0.01)
        elevation = elevations[row] + rng.normal(0, 0.01)
        eye = on_sphere(centre, distance, azimuth, elevation)
        cameras.append(Camera(intrinsic, look_at(eye, centre + rng.normal(0, radius * 0.02, 3)), height, width))
    return cameras


def handheld_rig(rng: np.random.Generator, centre: np.ndarray, radius: float, views: int, height: int,
                 width: int) -> list[Camera]:
    """``views`` frames of a hand-held walk around (orbit) or past (sweep) the scene."""
    fov = rng.uniform(45.0, 70.0)
    intrinsic = pinhole(height, width, fov, rng)
    half_fov = np.radians(min(fov, fov * height / width)) / 2.0
    distance = radius / np.tan(half_fov) * rng.uniform(0.6, 1.2)
    walk = rng.normal(0, 1, (views, 3)).cumsum(axis=0)
    walk -= walk.mean(axis=0)
    wander = radius * rng.uniform(0.02, 0.08) * walk / np.sqrt(max(views, 1))
    aim_walk = rng.normal(0, 1, (views, 3)).cumsum(axis=0)
    aim = centre + radius * 0.3 * (aim_walk - aim_walk.mean(axis=0)) / np.sqrt(max(views, 1))
    t = np.linspace(-0.5, 0.5, views)
    height_base = rng.uniform(0.2, 0.9)
    cameras = []
    if rng.random() < 0.6:  # orbit: an arc around the scene
        span = np.radians(rng.uniform(40, 150))
        start = rng.uniform(0, 2 * np.pi)
        for index in range(views):
            azimuth = start + span * t[index]
            dist = distance * (1.0 + 0.15 * np.sin(3.0 * t[index] + rng.uniform(0, 1)))
            eye = centre + np.array([dist * np.cos(azimuth), dist * np.sin(azimuth),
                                     dist * height_base]) + wander[index]
            roll = np.radians(rng.normal(0, 4))
            cameras.append(Camera(intrinsic, look_at(eye, aim[index], roll), height, width))
    else:  # sweep: walk sideways past the scene, looking at it
        heading = rng.uniform(0, 2 * np.pi)
        toward = np.array([np.cos(heading), np.sin(heading), 0.0])
        side = np.array([-toward[1], toward[0], 0.0])
        length = distance * rng.uniform(0.4, 1.2)
        for index in range(views):
            eye = (centre - toward * distance + side * length * t[index]
                   + np.array([0.0, 0.0, distance * height_base * 0.7]) + wander[index])
            roll = np.radians(rng.normal(0, 4))
            cameras.append(Camera(intrinsic, look_at(eye, aim[index], roll), height, width))
    return cameras


def ring_rig(rng: np.random.Generator, centre: np.ndarray, radius: float, views: int, height: int,
             width: int) -> list[Camera]:
    """``views`` long-lens cameras on a circle around ``centre``, close enough that a sphere of
    ``radius`` overfills the frame a little, 10-25 degrees apart (evenly around the whole
    circle where that many views would go round it more than once)."""
    fov = rng.uniform(8.0, 20.0)
    intrinsic = pinhole(height, width, fov, rng)
    half_fov = np.radians(min(fov, fov * height / width)) / 2.0
    distance = radius / np.sin(half_fov) * rng.uniform(0.6, 0.9)
    elevation = np.radians(rng.uniform(10.0, 45.0))
    step = min(np.radians(rng.uniform(10.0, 25.0)), 2 * np.pi / views)
    start = rng.uniform(0, 2 * np.pi)
    cameras = []
    for index in range(views):
        azimuth = start + step * index + rng.normal(0, 0.01)
        tilt = elevation + rng.normal(0, 0.01)
        eye = on_sphere(centre, distance, azimuth, tilt)
        cameras.append(Camera(intrinsic, look_at(eye, centre + rng.normal(0, radius * 0.02, 3)), height, width))
    return cameras


def make_rig(rng: np.random.Generator, rig: str, centre: np.ndarray, radius: float, views: int, height: int,
             width: int) -> list[Camera]:
    """Dispatch on ``rig`` (one of :data:`RIGS`)."""
    if rig == "dtu":
        return dtu_rig(rng, centre, radius, views, height, width)
    if rig == "handheld":
        return handheld_rig(rng, centre, radius, views, height, width)
    if rig == "ring":
        return ring_rig(rng, centre, radius, views, height, width)
    raise ValueError(f"rig must be one of {RIGS}, got {rig!r}")
