"""Camera trajectories in the ``.log`` format of Tanks and Temples (and of the Redwood data sets).

A ``.log`` file holds one record of five lines per camera: three integers (the frame number,
the frame number again or -1 where the camera was not reconstructed, and 0), then the 4 x 4
camera-to-world matrix, one row per line::

    0 0 0
    r00 r01 r02 cx
    r10 r11 r12 cy
    r20 r21 r22 cz
    0 0 0 1

The benchmark pairs the i-th camera of a reconstruction's log with the i-th camera of its
reference, so a log has a record for every input image, in the order of the image names;
an image without a pose keeps the identity matrix and a -1.

``X_mapping_reference.txt`` says which video frames a log of every frame samples: two counts
(sampled frames, all frames), then one ``sampled-index frame-number`` pair per line (1-based).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from etmvs_cli.errors import InputError
from etmvs_cli.io.atomic import write_text_atomic


@dataclass(frozen=True)
class Trajectory:
    """N cameras: ``metadata`` (N, 3) int64, ``poses`` (N, 4, 4) float64 camera-to-world."""

    metadata: np.ndarray
    poses: np.ndarray

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def centers(self) -> np.ndarray:
        """(N, 3) camera centres (the translation column of each pose)."""
        return self.poses[:, :3, 3]


def read_log(path: str | Path) -> Trajectory:
    """Read a ``.log`` trajectory; :class:`InputError` naming the file and line where it is malformed."""
    path = Path(path)
    if not path.is_file():
        raise InputError("trajectory file not found", path)
    try:
        lines = [line for line in path.read_text().splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read trajectory ({exc.__class__.__name__})", path) from None
    if not lines or len(lines) % 5:
        raise InputError(f"a .log trajectory has 5 lines per camera; found {len(lines)} non-empty lines", path)
    metadata, poses = [], []
    for start in range(0, len(lines), 5):
        try:
            header = [int(v) for v in lines[start].split()]
            rows = [[float(v) for v in line.split()] for line in lines[start + 1:start + 5]]
        except ValueError:
            raise InputError(f"malformed record of camera {start // 5} (line {start + 1} on)", path) from None
        if len(header) != 3 or any(len(row) != 4 for row in rows):
            raise InputError(f"camera {start // 5}: expected 3 integers then 4 rows of 4 numbers "
                             f"(line {start + 1} on)", path)
        metadata.append(header)
        poses.append(rows)
    poses = np.array(poses, dtype=np.float64)
    if not np.isfinite(poses).all():
        raise InputError("trajectory holds a non-finite number", path)
    return Trajectory(np.array(metadata, dtype=np.int64), poses)


def format_log(trajectory: Trajectory) -> str:
    """The text of a ``.log`` file (12 decimals, as the benchmark's own converters write)."""
    out = []
    for meta, pose in zip(trajectory.metadata, trajectory.poses):
        out.append(" ".join(str(int(v)) for v in meta))
        out.extend(" ".join(f"{v:.12f}" for v in row) for row in pose)
    return "\n".join(out) + "\n"


def write_log(path: str | Path, trajectory: Trajectory) -> None:
    write_text_atomic(path, format_log(trajectory))


def trajectory_from_extrinsics(
    names: Sequence[str], world_to_camera: np.ndarray, all_names: Sequence[str] | None = None
) -> Trajectory:
    """The trajectory of posed images ``names`` with ``world_to_camera`` (V, 4, 4) matrices.

    Records follow the sorted names of ``all_names`` (default: ``names``); an image of
    ``all_names`` without a pose gets the identity matrix and ``k -1 0``, as the benchmark's
    converters write it.
    """
    world_to_camera = np.asarray(world_to_camera, dtype=np.float64).reshape(len(names), 4, 4)
    camera_to_world = dict(zip(names, np.linalg.inv(world_to_camera)))
    ordered = sorted(set(all_names if all_names is not None else names) | set(names))
    metadata = np.array([[k, k if name in camera_to_world else -1, 0] for k, name in enumerate(ordered)],
                        dtype=np.int64).reshape(-1, 3)
    poses = np.array([camera_to_world.get(name, np.eye(4)) for name in ordered]).reshape(-1, 4, 4)
    return Trajectory(metadata, poses)


def read_mapping_reference(path: str | Path) -> np.ndarray:
    """The 0-based frame numbers (M,) that ``X_mapping_reference.txt`` samples from a full video log."""
    path = Path(path)
    if not path.is_file():
        raise InputError("mapping reference file not found (needed for a log of every video frame)", path)
    try:
        lines = path.read_text().split("\n")
        sampled, total = int(lines[0]), int(lines[1])
        pairs = np.array([[int(v) for v in line.split()] for line in lines[2:2 + sampled]], dtype=np.int64)
    except (OSError, UnicodeDecodeError, ValueError, IndexError):
        raise InputError("malformed mapping reference: expected two counts, then 'index frame' lines", path) from None
    if pairs.shape != (sampled, 2) or (pairs[:, 1] < 1).any() or (pairs[:, 1] > total).any():
        raise InputError(f"malformed mapping reference: expected {sampled} 'index frame' lines "
                         f"with frames in 1..{total}", path)
    return pairs[:, 1] - 1
