"""Known poses: Middlebury ``*_par.txt``, MVSNet ``cams/`` and COLMAP models (real pycolmap I/O)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from etmvs_cli.errors import EmptyResultError, InputError
from etmvs_cli.io.middlebury import read_par
from etmvs_cli.io.mvsnet import read_cam, read_pair
from etmvs_cli.poses.colmap import read_colmap_model, reconstruction_to_sparse_model
from etmvs_cli.poses.known import detect_format, import_cams, import_colmap
from etmvs_cli.poses.model import SparseModel
from etmvs_cli.poses.scene_writer import SceneOptions, write_scene
from etmvs_cli.reconstruct import import_into_workspace

#: The data set README's tight bounding box of the dino.
DINO_BOX = (-0.061897, -0.018874, -0.057845, 0.010897, 0.068227, 0.015495)


def test_read_par_parses_the_dino_calibration(dino_dir):
    cameras = read_par(dino_dir / "dinoSR_par.txt")
    assert len(cameras) == 16
    first = cameras[0]
    assert first.name == "dinoSR0001.png"
    # the first line of dinoSR_par.txt, as printed there
    np.testing.assert_allclose(first.K, [[3310.4, 0, 316.73], [0, 3325.5, 200.55], [0, 0, 1]])
    np.testing.assert_allclose(first.t, [-0.010415508744, -0.0294278883669, 0.673097816109])
    np.testing.assert_allclose(first.R[0], [-0.14396457836077139, 0.96965263281337499, 0.19760617153779569])


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "empty"),
        ("two\n", "number of images"),
        ("2\na.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 0 0 0\n", "holds 1 camera lines"),
        ("1\na.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 0 0\n", "line 2: expected a name and 21 numbers"),
        ("1\na.png 1 0 0 0 1 0 0 0 1 2 0 0 0 1 0 0 0 1 0 0 0\n", "line 2: R is not a rotation"),
        ("1\na.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 x 0 0 0\n", "line 2: malformed number"),
    ],
)
def test_read_par_names_what_is_malformed(tmp_path, text, message):
    path = tmp_path / "bad_par.txt"
    path.write_text(text)
    with pytest.raises(InputError, match=message):
        read_par(path)


def test_middlebury_import_matches_the_reference_scene(dino_dir, fixtures_dir, tmp_path):
    """The imported scene has the reference conversion's cameras and source ranking, and depth
    ranges that are the bounding box's corner depths."""
    summary = import_into_workspace(tmp_path / "ws", dino_dir / "dinoSR_par.txt",
                                    scene_options=SceneOptions(bbox=DINO_BOX))
    assert summary["images"] == 16 and summary["views"] == 16
    scene = tmp_path / "ws" / "scene"
    reference = fixtures_dir / "scene_dino"
    views = json.loads((scene / "views.json").read_text())
    assert [v["name"] for v in views["views"]] == [f"dinoSR{i:04d}.png" for i in range(1, 17)]
    corners = np.array([[x, y, z] for x in DINO_BOX[0::3] for y in DINO_BOX[1::3] for z in DINO_BOX[2::3]])
    for view in range(16):
        ours = read_cam(scene / "cams" / f"{view:08d}_cam.txt", np.float64)
        ref = read_cam(reference / "cams" / f"{view:08d}_cam.txt", np.float64)
        np.testing.assert_allclose(ours.extrinsic, ref.extrinsic, atol=1e-9)
        np.testing.assert_allclose(ours.intrinsic, ref.intrinsic, atol=1e-6)
        depths = corners @ ours.extrinsic[2, :3] + ours.extrinsic[2, 3]
        assert ours.depth_min == pytest.approx(depths.min(), rel=1e-5)
        assert ours.depth_max == pytest.approx(depths.max(), rel=1e-5)
        assert ours.num_depth == 192
        assert ours.depth_interval == pytest.approx((depths.max() - depths.min()) / 192, rel=1e-4)
        image = cv2.imread(str(scene / "images" / f"{view:08d}.jpg"))
        assert image.shape == (480, 640, 3)
    ours_pairs = {e.ref: e.sources for e in read_pair(scene / "pair.txt")}
    ref_pairs = {e.ref: e.sources for e in read_pair(reference / "pair.txt")}
    for view in range(16):
        # the reference ranks by viewing angle: on the ring, the two neighbours on each side
        # come first in both (their order within a pair of near-equal neighbours may differ)
        assert set(ours_pairs[view][:2]) == set(ref_pairs[view][:2])
        assert set(ours_pairs[view][:4]) == set(ref_pairs[view][:4])


