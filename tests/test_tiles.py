"""Fusion in spatial tiles (``--tile-points``), voxel merging (``--voxel``) and LAS/LAZ output:
the tiles hold exactly the untiled cloud's points, each once; reruns resume; bad input fails
in one line."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import laspy
import numpy as np
import pytest

from cli_helpers import assert_one_line_error, run_cli
from etmvs_cli.fusion import FusionOptions, fuse_workspace
from etmvs_cli.fusion.tiled import TileOptions, fuse_tiled, tiles_dir_for
from etmvs_cli.fusion.tiles import TilePlan, box_seen_by, plan_tiles
from etmvs_cli.fusion.voxel import voxel_merge
from etmvs_cli.io.clouds import read_cloud
from etmvs_cli.io.las import read_las
from etmvs_cli.io.ply import read_ply


def _rows(cloud: dict) -> np.ndarray:
    """A cloud's points and colours as (N, 6) float64 rows in lexicographic order."""
    rows = np.concatenate([cloud["points"].astype(np.float64), cloud["colors"].astype(np.float64)], axis=1)
    return rows[np.lexsort(rows.T[::-1])]


# --- the plan -----------------------------------------------------------------------------------
def test_the_plan_puts_every_point_in_one_tile_within_the_budget():
    rng = np.random.default_rng(3)
    points = np.concatenate([rng.normal(0, 1, (6000, 3)), rng.normal(8, 0.2, (2000, 3))])
    plan = plan_tiles(points, np.full(len(points), 5.0), budget=5000)  # 40,000 points planned
    tile = plan.assign(points)
    counts = np.bincount(tile, minlength=plan.num_tiles) * 5.0
    assert plan.num_tiles >= 8 and counts.max() <= 5000 * 1.01
    # the regions cover space without overlap: each point lies in the box of its tile alone
    boxes = plan.bounds()
    inside = np.stack([((points >= lo) & (points < hi)).all(axis=1) for lo, hi in boxes], axis=1)
    assert (inside.sum(axis=1) == 1).all()
    np.testing.assert_array_equal(inside.argmax(axis=1), tile)
    # far away points still get a tile, and the plan survives its JSON form
    far = np.array([[1e6, -1e6, 0.0], [-1e9, 0.0, 1e9]])
    again = TilePlan.from_dict(json.loads(json.dumps(plan.to_dict())))
    np.testing.assert_array_equal(again.assign(np.concatenate([points, far])), plan.assign(np.concatenate([points, far])))


def test_a_plan_in_voxel_cells_never_splits_a_cell():
    rng = np.random.default_rng(4)
    points = rng.uniform(-1, 1, (20000, 3))
    plan = plan_tiles(points, np.ones(len(points)), budget=2000, voxel=0.05)
    tile = plan.assign(points)
    assert plan.num_tiles >= 10
    cells = np.floor(points / 0.05)
    _, cell = np.unique(cells, axis=0, return_inverse=True)
    tiles_of_cell = np.unique(np.stack([cell.ravel(), tile], axis=1), axis=0)[:, 0]
    assert len(tiles_of_cell) == len(np.unique(tiles_of_cell))  # one tile per cell


def test_voxel_merge_averages_each_cell():
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.1], [1.5, 0.5, 0.5], [0.2, 0.4, 0.3]], np.float32)
    colors = np.array([[0, 0, 0], [10, 20, 30], [200, 200, 200], [20, 40, 61]], np.uint8)
    normals = np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0], [0, 0, 1]], np.float32)
    merged = voxel_merge(points, colors, normals, 1.0)
    np.testing.assert_allclose(merged.points, [[0.2, 0.7 / 3, 0.5 / 3], [1.5, 0.5, 0.5]], rtol=1e-6)
    np.testing.assert_array_equal(merged.colors, [[10, 20, 30], [200, 200, 200]])  # 91 / 3 = 30.3 -> 30
    np.testing.assert_allclose(merged.normals, [[0, 1 / 5 ** 0.5, 2 / 5 ** 0.5], [1, 0, 0]], rtol=1e-6)
    np.testing.assert_array_equal(merged.first, [0, 2])


def test_box_visibility_is_conservative():
    intrinsic = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    extrinsic = np.eye(4)
    assert box_seen_by(np.array([-0.1, -0.1, 1.0]), np.array([0.1, 0.1, 2.0]), intrinsic, extrinsic, 80, 100)
    assert not box_seen_by(np.array([-1.0, -1, -3]), np.array([1.0, 1, -2]), intrinsic, extrinsic, 80, 100)  # behind
    assert not box_seen_by(np.array([5.0, -0.1, 1]), np.array([6.0, 0.1, 2]), intrinsic, extrinsic, 80, 100)  # beside
    assert box_seen_by(np.array([5.0, -0.1, -1]), np.array([6.0, 0.1, 2]), intrinsic, extrinsic, 80, 100)  # straddles


