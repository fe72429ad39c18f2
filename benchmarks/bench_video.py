"""Poses from a video against motion-capture ground truth: the TUM RGB-D fr1/plant frames.

The 19 real hand-held frames of ``../shared/data/tum_fr1_plant`` (10 per second) are written as
an MP4 clip (OpenCV, mp4v), and ``etmvs sfm CLIP`` runs on it (frames chosen from the video,
sequential matching with loop closures, mapping). Each registered frame is matched to the
motion-capture pose nearest its time stamp (the clip's first frame is the first colour
timestamp), the camera centres are aligned (Umeyama) and the figures printed: frames chosen,
registered, centre error (cm in TUM's metres, median and maximum, and relative to the cameras' spread), rotation error (degrees, median, after the
alignment and between frame pairs), seconds of each step. ``--repeat`` takes the frames several times over (each written ``--repeat`` times: a
camera standing still) to show that the still stretches are skipped.

``--synth SCENE`` takes a scene rendered by ``etmvs synth`` instead (its images in view order as a
clip at ``--fps``, its ``cams/`` as the ground truth), for a longer clip with exact poses::

    etmvs synth /tmp/synth --scenes 1 --views 90 --rig handheld --image-size 360x480 --seed 3
    python benchmarks/bench_video.py --synth /tmp/synth/scene_00000 --fps 30

    python benchmarks/bench_video.py [--tum DIR | --synth SCENE] [--rounds N] [--repeat K] [--frames N] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.geometry.alignment import pose_errors, rotation_angle_deg
from etmvs_cli.poses.model import SparseModel
from etmvs_cli.poses.options import SfmOptions
from etmvs_cli.poses.video import FrameOptions
from etmvs_cli.reconstruct import PipelineOptions, run_pipeline

REPO = Path(__file__).resolve().parents[1]
TUM = REPO.parent / "shared" / "data" / "tum_fr1_plant"


def quaternion_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion (Hamilton, as TUM writes them)."""
    x, y, z, w = np.array([qx, qy, qz, qw]) / np.linalg.norm([qx, qy, qz, qw])
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def read_tum(folder: Path) -> tuple[list[tuple[float, Path]], np.ndarray, np.ndarray, np.ndarray]:
    """The colour frames ``(timestamp, path)`` in time order, and the ground truth: timestamps
    (M,), world-to-camera rotations (M, 3, 3) and translations (M, 3)."""
    frames = []
    for line in (folder / "rgb.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            stamp, name = line.split()[:2]
            frames.append((float(stamp), folder / name))
    rows = np.array([[float(v) for v in line.split()] for line in (folder / "groundtruth.txt").read_text().splitlines()
                     if line.strip() and not line.lstrip().startswith("#")])
    rotations, translations = [], []
    for _, tx, ty, tz, qx, qy, qz, qw in rows:
        to_world = quaternion_matrix(qx, qy, qz, qw)  # camera-to-world
        rotations.append(to_world.T)
        translations.append(-to_world.T @ np.array([tx, ty, tz]))
    return sorted(frames), rows[:, 0], np.array(rotations), np.array(translations)


def read_synth(scene: Path, fps: float) -> tuple[list[tuple[float, Path]], np.ndarray, np.ndarray, np.ndarray]:
    """A rendered scene as :func:`read_tum` gives a TUM one: view ``i`` at time ``i / fps``."""
    from etmvs_cli.io.mvsnet import read_cam

    images = sorted((scene / "images").glob("*.jpg"))
    cams = [read_cam(scene / "cams" / f"{image.stem}_cam.txt", dtype=np.float64).extrinsic for image in images]
    stamps = np.arange(len(images)) / fps
    return ([(float(t), image) for t, image in zip(stamps, images)], stamps,
            np.array([c[:3, :3] for c in cams]), np.array([c[:3, 3] for c in cams]))


def write_clip(frames: list[tuple[float, Path]], path: Path, fps: float, repeat: int) -> None:
    first = cv2.imread(str(frames[0][1]))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps * repeat,
                             (first.shape[1], first.shape[0]))
    for _, frame in frames:
        image = cv2.imread(str(frame))
        for _ in range(repeat):
            writer.write(image)
    writer.release()


