"""Pose accuracy against ground-truth cameras: Strecha's castle-P19 (real photos, metric
cameras), scaled down to a quarter so that the test stays short."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from cli_helpers import run_cli
from conftest import SHARED
from etmvs_cli.geometry.alignment import pose_errors
from etmvs_cli.poses.features import extract_features, share_cameras
from etmvs_cli.poses.images import scan_images
from etmvs_cli.poses.model import SparseModel
from etmvs_cli.poses.options import SfmOptions

CASTLE = SHARED / "data" / "strecha_castle_p19"
SCALE = 0.25
#: At a quarter of the size, without the principal-point refinement the poses come out at 0.71
#: degrees and 20.9 cm (median), with it at 0.47 degrees and 15.5 cm (full size: 0.70 -> 0.17
#: degrees, docs/reconstruct.md); the limits lie between.
ROTATION_LIMIT = 0.6
CENTRE_LIMIT_CM = 18.0
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


@pytest.fixture(scope="module")
def castle_quarter(tmp_path_factory) -> Path:
    if not CASTLE.is_dir():
        pytest.skip("../shared/data/strecha_castle_p19 is absent")
    folder = tmp_path_factory.mktemp("castle") / "images"
    folder.mkdir()
    for photo in sorted((CASTLE / "images").glob("*.jpg")):
        image = cv2.imread(str(photo))
        small = cv2.resize(image, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / photo.name), small, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return folder


def test_cameras_are_shared_after_matching(castle_quarter, tmp_path):
    """Each photo is imported with a camera of its own (matching is faster so); afterwards the
    group's images and frames point at one camera and its rig."""
    import pycolmap

    folder = scan_images(castle_quarter)
    database = tmp_path / "database.db"
    extract_features(folder, database, SfmOptions(max_image_size=400, max_features=500))
    db = pycolmap.Database.open(database)
    assert len({image.camera_id for image in db.read_all_images()}) == 19
    db.close()
    share_cameras(database, [folder.names])
    db = pycolmap.Database.open(database)
    try:
        images = db.read_all_images()
        assert {image.camera_id for image in images} == {images[0].camera_id}
        rig = db.read_rig_with_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, images[0].camera_id))
        for image in images:
            frame = db.read_frame(image.frame_id)
            assert frame.rig_id == rig.rig_id and image.image_id in [d.id for d in frame.data_ids]
    finally:
        db.close()


@pytest.mark.slow
def test_castle_poses_against_the_ground_truth(castle_quarter, tmp_path):
    from bench_sfm import read_strecha

    workspace = tmp_path / "ws"
    result = run_cli("sfm", castle_quarter, "--workspace", workspace, "--max-image-size", "768")
    assert result.exit_code == 0, result.output
    summary = json.loads((workspace / "summary.json").read_text())
    details = summary["stages"]["poses"]["details"]
    assert summary["registered"] == 19 and len(details["focal_lengths"]) == 1
    assert details["peak_threshold"] == "default" and details["mapper_thresholds"] == "default"
    assert details["principal_point_refinement"]["refined"]

    truth = read_strecha(CASTLE / "gt_dense_cameras")
    model = SparseModel.load(workspace / "poses.npz")
    errors = pose_errors(model.names, model.extrinsics[:, :3, :3], model.extrinsics[:, :3, 3],
                         np.array([truth[n].R for n in model.names]), np.array([truth[n].t for n in model.names]))
    centre_cm = 100 * errors.center_error * errors.scene_size
    assert np.median(errors.rotation_deg) < ROTATION_LIMIT, errors.rotation_deg
    assert np.median(centre_cm) < CENTRE_LIMIT_CM, centre_cm
