"""What people capture with, end to end through ``etmvs sfm``: a video instead of photos, and
photos whose GPS puts the model upright and in metres."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from cli_helpers import assert_one_line_error, run_cli
from conftest import SHARED
from etmvs_cli.geometry.alignment import camera_centers, umeyama
from etmvs_cli.io.middlebury import read_par
from etmvs_cli.io.ply import read_ply
from etmvs_cli.poses.georeference import EXIF_GPS_IFD, GpsFix, cameras_up, gps_from_enu, upright_rotation
from etmvs_cli.poses.model import SparseModel

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "dino"
TUM = SHARED / "data" / "tum_fr1_plant"


def tum_clip(path: Path, repeat: int = 1) -> tuple[Path, list[float]]:
    """The 19 TUM fr1/plant frames as a 10 fps mp4v clip (each frame ``repeat`` times); returns
    the clip and the colour timestamps."""
    if not TUM.is_dir():
        pytest.skip("../shared/data/tum_fr1_plant is absent")
    rows = [line.split() for line in (TUM / "rgb.txt").read_text().splitlines() if line and not line.startswith("#")]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0 * repeat, (640, 480))
    for _, name in rows:
        frame = cv2.imread(str(TUM / name))
        for _ in range(repeat):
            writer.write(frame)
    writer.release()
    return path, [float(stamp) for stamp, _ in rows]


def tum_centres(stamps: list[float]) -> np.ndarray:
    """(N, 3) motion-capture camera centres (metres) nearest each of ``stamps``."""
    rows = np.array([[float(v) for v in line.split()] for line in (TUM / "groundtruth.txt").read_text().splitlines()
                     if line.strip()])
    return np.array([rows[np.argmin(np.abs(rows[:, 0] - stamp)), 1:4] for stamp in stamps])


@pytest.mark.slow
def test_reconstruct_poses_from_a_video(tmp_path):
    clip, stamps = tum_clip(tmp_path / "plant.mp4", repeat=2)  # the camera "stands still" for a frame each time
    workspace = tmp_path / "ws"
    result = run_cli("sfm", clip, "--workspace", workspace, "--threads", "1")
    assert result.exit_code == 0, result.output
    summary = json.loads((workspace / "summary.json").read_text())
    video = summary["video"]
    assert video["decoded"] == 38 and video["chosen"] == 19 and summary["registered"] >= 17
    assert summary["stages"]["poses"]["details"]["matcher"] == "sequential"
    selection = json.loads((workspace / "frames" / "frames.json").read_text())
    names = [frame["name"] for frame in selection["frames"]]
    assert names == sorted(p.name for p in (workspace / "frames").glob("frame_*.jpg"))
    assert len({frame["index"] // 2 for frame in selection["frames"]}) == 19  # one of each repeated pair

    model = SparseModel.load(workspace / "poses.npz")
    times = {frame["name"]: stamps[0] + frame["time_s"] for frame in selection["frames"]}
    truth = tum_centres([times[name] for name in model.names])
    found = camera_centers(model.extrinsics[:, :3, :3], model.extrinsics[:, :3, 3])
    alignment = umeyama(found, truth)
    errors = np.linalg.norm(alignment.apply(found) - truth, axis=1)
    assert np.median(errors) < 0.03, errors  # metres; the frames span about 0.4 m


def test_bad_videos_are_one_line_errors(tmp_path):
    broken = tmp_path / "broken.mp4"
    broken.write_text("not a video")
    workspace = tmp_path / "ws"
    assert_one_line_error(run_cli("sfm", broken, "--workspace", workspace), "broken.mp4", "cannot read video")
    assert not (workspace / "frames").exists() and not (workspace / "sfm").exists()

    still = tmp_path / "still.mp4"
    writer = cv2.VideoWriter(str(still), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (320, 240))
    frame = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    for _ in range(20):
        writer.write(frame)
    writer.release()
    assert_one_line_error(run_cli("sfm", still, "--workspace", workspace), "still.mp4", "only 1 usable frame")
    assert not (workspace / "frames").exists()
    assert_one_line_error(run_cli("sfm", still, "--workspace", workspace, "--frames", "2"), "--frames must be at least 3")


def _level_metric_centres(dino_dir: Path, names: list[str], metres_per_unit: float) -> np.ndarray:
    """The Middlebury cameras of ``names`` levelled (their mean up along +Z) and scaled to metres."""
    cameras = {camera.name: camera for camera in read_par(dino_dir / "dinoSR_par.txt")}
    rotations = np.stack([cameras[name].R for name in names])
    centres = camera_centers(rotations, np.stack([cameras[name].t for name in names]))
    level = upright_rotation(cameras_up(rotations))
    return metres_per_unit * (centres - centres.mean(axis=0)) @ level.T


def _with_gps(photos: Path, out: Path, fixes: dict[str, GpsFix], accuracy_m: float) -> Path:
    """Copies of ``photos`` carrying ``fixes`` in their EXIF (PNG eXIf chunks)."""
    out.mkdir()
    for photo in sorted(photos.glob("*.png")):
        exif = Image.Exif()
        fix = fixes[photo.name]
        lat, lon = abs(fix.latitude), abs(fix.longitude)

        def dms(value: float) -> tuple[float, float, float]:
            return (float(int(value)), float(int(value * 60 % 60)), value * 3600 % 60)

        exif.get_ifd(EXIF_GPS_IFD).update({1: "N" if fix.latitude >= 0 else "S", 2: dms(lat),
                                           3: "E" if fix.longitude >= 0 else "W", 4: dms(lon),
                                           5: 0, 6: fix.altitude, 31: accuracy_m})
        with Image.open(photo) as image:
            image.save(out / photo.name, exif=exif.tobytes())
    return out


@pytest.mark.slow
@pytest.mark.parametrize("noise_m", [0.0, 2.0])
def test_gps_puts_the_model_in_metres_upright(dino_dir, tmp_path, noise_m):
    """The dino's cameras pretended to stand about 100 m apart (the Middlebury calibration scaled),
    written as GPS EXIF, exact or with ``noise_m`` of horizontal noise (stated as the accuracy):
    the model comes out in metres, east-north-up, upright, its scale within 3 sigma of the
    uncertainty it states. Exact GPS leaves the error of the poses themselves: structure from
    motion's up differs from the calibration's by a few tenths of a degree."""
    names = sorted(p.name for p in EXAMPLE.glob("*.png"))
    enu = _level_metric_centres(dino_dir, names, metres_per_unit=80.0)
    enu = enu - enu[0]  # ENU around the first photo, as the tool puts it
    noise = np.random.default_rng(5).normal(0.0, noise_m, enu.shape) * [1.0, 1.0, 0.0]
    origin = GpsFix(46.52, 6.57, 380.0, None)
    fixes = gps_from_enu(enu + noise, origin)
    photos = _with_gps(EXAMPLE, tmp_path / "photos", dict(zip(names, fixes)), accuracy_m=max(noise_m, 0.5))
    workspace = tmp_path / "ws"
    result = run_cli("sfm", photos, "--workspace", workspace, "--threads", "1", "--max-image-size", "640")
    assert result.exit_code == 0, result.output
    summary = json.loads((workspace / "summary.json").read_text())
    record = summary["georeference"]
    assert record["mode"] == "gps" and record["gps_used"] == 8 and record["origin"]["photo"] == names[0]
    size = float(np.ptp(enu, axis=0).max())
    assert 90 < size < 110
    assert record["scale_uncertainty"] < 0.01 + 0.015 * noise_m  # about 1 / sqrt(sum (d_i / sigma_i)^2)
    assert record["residual_rms_m"] < 0.01 * size + 2 * noise_m

    model = SparseModel.load(workspace / "poses.npz")
    found = camera_centers(model.extrinsics[:, :3, :3], model.extrinsics[:, :3, 3])
    truth = enu[[names.index(name) for name in model.names]]
    alignment = umeyama(found, truth)  # the scale the GPS gave, against the true one
    assert abs(1 / alignment.scale - 1) < 3 * record["scale_uncertainty"] + 0.005
    assert np.abs(found - truth).max() < 0.02 * size + 3 * noise_m
    tilt = np.degrees(np.arccos(cameras_up(model.extrinsics[:, :3, :3]) @ [0, 0, 1]))
    assert tilt < 0.5


@pytest.mark.slow
def test_frame_is_written_into_the_outputs(tmp_path, fixtures_dir):
    """Without GPS the model is upright and unscaled, and the cloud, the mesh and the GLB say so."""
    workspace = tmp_path / "ws"
    result = run_cli("reconstruct", EXAMPLE, "--workspace", workspace, "--threads", "1", "--max-image-size", "640",
                     "--weights", fixtures_dir / "model_dino_trained" / "model.ckpt", "--device", "cpu",
                     "--max-width", "192", "--max-height", "128", "--num-views", "3", "--texture-size", "256")
    assert result.exit_code == 0, result.output
    summary = json.loads((workspace / "summary.json").read_text())
    assert summary["georeference"]["mode"] == "upright" and summary["georeference"]["up_tilt_after_deg"] < 1e-6
    model = SparseModel.load(workspace / "poses.npz")
    tilt = np.degrees(np.arccos(cameras_up(model.extrinsics[:, :3, :3]) @ [0, 0, 1]))
    assert tilt < 1e-6
    for ply in ("fused.ply", "mesh.ply"):
        header = (workspace / ply).read_bytes()[:2000].split(b"end_header")[0].decode("ascii")
        assert "comment frame: upright (z up, from the cameras), arbitrary units" in header, ply
    assert len(read_ply(workspace / "fused.ply")["points"]) == summary["points"]
    from etmvs_cli.surface.export import read_glb_json

    extras = read_glb_json(workspace / "model" / "model.glb")["asset"]["extras"]
    assert extras["georeference"]["mode"] == "upright"


def test_gps_mode_without_gps_is_an_error(tmp_path):
    workspace = tmp_path / "ws"
    result = run_cli("sfm", EXAMPLE, "--workspace", workspace, "--georeference", "gps", "--threads", "1",
                     "--max-image-size", "320")
    assert_one_line_error(result, "needs GPS in at least 3 photos", "0 of 8 carry it")
    assert_one_line_error(run_cli("sfm", EXAMPLE, "--workspace", tmp_path / "ws2", "--georeference", "metric"),
                          "--georeference must be one of auto, gps, none")
    assert_one_line_error(run_cli("sfm", EXAMPLE, "--workspace", tmp_path / "ws2", "--scale-distance", "a.png,2"),
                          "--scale-distance: expected PHOTO_A,PHOTO_B,METRES")


def test_cameras_rolled_round_the_object_are_left_as_they_are(dino_dir):
    """The full Middlebury dino ring goes over the object: the cameras' ups turn through a whole
    circle and average to almost nothing, so there is no up to level by."""
    from etmvs_cli.poses.georeference import georeference

    cameras = read_par(dino_dir / "dinoSR_par.txt")
    names = [camera.name for camera in cameras]
    rotations = np.stack([camera.R for camera in cameras])
    result = georeference(names, rotations, np.stack([camera.t for camera in cameras]), {})
    assert result.mode == "none" and result.record["up_agreement"] < 0.1
    assert result.similarity.scale == 1.0 and np.array_equal(result.similarity.rotation, np.eye(3))
    assert "up directions disagree" in result.notes[0]
    eight = georeference(names[5:13], rotations[5:13], np.stack([camera.t for camera in cameras[5:13]]), {})
    assert eight.mode == "upright" and 0.5 < eight.record["up_agreement"] < 0.7
