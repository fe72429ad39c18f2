"""Object masks through every stage (``--masks``): found by name, checked, turned with EXIF,
undistorted like the photos, and honoured by feature extraction, depth, fusion and the mesh."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from cli_helpers import assert_one_line_error, run_cli
from etmvs_cli.errors import InputError
from etmvs_cli.masks import MaskedView, carve, dark_background_mask, find_masks, read_mask, turn_like_photo
from etmvs_cli.io.mvsnet import read_pfm
from etmvs_cli.io.ply import read_ply

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "dino"


def object_masks(photos: Path, out: Path) -> Path:
    """Masks of the dino from its black background, one ``STEM.png`` per photo in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    for photo in sorted(photos.glob("*.png")):
        cv2.imwrite(str(out / photo.name), dark_background_mask(cv2.imread(str(photo))).astype(np.uint8) * 255)
    return out


# --- finding and reading masks ----------------------------------------------------------------


def test_masks_are_found_by_colmap_name_or_stem(tmp_path):
    (tmp_path / "a.jpg.png").write_bytes(b"")
    (tmp_path / "b.png").write_bytes(b"")
    assert find_masks(tmp_path, ["a.jpg", "b.jpg"]) == {"a.jpg": tmp_path / "a.jpg.png", "b.jpg": tmp_path / "b.png"}
    with pytest.raises(InputError, match=r"no mask for 1 of 3 photos, first c\.jpg \(expected c\.jpg\.png\)"):
        find_masks(tmp_path, ["a.jpg", "b.jpg", "c.jpg"])
    assert set(find_masks(tmp_path, ["a.jpg", "b.jpg", "c.jpg"], partial=True)) == {"a.jpg", "b.jpg"}
    with pytest.raises(InputError, match="no mask for any of the 1 photos"):
        find_masks(tmp_path, ["z.jpg"], partial=True)
    with pytest.raises(InputError, match="no such mask folder"):
        find_masks(tmp_path / "nowhere", ["a.jpg"])


def test_a_mask_is_checked_and_turned_with_its_photo(tmp_path):
    stored = np.zeros((4, 6), np.uint8)  # stored pixels: 6 wide, 4 high
    stored[0, :2] = 255  # top-left corner as stored
    cv2.imwrite(str(tmp_path / "m.png"), stored)
    keep = read_mask(tmp_path / "m.png", (6, 4), orientation=1)
    assert keep.shape == (4, 6) and keep.sum() == 2 and keep[0, 0] and keep[0, 1]
    # EXIF 6: the photo is shown turned 90 degrees clockwise; the top-left goes to the top-right
    turned = read_mask(tmp_path / "m.png", (6, 4), orientation=6)
    assert turned.shape == (6, 4) and turned[0, 3] and turned[1, 3] and turned.sum() == 2
    assert np.array_equal(turn_like_photo(stored > 127, 6), turned)
    # a mask already drawn on the upright photo (4 wide, 6 high) is taken as it is
    cv2.imwrite(str(tmp_path / "upright.png"), turned.astype(np.uint8) * 255)
    assert np.array_equal(read_mask(tmp_path / "upright.png", (6, 4), orientation=6), turned)
    with pytest.raises(InputError, match="mask is 6 x 4 but its photo is 8 x 4"):
        read_mask(tmp_path / "m.png", (8, 4))
    cv2.imwrite(str(tmp_path / "black.png"), np.zeros((4, 6), np.uint8))
    with pytest.raises(InputError, match="keeps no pixel"):
        read_mask(tmp_path / "black.png", (6, 4))
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(InputError, match="cannot read mask"):
        read_mask(tmp_path / "text.png", (6, 4))


def test_a_dark_background_mask_keeps_the_object_and_its_holes():
    image = np.zeros((60, 80), np.uint8)
    image[10:50, 20:60] = 200  # the object
    image[25:35, 35:45] = 10  # a dark patch on it: a hole to fill, not background
    image[2:4, 2:4] = 255  # a speck of dust
    keep = dark_background_mask(image, grow=0)
    assert keep[10:50, 20:60].all() and keep.sum() == 40 * 40
    grown = dark_background_mask(image, grow=2)
    assert grown[8:52, 18:62].all() and grown.sum() == 44 * 44  # grown by 2 pixels on every side
    assert not dark_background_mask(np.zeros((8, 8), np.uint8)).any()