def one_round(clip: Path, workspace: Path, frames, gt, frame_count: int | None) -> dict:
    stamps, rotations, translations = gt
    started = time.perf_counter()
    summary = run_pipeline(workspace, clip, PipelineOptions(sfm=SfmOptions(seed=0), frames=FrameOptions(frame_count)),
                           last_stage="views")
    seconds = time.perf_counter() - started
    model = SparseModel.load(workspace / "poses.npz")
    selection = json.loads((workspace / "frames" / "frames.json").read_text())
    times = {f["name"]: frames[0][0] + f["time_s"] for f in selection["frames"]}
    nearest = [int(np.argmin(np.abs(stamps - times[name]))) for name in model.names]
    errors = pose_errors(model.names, model.extrinsics[:, :3, :3], model.extrinsics[:, :3, 3],
                         rotations[nearest], translations[nearest])
    metres = errors.center_error * errors.scene_size
    # rotations compared pair by pair (R_i R_j^T), free of the alignment: on a short, nearly
    # straight path the centres leave the rotation about the path poorly determined
    est, ref = model.extrinsics[:, :3, :3], rotations[nearest]
    pairs = [(i, j) for i in range(len(est)) for j in range(i + 1, len(est))]
    relative = [rotation_angle_deg((est[i] @ est[j].T) @ (ref[i] @ ref[j].T).T) for i, j in pairs]
    poses = summary["stages"]["poses"]["details"]
    return {"chosen": poses["video"]["chosen"], "decoded": poses["video"]["decoded"],
            "still_skipped": poses["video"]["still_skipped"], "registered": summary["registered"],
            "centre_cm_median": round(100 * float(np.median(metres)), 2),
            "centre_cm_max": round(100 * float(metres.max()), 2),
            "centre_relative_median": round(float(np.median(errors.center_error)), 5),
            "rotation_deg_median": round(float(np.median(errors.rotation_deg)), 3),
            "relative_rotation_deg_median": round(float(np.median(relative)), 3),
            "seconds": {"frames": poses["video"]["seconds"], **poses["seconds"], "total": round(seconds, 2)}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tum", type=Path, default=TUM)
    parser.add_argument("--synth", type=Path, default=None, help="a scene of etmvs synth instead of TUM")
    parser.add_argument("--fps", type=float, default=10.0, help="frame rate of the clip (TUM: 10)")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=1, help="each frame written this many times")
    parser.add_argument("--frames", type=int, default=None, help="--frames of etmvs sfm")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    frames, *gt = read_synth(args.synth, args.fps) if args.synth else read_tum(args.tum)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        clip = Path(tmp) / "plant.mp4"
        write_clip(frames, clip, args.fps, args.repeat)
        for round_ in range(args.rounds):
            result = one_round(clip, Path(tmp) / f"ws{round_}", frames, gt, args.frames)
            results.append(result)
            print(json.dumps(result) if args.json else
                  f"round {round_}: {result['chosen']} frames chosen of {result['decoded']} "
                  f"({result['still_skipped']} still), {result['registered']} registered, centre error "
                  f"{result['centre_cm_median']} cm median / {result['centre_cm_max']} cm max "
                  f"({100 * result['centre_relative_median']:.2f} % of the cameras' spread), rotation "
                  f"{result['rotation_deg_median']} deg median after the centres' alignment, "
                  f"{result['relative_rotation_deg_median']} deg median between frame pairs; seconds {result['seconds']}")
    if args.rounds > 1:
        print("median centre error (cm):", statistics.median(r["centre_cm_median"] for r in results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
