"""TUM RGB-D sequences (Sturm et al., IROS 2012) as MVSNet-layout scenes with depth.

A sequence folder holds ``rgb/*.png`` (640 x 480, as the camera wrote them, distorted),
``depth/*.png`` (16-bit, registered to the colour image, metres = value / 5000, 0 = no
reading), ``assoc.txt`` (per frame: colour time stamp and file, depth time stamp and file) and
``groundtruth.txt`` (motion-capture poses ``t tx ty tz qx qy qz qw``, camera to world, metres).

The scene: each frame's colour image and depth undistorted onto the same pinhole camera (the
colour image bilinearly, the depth by nearest pixel: undistortion moves pixels, not depths),
``cams/`` with the world-to-camera pose at the depth time stamp (the nearest ground-truth pose
within :data:`MAX_POSE_GAP` seconds) and a depth range from the frame's own readings,
``pair.txt`` ranked by MVSNet's triangulation-angle score over points lifted from the depth
maps, and ``depth_gt/%08d.npy`` (float32 metres, 0 where unknown), so that ``etmvs train``, the
depth evaluation and the benchmarks read it as any MVSNet scene with depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import atomic_path, write_failed
from etmvs_cli.io.mvsnet import CamFile, write_cam, write_pair

#: The fr1 colour camera, from the benchmark's documentation: fx, fy, cx, cy and OpenCV's
#: k1, k2, p1, p2, k3.
FR1_INTRINSICS = (517.3, 516.5, 318.6, 255.3)
FR1_DISTORTION = (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
DEPTH_SCALE = 5000.0
#: A frame whose depth time stamp has no ground-truth pose this close (seconds) is refused.
MAX_POSE_GAP = 0.02
NUM_PLANES = 192
#: Every this many pixels of each depth map is lifted to a point for the view selection.
POINT_STRIDE = 16


@dataclass(frozen=True)
class Frame:
    """One frame: its colour and depth files, and its camera-to-world pose (4, 4)."""

    rgb: Path
    depth: Path
    camera_to_world: np.ndarray


def quaternion_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """The (3, 3) rotation of a unit quaternion (normalised first)."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _numbers(path: Path, count: int) -> list[tuple[list[str], int]]:
    """The non-comment lines of a TUM text file split in fields, with their line numbers."""
    if not path.is_file():
        raise InputError("missing (a TUM RGB-D sequence has assoc.txt and groundtruth.txt)", path)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < count:
            raise InputError(f"line {number}: expected {count} fields, got {len(fields)}", path)
        rows.append((fields, number))
    return rows


def read_sequence(folder: str | Path) -> list[Frame]:
    """The frames of ``assoc.txt`` with their ground-truth poses; :class:`InputError` naming the
    file and line at fault."""
    folder = Path(folder)
    poses = []
    for fields, number in _numbers(folder / "groundtruth.txt", 8):
        try:
            values = [float(v) for v in fields[:8]]
        except ValueError:
            raise InputError(f"line {number}: expected 't tx ty tz qx qy qz qw'", folder / "groundtruth.txt") from None
        pose = np.eye(4)
        pose[:3, :3] = quaternion_matrix(*values[4:8])
        pose[:3, 3] = values[1:4]
        poses.append((values[0], pose))
    if not poses:
        raise InputError("no pose", folder / "groundtruth.txt")
    stamps = np.array([stamp for stamp, _ in poses])
    frames = []
    for fields, number in _numbers(folder / "assoc.txt", 4):
        try:
            depth_stamp = float(fields[2])
        except ValueError:
            raise InputError(f"line {number}: expected 'time rgb/FILE time depth/FILE'", folder / "assoc.txt") from None
        nearest = int(np.argmin(np.abs(stamps - depth_stamp)))
        if abs(stamps[nearest] - depth_stamp) > MAX_POSE_GAP:
            raise InputError(f"line {number}: no ground-truth pose within {MAX_POSE_GAP} s of {fields[2]}",
                             folder / "assoc.txt")
        frames.append(Frame(folder / fields[1], folder / fields[3], poses[nearest][1]))
    if len(frames) < 2:
        raise InputError(f"{len(frames)} frame(s): a scene needs at least 2", folder / "assoc.txt")
    return frames


