"""Sky in photos (etmvs_cli.sky) and the fusion leaving out the points a view sees on its sky."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from cli_helpers import run_cli
from etmvs_cli.io.ply import read_ply
from etmvs_cli.sky import MARGIN, sky_mask, sky_mask_views

CASTLE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "strecha_castle_p19" / "images"


def sky_over_a_wall(height: int = 240, width: int = 320, horizon: int = 100, sky_bgr=(235, 190, 150),
                    seed: int = 0) -> np.ndarray:
    """A smooth sky (a gentle gradient) over a textured, warm-coloured wall: (H, W, 3) BGR."""
    rng = np.random.default_rng(seed)
    image = np.empty((height, width, 3), np.float32)
    ramp = np.linspace(0.0, 20.0, horizon)[:, None, None]
    image[:horizon] = np.array(sky_bgr, np.float32) - ramp
    wall = np.array([90, 130, 190], np.float32) + rng.normal(0, 25, (height - horizon, width, 1))
    image[horizon:] = wall
    return np.clip(image, 0, 255).astype(np.uint8)


def test_a_smooth_sky_over_a_textured_wall():
    image = sky_over_a_wall()
    sky = sky_mask(image)
    assert not sky[100:].any()
    assert sky[: 100 - 3 * MARGIN].mean() > 0.97  # all of it but the margin above the horizon


@pytest.mark.parametrize("case", ["warm", "dark", "not at the top", "textured"])
def test_what_is_not_sky(case):
    image = sky_over_a_wall()
    if case == "warm":  # a smooth sunlit facade, red well above blue
        image[:100] = (120, 170, 220)
    elif case == "dark":
        image[:100] = (70, 60, 50)
    elif case == "not at the top":  # a smooth blue patch that does not reach the top edge
        image = np.flipud(image).copy()
    else:  # foliage against the sky: no smooth region
        image[:100] = np.clip(image[:100] + np.random.default_rng(1).normal(0, 30, (100, 320, 1)), 0, 255)
    assert not sky_mask(image).any()


def test_the_sky_of_a_real_courtyard():
    if not CASTLE.is_dir():
        pytest.skip("../shared/data/strecha_castle_p19 is not here")
    image = cv2.imread(str(sorted(CASTLE.iterdir())[0]))
    image = cv2.resize(image, (768, 512), interpolation=cv2.INTER_AREA)
    sky = sky_mask(image)
    assert 0.05 < sky.mean() < 0.3
    assert not sky[256:].any()  # the facades and the cobbles below the middle never


W, H, FOCAL, BASELINE, WALL_DEPTH, HALO_DEPTH, HORIZON = 128, 96, 100.0, 0.1, 2.0, 6.0, 40


def courtyard_workspace(root: Path, views: int = 6) -> Path:
    """Cameras side by side (0.1 apart along x, looking along +z) see a textured warm wall at
    depth 2 below row 40 and a smooth sky above it. The network's sky depths are noise, but for
    a small patch of a plane at depth 6 that every view agrees on: the halo. Depth folder layout."""
    from etmvs_cli.io.mvsnet import CamFile, PairEntry, write_cam, write_pair, write_pfm

    rng = np.random.default_rng(0)
    intrinsic = np.array([[FOCAL, 0, W / 2], [0, FOCAL, H / 2], [0, 0, 1]], np.float32)
    rows, columns = np.mgrid[0:H, 0:W].astype(np.float32)
    wall_colour = np.array([90, 130, 190], np.float32) + rng.normal(0, 25, (H, 2 * W, 1)).astype(np.float32)
    entries = []
    for j in range(views):
        extrinsic = np.eye(4, dtype=np.float32)
        extrinsic[0, 3] = -BASELINE * j
        write_cam(root / "cams" / f"{j:08d}_cam.txt",
                  CamFile(extrinsic=extrinsic, intrinsic=intrinsic, depth_min=1.0, depth_interval=0.05))
        depth = rng.uniform(3.0, 12.0, (H, W)).astype(np.float32)
        depth[HORIZON:] = WALL_DEPTH
        halo_x = (columns - W / 2) * HALO_DEPTH / FOCAL + BASELINE * j  # where a pixel meets the plane at 6
        halo_y = (rows - H / 2) * HALO_DEPTH / FOCAL
        depth[(halo_x > 0.0) & (halo_x < 0.3) & (halo_y > -2.4) & (halo_y < -1.8)] = HALO_DEPTH
        write_pfm(root / "depth_est" / f"{j:08d}.pfm", depth)
        write_pfm(root / "confidence" / f"{j:08d}.pfm", np.ones((H, W), np.float32))
        image = np.empty((H, W, 3), np.float32)
        image[:HORIZON] = np.linspace((240, 200, 160), (225, 185, 150), HORIZON)[:, None, :]
        shift = int(round(FOCAL * BASELINE * j / WALL_DEPTH))  # the wall's texture moves with the camera
        image[HORIZON:] = wall_colour[HORIZON:, shift:shift + W]
        (root / "images").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "images" / f"{j:08d}.png"), np.clip(image, 0, 255).astype(np.uint8))
        entries.append(PairEntry(ref=j, sources=[s for s in range(views) if s != j]))
    write_pair(root / "pair.txt", entries)
    return root


def test_fusion_leaves_out_the_halo_and_keeps_the_wall(tmp_path):
    workspace = courtyard_workspace(tmp_path / "ws")
    plain = run_cli("fuse", workspace, "--out", tmp_path / "plain.ply", "--method", "pcd", "--min-views", "3")
    assert plain.exit_code == 0, plain.output
    carved = run_cli("fuse", workspace, "--out", tmp_path / "sky.ply", "--method", "pcd", "--min-views", "3", "--sky")
    assert carved.exit_code == 0, carved.output
    before, after = read_ply(tmp_path / "plain.ply")["points"], read_ply(tmp_path / "sky.ply")["points"]
    halo = np.abs(before[:, 2] - HALO_DEPTH) < 0.1
    wall = np.abs(before[:, 2] - WALL_DEPTH) < 0.05
    assert halo.sum() > 20 and wall.sum() > 1000 and (halo | wall).all()
    assert len(after) == wall.sum()  # the halo is gone, every wall point stays
    assert np.abs(after[:, 2] - WALL_DEPTH).max() < 0.05
    stats = json.loads((tmp_path / "sky.stats.json").read_text())
    assert stats["sky_points"] == halo.sum()
    assert f"{halo.sum():,} points on the sky of some view left out" in carved.output
    assert len(list((tmp_path / "sky_sky").glob("*.png"))) == 6  # the masks it used, beside the cloud


def test_a_smooth_region_the_points_cover_is_a_surface(fixtures_dir, tmp_path):
    """A sky painted over the top of the dino's view 0, which its fused points cover densely:
    without the points it reads as sky, with them it is a surface and no point goes."""
    workspace = tmp_path / "ws"
    shutil.copytree(fixtures_dir / "fusion_dino", workspace)
    image_path = workspace / "images" / "00000000.jpg"
    image = cv2.imread(str(image_path))
    image[:80] = np.linspace((240, 200, 160), (225, 185, 150), 80)[:, None, :].astype(np.uint8)
    cv2.imwrite(str(image_path), image, [cv2.IMWRITE_JPEG_QUALITY, 100])
    points = read_ply(workspace / "fused_reference.ply")["points"]
    assert 0 in sky_mask_views(workspace)
    assert 0 not in sky_mask_views(workspace, points)
