"""Photos as phones and cameras store them: every EXIF orientation, and mixed portrait/landscape."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pycolmap
import pytest
from PIL import Image

from cli_helpers import run_cli
from etmvs_cli.poses.features import camera_groups
from etmvs_cli.poses.images import STORED_PIXELS, exif_orientation, scan_images, upright_folder
from etmvs_cli.poses.options import SfmOptions

#: Six neighbouring views of the dino ring, as in test_sfm.py.
SUBSET = [f"dinoSR{i:04d}.png" for i in range(7, 13)]

#: For each EXIF orientation, the stored pixels of an image whose upright view is ``a``, by the
#: EXIF 2.3 definition of the tag (which corner of the view the first stored row and column hold).
STORED_FROM_UPRIGHT = {
    1: lambda a: a,
    2: lambda a: a[:, ::-1],                      # mirrored left-right
    3: lambda a: a[::-1, ::-1],                   # turned 180 degrees
    4: lambda a: a[::-1],                         # mirrored top-bottom
    5: lambda a: a.transpose(1, 0, 2),            # mirrored along the main diagonal
    6: lambda a: np.rot90(a, 1),                  # shown after turning 90 degrees clockwise
    7: lambda a: a[::-1, ::-1].transpose(1, 0, 2),  # mirrored along the other diagonal
    8: lambda a: np.rot90(a, -1),                 # shown after turning 90 degrees anticlockwise
}


def upright_pattern(width=96, height=64) -> np.ndarray:
    """(height, width, 3) uint8 with no symmetry: a gradient and one bright corner block."""
    y, x = np.mgrid[0:height, 0:width]
    image = np.stack([x * 255 // width, y * 255 // height, np.full_like(x, 60)], axis=-1).astype(np.uint8)
    image[:12, :20] = (255, 255, 255)
    return image


def save_with_orientation(path, upright_rgb: np.ndarray, orientation: int, quality: int = 98) -> None:
    """Store ``upright_rgb`` as a phone would: the turned pixels and the tag that turns them back."""
    stored = np.ascontiguousarray(STORED_FROM_UPRIGHT[orientation](upright_rgb))
    exif = Image.Exif()
    exif[0x0112] = orientation
    exif[0x010F] = "Apple"  # a second tag that must survive
    Image.fromarray(stored).save(path, format="JPEG", quality=quality, exif=exif.tobytes())


def test_each_orientation_is_stored_upright(tmp_path):
    upright = upright_pattern()
    photos = tmp_path / "photos"
    photos.mkdir()
    for tag in range(1, 9):
        save_with_orientation(photos / f"tag{tag}.jpg", upright, tag)
    folder = scan_images(photos)
    assert folder.orientations == {f"tag{t}.jpg": t for t in range(1, 9)}
    assert folder.sizes["tag6.jpg"] == (64, 96) and folder.sizes["tag1.jpg"] == (96, 64)
    assert folder.turned() == [f"tag{t}.jpg" for t in range(2, 9)]

    # one camera per stored size before turning (landscape, portrait), one for all after
    assert [len(group) for group in camera_groups(SfmOptions(), folder)] == [4, 4]
    out = upright_folder(folder, tmp_path / "upright")
    assert camera_groups(SfmOptions(), out) == [out.names]
    assert len(camera_groups(SfmOptions(camera_mode="per-image"), out)) == 8
    assert out.root == tmp_path / "upright" and out.turned() == []
    expected_bgr = upright[:, :, ::-1]
    for tag in range(1, 9):
        name = f"tag{tag}.jpg"
        assert out.sizes[name] == (96, 64)
        stored = cv2.imread(str(out.root / name), STORED_PIXELS)
        # the upright copy as stored is what OpenCV shows of the original when it applies the tag
        shown = cv2.imread(str(photos / name), cv2.IMREAD_COLOR)
        assert stored.shape == shown.shape == expected_bgr.shape
        assert np.abs(stored.astype(int) - shown.astype(int)).mean() < 3
        assert np.abs(stored.astype(int) - expected_bgr.astype(int)).mean() < 3
        assert exif_orientation(out.root / name) == 1
        with Image.open(out.root / name) as image:
            assert image.getexif().get(0x010F) == "Apple"


def test_a_folder_without_turned_photos_is_used_as_it_is(tmp_path):
    for i in range(3):
        save_with_orientation(tmp_path / f"p{i}.jpg", upright_pattern(), 1)
    folder = scan_images(tmp_path)
    assert upright_folder(folder, tmp_path / "unused") is folder
    assert not (tmp_path / "unused").exists()


@pytest.mark.slow
def test_sfm_on_a_mixed_folder_of_turned_and_portrait_photos(dino_dir, tmp_path):
    """Landscape and portrait shots, stored turned with tags 3, 6 and 8 or upright: all register,
    each camera has its photo's upright size, and the scene shows every photo upright."""
    photos = tmp_path / "photos"
    photos.mkdir()
    tags = [1, 6, 8, 3, 6, 1]
    upright = {}
    for name, tag in zip(SUBSET, tags):
        rgb = cv2.imread(str(dino_dir / name), cv2.IMREAD_COLOR)[:, :, ::-1]
        if name in SUBSET[4:]:
            rgb = rgb[:, 100:460]  # portrait crops (360 x 480) of the landscape photos
        jpg = name.replace(".png", ".jpg")
        upright[jpg] = rgb
        save_with_orientation(photos / jpg, rgb, tag)
    workspace = tmp_path / "ws"
    result = run_cli("sfm", photos, "--workspace", workspace, "--threads", "1", "--max-image-size", "640")
    assert result.exit_code == 0, result.output
    summary = json.loads((workspace / "summary.json").read_text())
    assert summary["registered"] == 6 and summary["views"] == 6
    # one camera per upright size: the four landscape photos share one, the two portrait ones another
    cameras = pycolmap.Reconstruction(workspace / "sfm" / "sparse").cameras.values()
    assert sorted((c.width, c.height) for c in cameras) == [(360, 480), (640, 480)]
    views = json.loads((workspace / "scene" / "views.json").read_text())["views"]
    for view in views:
        scene_image = cv2.imread(str(workspace / "scene" / "images" / f"{view['id']:08d}.jpg"), cv2.IMREAD_COLOR)
        original = upright[view["name"]][:, :, ::-1]
        # undistortion may crop or stretch by a few pixels; the picture must be the upright one
        assert abs(scene_image.shape[0] - original.shape[0]) <= 0.05 * original.shape[0]
        assert abs(scene_image.shape[1] - original.shape[1]) <= 0.05 * original.shape[1]
        resized = cv2.resize(scene_image, (original.shape[1], original.shape[0])).astype(float)
        turned = cv2.resize(np.rot90(scene_image).copy(), (original.shape[1], original.shape[0])).astype(float)
        assert np.abs(resized - original).mean() < np.abs(turned - original).mean() / 2