def write_sequence_scene(folder: str | Path, out_dir: str | Path, num_sources: int = 10,
                         intrinsics: tuple[float, float, float, float] = FR1_INTRINSICS,
                         distortion: tuple[float, ...] = FR1_DISTORTION) -> Path:
    """The sequence in ``folder`` as an MVSNet-layout scene with ``depth_gt/`` in ``out_dir``."""
    from etmvs_cli.geometry.view_selection import depth_range_from_depths, pair_scores, select_sources

    frames = read_sequence(folder)
    out_dir = Path(out_dir)
    fx, fy, cx, cy = intrinsics
    camera = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    maps = None
    extrinsics, depths = [], []
    for view, frame in enumerate(frames):
        image = cv2.imread(str(frame.rgb), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError("cannot read image (missing, truncated or not an image)", frame.rgb)
        raw = cv2.imread(str(frame.depth), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16 or raw.shape != image.shape[:2]:
            raise InputError("expected a 16-bit depth image of the colour image's size", frame.depth)
        if maps is None:
            height, width = raw.shape
            maps = cv2.initUndistortRectifyMap(camera, np.array(distortion), None, camera, (width, height),
                                               cv2.CV_32FC1)
        image = cv2.remap(image, *maps, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        depth = cv2.remap(raw, *maps, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        depth = depth.astype(np.float32) / np.float32(DEPTH_SCALE)
        target = out_dir / "images" / f"{view:08d}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as tmp:
            if not cv2.imwrite(str(tmp), image):
                raise write_failed(target)
        extrinsics.append(np.linalg.inv(frame.camera_to_world))
        depths.append(depth)
    (out_dir / "depth_gt").mkdir(parents=True, exist_ok=True)
    for view, (extrinsic, depth) in enumerate(zip(extrinsics, depths)):
        known = depth[depth > 0]
        if known.size == 0:
            raise InputError("the depth image holds no reading", frames[view].depth)
        depth_min, depth_max = depth_range_from_depths(known, margin=0.1)
        write_cam(out_dir / "cams" / f"{view:08d}_cam.txt",
                  CamFile(extrinsic, camera, depth_min, (depth_max - depth_min) / NUM_PLANES, NUM_PLANES, depth_max))
        with atomic_path(out_dir / "depth_gt" / f"{view:08d}.npy") as tmp:
            with open(tmp, "wb") as handle:
                np.save(handle, depth)
    to_world = [frame.camera_to_world for frame in frames]
    points, observations = _lifted_points(camera, to_world, extrinsics, depths)
    centers = np.array([pose[:3, 3] for pose in to_world])
    write_pair(out_dir / "pair.txt", select_sources(pair_scores(centers, points, observations), num_sources))
    return out_dir


def _lifted_points(camera: np.ndarray, to_world: list[np.ndarray], extrinsics: list[np.ndarray],
                   depths: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Points (P, 3) lifted from every :data:`POINT_STRIDE`-th pixel of each depth map (its
    camera-to-world pose in ``to_world``), and per view the indices of the points it sees
    (world-to-camera ``extrinsics``): inside the image, in front, and within 5 % of its own
    depth reading there."""
    from etmvs_cli.geometry.view_selection import project

    height, width = depths[0].shape
    rows, cols = np.mgrid[0:height:POINT_STRIDE, 0:width:POINT_STRIDE]
    rays = np.linalg.inv(camera)
    lifted = []
    for pose, depth in zip(to_world, depths):
        z = depth[rows, cols]
        keep = z > 0
        camera_points = rays @ (np.stack([cols[keep], rows[keep], np.ones(keep.sum())]) * z[keep])
        lifted.append(camera_points.T @ pose[:3, :3].T + pose[:3, 3])
    points = np.concatenate(lifted)
    observations = []
    for extrinsic, depth in zip(extrinsics, depths):
        pixels, z = project(camera, extrinsic, points)
        with np.errstate(invalid="ignore"):
            u, v = (np.round(pixels[:, axis]).astype(np.int64) for axis in (0, 1))
        inside = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        reading = np.zeros_like(z)
        reading[inside] = depth[v[inside], u[inside]]
        seen = inside & (reading > 0) & (np.abs(reading - z) <= 0.05 * z)
        observations.append(np.flatnonzero(seen))
    return points, observations