def test_middlebury_without_depth_range_says_what_to_give(dino_dir, tmp_path):
    with pytest.raises(EmptyResultError, match="--depth-range"):
        import_into_workspace(tmp_path / "ws", dino_dir / "dinoSR_par.txt")
    # the workspace is left without a finished views stage
    summary = json.loads((tmp_path / "ws" / "summary.json").read_text())
    assert summary["stages"]["views"]["status"] == "failed"
    assert not (tmp_path / "ws" / "scene" / "pair.txt").exists()


def test_cams_import_takes_the_depth_lines(fixtures_dir):
    model = import_cams(fixtures_dir / "scene_dino")
    assert model.num_views == 16 and model.names[0] == "00000000.jpg"
    cam = read_cam(fixtures_dir / "scene_dino" / "cams" / "00000000_cam.txt", np.float64)
    # 0.571195 0.00094214 192 0.752085: the fourth value is the far end
    assert tuple(model.depth_ranges[0]) == pytest.approx((0.571195, 0.752085))
    np.testing.assert_allclose(model.extrinsics[0], cam.extrinsic)
    assert detect_format(fixtures_dir / "scene_dino") == "cams"


def make_colmap_model(folder, model_name="PINHOLE", params=(500.0, 500.0, 160.0, 120.0)):
    """A small COLMAP reconstruction built with pycolmap: 3 cameras (focal 500, principal point
    (160, 120), 320 x 240) looking at 30 points; keypoints are the pinhole projections."""
    import pycolmap

    rng = np.random.default_rng(0)
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, model_name, params[0], 320, 240)
    camera.params = np.array(params)
    rec.add_camera_with_trivial_rig(camera)
    points = rng.uniform(-0.5, 0.5, size=(30, 3)) + np.array([0.0, 0.0, 4.0])
    names = ["c.png", "a.png", "b.png"]  # image ids 1..3 are not in name order on purpose
    poses = []
    for image_id, (name, x) in enumerate(zip(names, (0.0, -0.4, 0.4)), start=1):
        rotation = np.eye(3)
        translation = np.array([-x, 0.0, 0.0])
        poses.append((rotation, translation))
        cam = points @ rotation.T + translation
        pixels = np.stack([500.0 * cam[:, 0] / cam[:, 2] + 160.0, 500.0 * cam[:, 1] / cam[:, 2] + 120.0], axis=1)
        image = pycolmap.Image(name=name, keypoints=np.array(pixels), camera_id=1, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), translation))
    for index, p in enumerate(points):
        track = pycolmap.Track()
        for image_id in (1, 2, 3):
            if index % 3 == 0 and image_id == 3:
                continue  # every third point is not seen by image 3 (b.png)
            track.add_element(image_id, index)
        rec.add_point3D(p, track)
    folder.mkdir(parents=True, exist_ok=True)
    return rec, points