def test_carving_leaves_out_what_a_view_sees_on_a_masked_pixel():
    intrinsic = np.array([[10.0, 0, 5], [0, 10.0, 5], [0, 0, 1]])
    keep = np.ones((10, 10), bool)
    keep[:, :5] = False  # the left half of the image is masked
    view = MaskedView(intrinsic, np.eye(4), keep)
    points = np.array([
        [0.2, 0.0, 1.0],   # u = 7: kept pixel
        [-0.2, 0.0, 1.0],  # u = 3: masked
        [-0.2, 0.0, -1.0],  # behind the camera: not seen, kept
        [-5.0, 0.0, 1.0],  # u = -45: outside the image, kept
        [-0.04, 0.0, 1.0],  # u = 4.6 -> pixel 5 (pixel centres at integers): kept
        [-0.06, 0.0, 1.0],  # u = 4.4 -> pixel 4: masked
    ])
    assert carve(points, [view]).tolist() == [True, False, True, True, True, False]
    colmap = MaskedView(intrinsic, np.eye(4), keep, pixel_centre=0.5)  # pixel i spans [i, i + 1)
    assert carve(points, [colmap]).tolist() == [True, False, True, True, False, False]
    second = MaskedView(intrinsic, np.eye(4), np.ones((10, 10), bool))
    assert carve(points, [second]).all() and carve(points, [second, view]).sum() == 4


# --- the whole pipeline on the dino -------------------------------------------------------------


@pytest.fixture(scope="module")
def masked_run(tmp_path_factory, fixtures_dir):
    root = tmp_path_factory.mktemp("masked")
    masks = object_masks(EXAMPLE, root / "masks")
    workspace = root / "ws"
    result = run_cli("reconstruct", EXAMPLE, "--workspace", workspace, "--masks", masks,
                     "--weights", fixtures_dir / "model_dino_trained" / "model.ckpt", "--device", "cpu",
                     "--max-width", "320", "--max-height", "256", "--num-views", "3", "--threads", "1",
                     "--max-image-size", "640", "--texture-size", "512")
    assert result.exit_code == 0, result.output
    return workspace, masks


def _sfm_cameras(workspace: Path):
    """The kept (distorted) model's cameras and poses, by photo name."""
    import pycolmap

    model = pycolmap.Reconstruction(workspace / "sfm" / "sparse")
    return {image.name: (model.cameras[image.camera_id], image.cam_from_world().matrix())
            for image in model.images.values() if image.has_pose}


def _outside_user_masks(points: np.ndarray, workspace: Path, masks: Path, margin: int = 2) -> int:
    """How many ``points`` (N, 3) some photo shows, with its own (distorted) camera, on a pixel
    of the user's mask that is black and more than ``margin`` pixels from the object."""
    outside = 0
    seen_out = np.zeros(len(points), bool)
    for name, (camera, pose) in _sfm_cameras(workspace).items():
        black = cv2.imread(str(masks / name), cv2.IMREAD_GRAYSCALE) <= 127
        far_black = cv2.erode(black.astype(np.uint8), np.ones((2 * margin + 1,) * 2, np.uint8)).astype(bool)
        local = points @ pose[:, :3].T + pose[:, 3]
        front = local[:, 2] > 0
        pixels = camera.img_from_cam(local[front], check_cheirality=False)
        col, row = np.floor(pixels[:, 0]).astype(int), np.floor(pixels[:, 1]).astype(int)
        inside = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
        index = np.flatnonzero(front)[inside]
        seen_out[index[far_black[row[inside], col[inside]]]] = True
    outside = int(seen_out.sum())
    return outside


@pytest.mark.slow
def test_masks_reach_every_stage_of_reconstruct(masked_run, tmp_path):
    import pycolmap

    workspace, masks = masked_run
    summary = json.loads((workspace / "summary.json").read_text())
    assert summary["registered"] == 8
    assert summary["stages"]["poses"]["details"]["masked_photos"] == 8
    assert summary["stages"]["poses"]["settings"]["masks"] == str(masks.resolve())

    # feature extraction: no keypoint on a masked pixel
    database = pycolmap.Database.open(workspace / "sfm" / "database.db")
    try:
        for image in database.read_all_images():
            keypoints = np.asarray(database.read_keypoints(image.image_id))[:, :2]
            keep = cv2.imread(str(masks / image.name), cv2.IMREAD_GRAYSCALE) > 127
            assert len(keypoints) > 50
            assert keep[keypoints[:, 1].astype(int), keypoints[:, 0].astype(int)].all(), image.name
    finally:
        database.close()

    # undistortion: our masks agree with pycolmap's undistortion of the masks taken as images
    as_images = tmp_path / "as_images"
    as_images.mkdir()
    for mask in (workspace / "sfm" / "masks").glob("*.png"):
        shutil.copyfile(mask, as_images / mask.stem)  # dinoSR0006.png.png -> dinoSR0006.png
    pycolmap.undistort_images(tmp_path / "undistorted", workspace / "sfm" / "sparse", as_images)
    for ours in sorted((workspace / "sfm" / "undistorted" / "masks").glob("*.png")):
        theirs = cv2.imread(str(tmp_path / "undistorted" / "images" / ours.stem), cv2.IMREAD_GRAYSCALE) > 127
        agree = (cv2.imread(str(ours), cv2.IMREAD_GRAYSCALE) > 127) == theirs
        assert agree.mean() > 0.995, (ours.name, agree.mean())

    # depth: a mask per view at depth-map size, no depth where it is black
    depth_masks = sorted((workspace / "depth" / "masks").glob("*.png"))
    assert len(depth_masks) == len(list((workspace / "scene" / "masks").glob("*.png"))) == summary["views"] == 8
    for mask in depth_masks:
        keep = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE) > 127
        depth = read_pfm(workspace / "depth" / "depth_est" / f"{mask.stem}.pfm")
        confidence = read_pfm(workspace / "depth" / "confidence" / f"{mask.stem}.pfm")
        assert keep.shape == depth.shape and 0.1 < keep.mean() < 0.9
        assert not depth[~keep].any() and not confidence[~keep].any() and (depth[keep] > 0).mean() > 0.9

    # fusion and mesh: nothing outside the object, checked with the photos' own cameras
    points = read_ply(workspace / "fused.ply")["points"]
    assert len(points) > 1000 and summary["points"] == len(points)
    assert _outside_user_masks(points, workspace, masks) == 0
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(workspace / "mesh.ply"))
    centroids = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)].mean(axis=1)
    assert len(centroids) > 1000 and _outside_user_masks(centroids, workspace, masks) == 0
    assert summary["mesh"]["clean"]["outside_mask_faces"] >= 0