# --- tiled fusion of the reference fixture ------------------------------------------------------
@pytest.fixture(scope="module")
def untiled(fixtures_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("untiled") / "cloud.ply"
    fuse_workspace(fixtures_dir / "fusion_dino", out, FusionOptions(device="cpu"))
    return read_ply(out)


def test_tiles_hold_the_untiled_points_each_once(fixtures_dir, tmp_path, untiled):
    out = tmp_path / "cloud.ply"
    result = fuse_tiled(fixtures_dir / "fusion_dino", out, FusionOptions(device="cpu"),
                        TileOptions(points_per_tile=40_000))
    assert result.num_points == len(untiled["points"]) > 100_000
    assert sum(1 for n in result.tile_points if n) >= 8
    index = json.loads(result.index_path.read_text())
    assert index["complete"] and index["num_points"] == result.num_points
    assert not (result.tiles_dir / "parts").exists()
    plan = TilePlan.from_dict(index["plan"])
    tiles = []
    for entry in index["tiles"]:
        if entry["file"] is None:
            continue
        tile = read_ply(result.tiles_dir / entry["file"])
        assert len(tile["points"]) == entry["points"]
        assert (plan.assign(tile["points"]) == entry["tile"]).all()  # each tile holds its region alone
        tiles.append(tile)
    union = {key: np.concatenate([t[key] for t in tiles]) for key in ("points", "colors")}
    np.testing.assert_array_equal(_rows(union), _rows(untiled))
    np.testing.assert_array_equal(_rows(read_ply(out)), _rows(untiled))  # the merged cloud


def test_voxel_merging_in_tiles_equals_merging_the_whole_cloud(fixtures_dir, tmp_path, untiled):
    options = FusionOptions(device="cpu", voxel=0.002)
    whole = fuse_workspace(fixtures_dir / "fusion_dino", tmp_path / "whole.ply", options)
    tiled = fuse_tiled(fixtures_dir / "fusion_dino", tmp_path / "tiled.ply", options,
                       TileOptions(points_per_tile=30_000))
    assert sum(1 for n in tiled.tile_points if n) >= 8
    assert 1000 < whole.num_points < len(untiled["points"]) / 10
    np.testing.assert_array_equal(_rows(read_ply(tmp_path / "tiled.ply")), _rows(read_ply(tmp_path / "whole.ply")))
    # no two points share a cell
    cells = np.floor(read_ply(tmp_path / "tiled.ply")["points"].astype(np.float64) / 0.002)
    assert len(np.unique(cells, axis=0)) == tiled.num_points


def test_masks_carve_the_tiles_as_the_whole_cloud(fixtures_dir, tmp_path):
    workspace = tmp_path / "ws"
    shutil.copytree(fixtures_dir / "fusion_dino", workspace)
    (workspace / "masks").mkdir()
    for view in range(4):  # views 0-3 leave out the left third of what they see
        mask = np.full((240, 320), 255, np.uint8)
        mask[:, :107] = 0
        cv2.imwrite(str(workspace / "masks" / f"{view:08d}.png"), mask)
    whole = fuse_workspace(workspace, tmp_path / "whole.ply", FusionOptions(device="cpu"))
    tiled = fuse_tiled(workspace, tmp_path / "tiled.ply", FusionOptions(device="cpu"), TileOptions(points_per_tile=40_000))
    assert whole.outside_masks > 10_000
    assert tiled.outside_masks == whole.outside_masks
    np.testing.assert_array_equal(_rows(read_ply(tmp_path / "tiled.ply")), _rows(read_ply(tmp_path / "whole.ply")))


def test_an_interrupted_run_resumes(fixtures_dir, tmp_path):
    out = tmp_path / "cloud.ply"
    tiles = TileOptions(points_per_tile=40_000, keep_parts=True)
    first = fuse_tiled(fixtures_dir / "fusion_dino", out, FusionOptions(device="cpu"), tiles)
    folder = first.tiles_dir
    written = sorted(folder.glob("tile_*.ply"))
    before = {path.name: path.read_bytes() for path in written}
    # as if stopped in the tiles pass: one tile not yet written, the index not yet complete
    lost = written[2]
    lost.unlink()
    (folder / lost.with_suffix(".json").name).unlink()
    index = json.loads((folder / "index.json").read_text())
    (folder / "index.json").write_text(json.dumps(index | {"complete": False}))
    (folder / "parts" / "00000003.npy").unlink()  # and one view not yet fused
    mtimes = {path.name: path.stat().st_mtime_ns for path in folder.glob("tile_*.ply")}
    again = fuse_tiled(fixtures_dir / "fusion_dino", out, FusionOptions(device="cpu"), tiles)
    assert again.tile_points == first.tile_points
    assert {path.name: path.read_bytes() for path in sorted(folder.glob("tile_*.ply"))} == before
    assert all(folder.joinpath(name).stat().st_mtime_ns == mtime for name, mtime in mtimes.items())
    # other settings start over
    changed = fuse_tiled(fixtures_dir / "fusion_dino", out, FusionOptions(device="cpu", voxel=0.01), tiles)
    assert changed.num_points < first.num_points / 10


def test_las_and_laz_clouds_read_back(fixtures_dir, tmp_path, untiled):
    result = fuse_tiled(fixtures_dir / "fusion_dino", tmp_path / "cloud.laz", FusionOptions(device="cpu"),
                        TileOptions(points_per_tile=100_000))
    assert sorted(p.suffix for p in result.tiles_dir.glob("tile_*.*") if p.suffix != ".json") == [".laz"] * sum(
        1 for n in result.tile_points if n)
    las = laspy.read(tmp_path / "cloud.laz")
    assert las.header.version.major == 1 and las.header.version.minor == 4
    assert len(las.points) == len(untiled["points"])
    points = np.stack([las.x, las.y, las.z], axis=1)
    ours = _rows(untiled)[:, :3]
    order = np.lexsort(points.T[::-1])
    np.testing.assert_allclose(points[order], ours, atol=las.header.scales.max())
    np.testing.assert_allclose(las.header.mins, ours.min(axis=0), atol=las.header.scales.max())
    assert set(las.point_format.extra_dimension_names) == {"NormalX", "NormalY", "NormalZ"}
    # colours stored on 16 bits, read back to the same 8-bit values
    back = read_las(tmp_path / "cloud.laz")
    np.testing.assert_array_equal(np.sort(back["colors"].ravel()), np.sort(untiled["colors"].ravel()))
    # the untiled fusion writes LAS too
    fuse_workspace(fixtures_dir / "fusion_dino", tmp_path / "whole.las", FusionOptions(device="cpu", views=[0, 1]))
    assert len(laspy.read(tmp_path / "whole.las").points) == len(read_cloud(tmp_path / "whole.las")["points"]) > 1000


def test_fuse_command_with_tiles(fixtures_dir, tmp_path, untiled):
    out = tmp_path / "cloud.ply"
    result = run_cli("fuse", fixtures_dir / "fusion_dino", "--out", out, "--tile-points", 60_000, "--merge", "never")
    assert result.exit_code == 0, result.output
    assert "tiles to" in result.output and not out.exists()
    index = json.loads((tiles_dir_for(out) / "index.json").read_text())
    assert index["merged"] is None and index["num_points"] == len(untiled["points"])
    stats = json.loads(out.with_suffix(".stats.json").read_text())
    assert stats["num_points"] == index["num_points"] and stats["cloud"] is None


@pytest.mark.parametrize("args, fragments", [
    (["--tile-points", -5], ["--tile-points", "-5"]),
    (["--tile-points", 10, "--merge", "sometimes"], ["--merge", "'sometimes'"]),
    (["--voxel", -0.1], ["--voxel", "-0.1"]),
    (["--tile-points", 10, "--mesh", "m.ply"], ["--mesh", "--tile-points"]),
    (["--tile-points", 10, "--sky"], ["--sky", "--tile-points"]),
])
def test_bad_tile_options_fail_in_one_line(fixtures_dir, tmp_path, args, fragments):
    out = tmp_path / "cloud.ply"
    result = run_cli("fuse", fixtures_dir / "fusion_dino", "--out", out, *args)
    assert_one_line_error(result, *fragments)
    assert not out.exists() and not tiles_dir_for(out).exists()


def test_a_cloud_name_other_than_ply_las_laz_fails_in_one_line(fixtures_dir, tmp_path):
    assert_one_line_error(run_cli("fuse", fixtures_dir / "fusion_dino", "--out", tmp_path / "cloud.xyz"),
                          "cloud.xyz", ".las")


def test_laz_without_laspy_says_what_to_install(fixtures_dir, tmp_path, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "laspy", None)  # as on a machine without the extra
    result = run_cli("fuse", fixtures_dir / "fusion_dino", "--out", tmp_path / "cloud.laz", "--views", "0")
    assert_one_line_error(result, "etmvs[las]")
    assert not (tmp_path / "cloud.laz").exists()


def test_a_mask_folder_without_a_view_s_mask_fails_as_without_tiles(fixtures_dir, tmp_path):
    (tmp_path / "masks").mkdir()
    cv2.imwrite(str(tmp_path / "masks" / "other.png"), np.full((240, 320), 255, np.uint8))
    for extra in ([], ["--tile-points", 40_000]):
        out = tmp_path / "cloud.ply"
        result = run_cli("fuse", fixtures_dir / "fusion_dino", "--out", out, "--masks", tmp_path / "masks", *extra)
        assert_one_line_error(result, "no mask named like a view", "masks")
        assert not out.exists() and not tiles_dir_for(out).exists()
