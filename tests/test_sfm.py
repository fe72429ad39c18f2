"""Structure from motion with the real pycolmap on a few Middlebury dino photos."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from etmvs_cli.errors import InputError, ReconstructionError
from etmvs_cli.geometry.alignment import pose_errors
from etmvs_cli.io.middlebury import read_par
from etmvs_cli.poses.colmap import read_colmap_model
from etmvs_cli.poses.images import scan_images
from etmvs_cli.poses.mapping import merge_into
from etmvs_cli.poses.options import SfmOptions
from etmvs_cli.poses.pairs import choose_matcher, looks_like_video
from etmvs_cli.poses.sfm import run_sfm

#: Six neighbouring views of the dino ring (about 23 degrees apart).
SUBSET = [f"dinoSR{i:04d}.png" for i in range(7, 13)]


def write_noise_images(folder, count, size=(320, 240), seed=0):
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        cv2.imwrite(str(folder / f"noise{i}.png"), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def test_scan_images_lists_readable_images_and_ignores_other_files(tmp_path):
    write_noise_images(tmp_path, 3)
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 truncated")
    folder = scan_images(tmp_path)
    assert folder.names == ["noise0.png", "noise1.png", "noise2.png"]
    assert folder.sizes["noise0.png"] == (320, 240)
    assert folder.unreadable == ["broken.jpg"]
    assert folder.ignored == 1


@pytest.mark.parametrize(
    "make, expected",
    [
        (lambda d: None, "the folder is empty"),
        (lambda d: (d / "a.txt").write_text("x"), "none of its 1 file"),
        (lambda d: write_noise_images(d, 2), "only 2 readable"),
    ],
)
def test_scan_images_says_what_is_wrong(tmp_path, make, expected):
    folder = tmp_path / "photos"
    folder.mkdir()
    make(folder)
    with pytest.raises(InputError, match=expected):
        scan_images(folder)


def test_scan_images_missing_folder(tmp_path):
    with pytest.raises(InputError, match="no such folder"):
        scan_images(tmp_path / "nowhere")


def test_matcher_choice():
    frames = [f"frame_{i:05d}.jpg" for i in range(150)]
    photos = [f"IMG_{i}.jpg" for i in (3, 50, 51, 900)] * 40
    assert looks_like_video(frames)
    assert not looks_like_video(["a.jpg", "b.jpg", "c.jpg"])
    assert not looks_like_video([f"{p}_{i}.jpg" for i, p in enumerate("abc")])
    assert choose_matcher(SfmOptions(), frames) == "sequential"
    assert choose_matcher(SfmOptions(), frames[:61]) == "exhaustive"
    assert choose_matcher(SfmOptions(), photos) == "retrieval"
    assert choose_matcher(SfmOptions(), photos[:61]) == "exhaustive"
    assert choose_matcher(SfmOptions(matcher="sequential"), frames[:10]) == "sequential"
    with pytest.raises(InputError):
        SfmOptions(matcher="vocab").validate()


def errors_against_calibration(model, dino_dir):
    """Per-image pose errors of a :class:`SparseModel` of dino photos against the calibration."""
    truth = {c.name: c for c in read_par(dino_dir / "dinoSR_par.txt")}
    return pose_errors(
        model.names, model.extrinsics[:, :3, :3], model.extrinsics[:, :3, 3],
        np.array([truth[n].R for n in model.names]), np.array([truth[n].t for n in model.names]),
    )


@pytest.fixture(scope="module")
def dino_sfm(dino_dir, tmp_path_factory):
    """Structure from motion on six dino photos at their native 640 x 480, single-threaded (so
    the result does not depend on thread timing)."""
    photos = tmp_path_factory.mktemp("photos")
    for name in SUBSET:
        shutil.copy(dino_dir / name, photos / name)
    out = tmp_path_factory.mktemp("sfm")
    result = run_sfm(photos, out, SfmOptions(max_image_size=640, num_threads=1))
    return result, out, photos


@pytest.mark.slow
def test_sfm_registers_the_dino_subset_close_to_the_calibration(dino_sfm, dino_dir):
    result, _, _ = dino_sfm
    assert result.registered == SUBSET and result.left_out == []
    assert result.points > 200
    model = read_colmap_model(result.model_dir, result.image_dir)
    assert model.names == SUBSET
    assert all((result.image_dir / name).is_file() for name in SUBSET)
    errors = errors_against_calibration(model, dino_dir)
    # the calibration's principal point is 40 px off the image centre SfM assumes: about 0.7 deg
    assert errors.rotation_deg.max() < 3.0
    assert errors.center_error.max() < 0.03
    # the focal length self-calibrates to within 5% of the calibrated 3310-3325 px
    assert abs(result.focal_lengths[0] - 3318) / 3318 < 0.05


@pytest.mark.slow
@pytest.mark.parametrize("mapper", ["incremental", "global"])
def test_both_mappers_register_the_example_close_to_the_calibration(dino_dir, tmp_path, mapper):
    """The eight photos of examples/dino with either mapper: all registered, poses near the truth,
    and the summary says what was matched."""
    example = Path(__file__).resolve().parents[1] / "examples" / "dino"
    options = SfmOptions(max_image_size=640, num_threads=1, mapper=mapper, camera_model="SIMPLE_PINHOLE")
    result = run_sfm(example, tmp_path / "sfm", options)
    names = sorted(p.name for p in example.glob("*.png"))
    assert result.registered == names and result.mapper == mapper
    summary = result.to_json()
    assert summary["candidate_pairs"] == 28 and 7 <= summary["matched_pairs"] <= 28
    assert {"features", "matching", "mapping", "undistortion"} <= set(summary["seconds"])
    model = read_colmap_model(result.model_dir, result.image_dir)
    errors = errors_against_calibration(model, dino_dir)
    assert errors.rotation_deg.max() < 3.0
    assert errors.center_error.max() < 0.05


@pytest.mark.slow
def test_known_intrinsics_are_kept_and_make_the_poses_closer(dino_dir, tmp_path):
    import pycolmap

    truth = {c.name: c for c in read_par(dino_dir / "dinoSR_par.txt")}
    k = truth[SUBSET[0]].K
    intrinsics = (k[0, 0], k[1, 1], k[0, 2], k[1, 2])
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in SUBSET:
        shutil.copy(dino_dir / name, photos / name)
    result = run_sfm(photos, tmp_path / "sfm", SfmOptions(max_image_size=640, num_threads=1, intrinsics=intrinsics))
    assert result.registered == SUBSET and result.camera_model == "PINHOLE"
    cameras = list(pycolmap.Reconstruction(tmp_path / "sfm" / "sparse").cameras.values())
    assert len(cameras) == 1
    np.testing.assert_allclose(cameras[0].params, intrinsics, rtol=0, atol=1e-9)  # not refined
    model = read_colmap_model(result.model_dir, result.image_dir)
    errors = errors_against_calibration(model, dino_dir)
    # self-calibrated: up to about 3 deg (test above); with the calibrated K about 1 deg
    assert errors.rotation_deg.max() < 2.0
    assert errors.center_error.max() < 0.02


@pytest.mark.slow
def test_merge_into_places_a_partial_model(dino_sfm):
    """Split the reconstruction into two overlapping partial models, move one by a known
    similarity, and check the merge puts its cameras back where they were."""
    import pycolmap

    result, out, _ = dino_sfm
    full = pycolmap.Reconstruction(out / "sparse")
    ids = sorted(full.reg_image_ids())
    first, second = pycolmap.Reconstruction(full), pycolmap.Reconstruction(full)
    for image_id in ids[4:]:
        first.deregister_frame(first.images[image_id].frame_id)
    for image_id in ids[:3]:
        second.deregister_frame(second.images[image_id].frame_id)
    moved = pycolmap.Sim3d(0.37, pycolmap.Rotation3d(np.array([0.3, -1.1, 0.4])), np.array([5.0, -2.0, 1.0]))
    second.transform(moved)
    placed = merge_into(first, second, out / "database.db")
    assert placed is not None and sorted(placed) == ids[4:]
    for image_id, (rotation, translation) in placed.items():
        original = full.images[image_id].cam_from_world().matrix()
        np.testing.assert_allclose(rotation, original[:, :3], atol=1e-3)
        centre = -rotation.T @ translation
        np.testing.assert_allclose(centre, -original[:, :3].T @ original[:, 3], atol=1e-3 * np.abs(centre).max())


@pytest.mark.slow
def test_sfm_on_photos_that_do_not_overlap(tmp_path):
    write_noise_images(tmp_path / "noise", 4, seed=3)
    with pytest.raises(ReconstructionError, match="registered 0 of 4"):
        run_sfm(tmp_path / "noise", tmp_path / "sfm", SfmOptions(num_threads=1))


@pytest.mark.slow
def test_undistorted_output_is_pycolmaps(dino_sfm, tmp_path):
    """``sfm/undistorted`` (our remap tables) against pycolmap's undistortion of the same model
    and photos: the same pinhole cameras and 2D points, images within one grey level."""
    import pycolmap

    result, out, photos = dino_sfm
    pycolmap.undistort_images(tmp_path / "theirs", out / "sparse", photos)
    ours, theirs = pycolmap.Reconstruction(result.model_dir), pycolmap.Reconstruction(tmp_path / "theirs" / "sparse")
    assert set(ours.cameras) == set(theirs.cameras)
    for camera_id, camera in theirs.cameras.items():
        assert (ours.cameras[camera_id].model, ours.cameras[camera_id].width, ours.cameras[camera_id].height) == \
            (camera.model, camera.width, camera.height)
        np.testing.assert_allclose(ours.cameras[camera_id].params, camera.params, rtol=1e-12)
    for image_id, image in theirs.images.items():
        np.testing.assert_allclose([p.xy for p in ours.images[image_id].points2D], [p.xy for p in image.points2D],
                                   atol=1e-6)
    for name in SUBSET:
        mine = cv2.imread(str(result.image_dir / name)).astype(int)
        reference = cv2.imread(str(tmp_path / "theirs" / "images" / name)).astype(int)
        assert mine.shape == reference.shape
        difference = np.abs(mine - reference)
        assert difference.max() <= 1 and (difference == 0).mean() > 0.99


@pytest.mark.slow
def test_image_ids_follow_the_names_whatever_the_threads_do(dino_dir, tmp_path):
    """Extraction on two threads imports the photos in the order they finish; the database is
    renumbered to name order, and then equals one whose photos were imported first."""
    import pycolmap

    from etmvs_cli.poses.features import WEAK_TEXTURE_PEAK_THRESHOLD, extract_features

    photos = tmp_path / "photos"
    photos.mkdir()
    for name in SUBSET:
        shutil.copy(dino_dir / name, photos / name)
    options = SfmOptions(max_image_size=320, max_features=500, num_threads=2)
    threshold = extract_features(scan_images(photos), tmp_path / "ours.db", options)
    reference = tmp_path / "imported.db"
    pycolmap.Database.open(reference).close()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    pycolmap.import_images(reference, photos, camera_mode=pycolmap.CameraMode.PER_IMAGE, image_names=SUBSET,
                           options=reader)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size, extraction.num_threads, extraction.sift.max_num_features = 320, 1, 500
    if threshold == "weak texture":
        extraction.sift.peak_threshold = WEAK_TEXTURE_PEAK_THRESHOLD
    pycolmap.extract_features(reference, photos, image_names=SUBSET, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)

    def contents(path):
        db = pycolmap.Database.open(path)
        try:
            images = sorted((i.image_id, i.name, i.camera_id, i.frame_id) for i in db.read_all_images())
            cameras = sorted((c.camera_id, c.model.name, c.width, c.height, tuple(c.params)) for c in db.read_all_cameras())
            frames = sorted(str(frame) for frame in db.read_all_frames())
            keypoints = [db.read_keypoints(image_id) for image_id, *_ in images]
        finally:
            db.close()
        return images, cameras, frames, keypoints

    mine, theirs = contents(tmp_path / "ours.db"), contents(reference)
    assert [name for _, name, _, _ in mine[0]] == SUBSET
    assert mine[:3] == theirs[:3]
    for a, b in zip(mine[3], theirs[3]):
        np.testing.assert_array_equal(a, b)