@pytest.mark.slow
def test_fuse_takes_a_mask_folder(masked_run, tmp_path):
    """``etmvs fuse --masks``: a mask that keeps only the left half of view 0 leaves out the
    points view 0 sees on its right half."""
    workspace, _ = masked_run
    depth = workspace / "depth"
    first = cv2.imread(str(depth / "masks" / "00000000.png"), cv2.IMREAD_GRAYSCALE)
    half = np.zeros_like(first)
    half[:, : first.shape[1] // 2] = 255
    folder = tmp_path / "half"
    folder.mkdir()
    cv2.imwrite(str(folder / "00000000.png"), half)
    result = run_cli("fuse", depth, "--out", tmp_path / "half.ply", "--masks", folder, "--device", "cpu")
    assert result.exit_code == 0, result.output
    stats = json.loads((tmp_path / "half.stats.json").read_text())
    full = read_ply(workspace / "fused.ply")["points"]
    fused = read_ply(tmp_path / "half.ply")["points"]
    assert stats["outside_masks"] > 0 and stats["num_points"] == len(fused) < len(full)
    cam = np.loadtxt(depth / "cams" / "00000000_cam.txt", skiprows=1, max_rows=4)
    intrinsic = np.loadtxt(depth / "cams" / "00000000_cam.txt", skiprows=7, max_rows=3)
    image = (fused @ cam[:3, :3].T + cam[:3, 3]) @ intrinsic.T
    u = image[:, 0] / image[:, 2]
    seen = (image[:, 2] > 0) & (u > -0.5) & (u < first.shape[1] - 0.5)
    assert (u[seen] < first.shape[1] // 2 - 0.5 + 1e-3).all()

    corner = np.zeros_like(first)
    corner[0, 0] = 255  # keeps one background pixel: every point of the object is left out
    cv2.imwrite(str(folder / "00000000.png"), corner)
    result = run_cli("fuse", depth, "--out", tmp_path / "none.ply", "--masks", folder, "--device", "cpu")
    assert_one_line_error(result, "fused points fall outside the masks of 1 view(s)")
    assert not (tmp_path / "none.ply").exists()


def test_bad_masks_are_one_line_errors_before_any_work(tmp_path):
    masks = object_masks(EXAMPLE, tmp_path / "masks")
    (masks / "dinoSR0009.png").unlink()
    workspace = tmp_path / "ws"
    result = run_cli("sfm", EXAMPLE, "--workspace", workspace, "--masks", masks)
    assert_one_line_error(result, "no mask for 1 of 8 photos", "dinoSR0009.png", "--masks-partial")
    assert not (workspace / "sfm").exists() and not (workspace / "summary.json").exists()

    Image.new("L", (320, 240), 255).save(masks / "dinoSR0009.png")
    assert_one_line_error(run_cli("sfm", EXAMPLE, "--workspace", workspace, "--masks", masks),
                          "dinoSR0009.png", "mask is 320 x 240 but its photo is 640 x 480")
    Image.new("L", (640, 480), 0).save(masks / "dinoSR0009.png")
    assert_one_line_error(run_cli("sfm", EXAMPLE, "--workspace", workspace, "--masks", masks),
                          "dinoSR0009.png", "keeps no pixel")
    assert_one_line_error(run_cli("sfm", EXAMPLE, "--workspace", workspace, "--masks", tmp_path / "nowhere"),
                          "no such mask folder")
    assert not (workspace / "sfm").exists() and not (workspace / "summary.json").exists()