def test_colmap_model_reads_the_same_from_text_and_binary(tmp_path):
    rec, points = make_colmap_model(tmp_path)
    (tmp_path / "bin").mkdir()
    (tmp_path / "txt").mkdir()
    rec.write_binary(tmp_path / "bin")
    rec.write_text(tmp_path / "txt")
    from_bin = read_colmap_model(tmp_path / "bin", tmp_path)
    from_txt = read_colmap_model(tmp_path / "txt", tmp_path)
    assert from_bin.names == ["a.png", "b.png", "c.png"] == from_txt.names
    np.testing.assert_allclose(from_bin.extrinsics, from_txt.extrinsics, atol=1e-12)
    np.testing.assert_allclose(from_bin.points, from_txt.points, atol=1e-12)
    np.testing.assert_allclose(from_bin.intrinsics[0], [[500, 0, 160], [0, 500, 120], [0, 0, 1]])
    # a.png sits at x = -0.4: t = -R C
    np.testing.assert_allclose(from_bin.extrinsics[0][:3, 3], [0.4, 0, 0], atol=1e-12)
    assert [len(o) for o in from_bin.observations] == [30, 20, 30]
    assert sorted(from_bin.observations[1].tolist()) == [i for i in range(30) if i % 3]


def test_sparse_model_round_trip(tmp_path):
    rec, _ = make_colmap_model(tmp_path)
    model = reconstruction_to_sparse_model(rec, tmp_path)
    model.save(tmp_path / "poses.npz")
    loaded = SparseModel.load(tmp_path / "poses.npz")
    assert loaded.names == model.names and loaded.image_dir == model.image_dir
    for a, b in zip(loaded.observations, model.observations):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(loaded.extrinsics, model.extrinsics)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a saved pose model"):
        SparseModel.load(tmp_path / "junk.npz")


def test_colmap_model_with_distortion_is_undistorted_on_import(tmp_path):
    import pycolmap

    rec, _ = make_colmap_model(tmp_path, "SIMPLE_RADIAL", params=(500.0, 160.0, 120.0, -0.05))
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    rec.write_binary(model_dir)
    images = tmp_path / "images"
    images.mkdir()
    rng = np.random.default_rng(1)
    for name in ("a.png", "b.png", "c.png"):  # smooth texture, so that JPEG keeps it to a grey level or two
        noise = np.repeat(rng.integers(0, 255, (240, 320, 1), dtype=np.uint8), 3, axis=2)  # grey: JPEG halves colour
        smooth = (cv2.GaussianBlur(noise, (0, 0), 2.0).astype(float) - 127) * 4 + 127
        cv2.imwrite(str(images / name), np.clip(smooth, 0, 255).astype(np.uint8))
    with pytest.raises(InputError, match="lens distortion"):
        read_colmap_model(model_dir, images)
    model = import_colmap(model_dir, images, tmp_path / "work")
    assert model.names == ["a.png", "b.png", "c.png"]
    # the photos stay where they are; the scene writer undistorts them as it writes the views
    assert model.image_dir == images and model.lens_model == model_dir
    pycolmap.undistort_images(tmp_path / "theirs", model_dir, images)
    write_scene(model, tmp_path / "scene", SceneOptions(depth_range=(2.0, 6.0), jpeg_quality=100))
    for view in range(3):
        width, height = model.sizes[view]
        assert model.intrinsics[view][0, 1] == 0 and model.intrinsics[view][2, 2] == 1
        scene_image = cv2.imread(str(tmp_path / "scene" / "images" / f"{view:08d}.jpg")).astype(int)
        assert scene_image.shape[:2] == (height, width)
        theirs = cv2.imread(str(tmp_path / "theirs" / "images" / model.names[view])).astype(int)
        assert np.abs(scene_image - theirs).mean() < 2.0  # JPEG's loss; half a pixel off costs 6
    shutil.rmtree(images)
    images.mkdir()
    with pytest.raises(InputError, match="not in this folder"):
        import_colmap(model_dir, images, tmp_path / "work2")


def test_detect_format(tmp_path, dino_dir):
    assert detect_format(dino_dir / "dinoSR_par.txt") == "middlebury"
    assert detect_format(dino_dir) == "middlebury"
    rec, _ = make_colmap_model(tmp_path)
    (tmp_path / "m" / "sparse" / "0").mkdir(parents=True)
    rec.write_text(tmp_path / "m" / "sparse" / "0")
    assert detect_format(tmp_path / "m") == "colmap"
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="cannot tell"):
        detect_format(tmp_path / "empty")
    with pytest.raises(InputError, match="no such file"):
        detect_format(tmp_path / "missing")
