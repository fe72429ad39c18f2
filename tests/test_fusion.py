"""Fusion: the reference fixture, hand-made cases with known answers, meshing, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import torch
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from etmvs_cli.cli import app
from etmvs_cli.fusion import FusionOptions, fuse_cloud, fuse_workspace
from etmvs_cli.fusion.consistency import average_depth
from etmvs_cli.fusion.dynamic import DynamicCheck
from etmvs_cli.fusion.mesh import MeshOptions, mesh_point_cloud
from etmvs_cli.geometry.reprojection import (
    reproject_through_sources,
    reprojection_errors,
    round_trip_cameras,
    sample_bilinear,
)
from etmvs_cli.io.mvsnet import CamFile, PairEntry, write_cam, write_pair, write_pfm
from etmvs_cli.io.ply import read_ply
from etmvs_cli.preview import render_mesh

# ----------------------------------------------------------------------------------------------
# A hand-made workspace: a fronto-parallel plane at depth 2 seen by six cameras side by side.
#
# Camera j sits at x = 0.1 j, looking down +z; f = 100, so a point of the plane moves by
# f * 0.1 j / 2 = 5 j pixels between view 0 and view j: reference pixel column x lands on column
# x - 5 j of source j, exactly on a pixel, inside the source when x >= 5 j. Source 1's depth map
# is 0.5 % too far: its round trip lands 0.025 px away with a relative depth error of 0.005, so
# it agrees under the MVSNet thresholds (1 px, 0.01) but not under pcd's (0.25 px, 0.001) nor
# under any level of the dynamic check (at most 0.001). Rows 0..7 of view 0 have confidence 0.5.
# ----------------------------------------------------------------------------------------------
WIDTH, HEIGHT, PLANE_DEPTH, FOCAL, BASELINE = 64, 48, 2.0, 100.0, 0.1
LOW_CONFIDENCE_ROWS = 8
COLOUR = (200, 40, 90)  # RGB of view 0


def _intrinsic() -> np.ndarray:
    return np.array([[FOCAL, 0, 32.0], [0, FOCAL, 24.0], [0, 0, 1]], np.float32)


def make_plane_workspace(root: Path, views: int = 6, double_size_view: int | None = None) -> Path:
    """The plane workspace; ``double_size_view`` is rendered at twice the resolution (K x 2)."""
    entries = []
    for j in range(views):
        scale = 2 if j == double_size_view else 1
        extrinsic = np.eye(4, dtype=np.float32)
        extrinsic[0, 3] = -BASELINE * j  # world-to-camera of a camera at x = 0.1 j
        intrinsic = _intrinsic()
        intrinsic[:2] *= scale
        write_cam(root / "cams" / f"{j:08d}_cam.txt",
                  CamFile(extrinsic=extrinsic, intrinsic=intrinsic, depth_min=1.0, depth_interval=0.01))
        depth = np.full((HEIGHT * scale, WIDTH * scale), PLANE_DEPTH * (1.005 if j == 1 else 1.0), np.float32)
        write_pfm(root / "depth_est" / f"{j:08d}.pfm", depth)
        confidence = np.ones(depth.shape, np.float32)
        if j == 0:
            confidence[:LOW_CONFIDENCE_ROWS] = 0.5
        write_pfm(root / "confidence" / f"{j:08d}.pfm", confidence)
        image = np.zeros((*depth.shape, 3), np.uint8)
        image[:] = COLOUR[::-1] if j == 0 else (10, 10, 10)  # BGR on disk
        (root / "images").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "images" / f"{j:08d}.png"), image)
        entries.append(PairEntry(ref=j, sources=[s for s in range(views) if s != j]))
    write_pair(root / "pair.txt", entries)
    return root


def expected_columns(min_agreeing: int, source_one_agrees: bool) -> int:
    """Columns x of view 0 with at least ``min_agreeing`` sources j (5 j <= x) agreeing."""
    sources = range(1 if source_one_agrees else 2, 6)
    return sum(1 for x in range(WIDTH) if sum(5 * j <= x for j in sources) >= min_agreeing)


@pytest.fixture()
def plane_ws(tmp_path: Path) -> Path:
    return make_plane_workspace(tmp_path / "ws")


# --- geometry ---------------------------------------------------------------------------------
def test_sample_bilinear_matches_cv2_remap():
    rng = np.random.default_rng(1)
    image = rng.random((7, 9)).astype(np.float32)
    x = np.array([[0.0, 1.25, 8.0, 8.5, -0.5, -1.0, 3.999, 9.2, 4.5, 1e9]], np.float32)
    y = np.array([[0.0, 2.5, 6.0, 3.0, 1.0, 2.0, 6.5, 3.0, -0.75, 1.0]], np.float32)
    expected = cv2.remap(image, x, y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    got = sample_bilinear(torch.from_numpy(image)[None], torch.from_numpy(x), torch.from_numpy(y))
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-6)


def test_round_trip_of_a_plane():
    k = torch.from_numpy(_intrinsic())
    e_ref = torch.eye(4)
    e_src = torch.eye(4)[None].repeat(2, 1, 1)
    e_src[0, 0, 3], e_src[1, 1, 3] = -0.1, 0.05  # cameras at x = 0.1 and y = -0.05
    cameras = round_trip_cameras(k, e_ref, k[None].repeat(2, 1, 1), e_src, [(HEIGHT, WIDTH)] * 2)
    pixels = torch.tensor([[20.0, 40.0, 33.5], [10.0, 30.0, 12.25]])
    depth = torch.full((3,), PLANE_DEPTH)
    consistent = torch.full((2, HEIGHT, WIDTH), PLANE_DEPTH)
    dist, rel = reprojection_errors(reproject_through_sources(pixels, depth, cameras, consistent), pixels, depth)
    assert dist.max() < 1e-4 and rel.max() < 1e-6
    # a source that sees the plane 1 % farther: its point lies 1 % farther along its own ray
    farther = consistent * 1.01
    trip = reproject_through_sources(pixels, depth, cameras, farther)
    torch.testing.assert_close(trip.depth, torch.full((2, 3), PLANE_DEPTH * 1.01))
    shift = FOCAL * 0.1 * (1 / PLANE_DEPTH - 1 / (PLANE_DEPTH * 1.01))  # parallax lost at 1 % more depth
    torch.testing.assert_close(trip.x[0] - pixels[0], torch.full((3,), -shift), atol=1e-4, rtol=0)
    torch.testing.assert_close(trip.y[0], pixels[1], atol=1e-4, rtol=0)
    torch.testing.assert_close(trip.y[1] - pixels[1], torch.full((3,), shift / 2), atol=1e-4, rtol=0)


def test_dynamic_levels_follow_the_ten_thresholds():
    check = DynamicCheck()
    nan, inf = float("nan"), float("inf")
    dist = torch.tensor([0.1, 0.6, 4.9, 5.0, 0.1, 0.1, 0.1, nan, 0.1, inf, 0.1])
    rel = torch.tensor([1e-5, 1e-5, 1e-5, 1e-5, 2.2e-5, 9.9e-4, 1.01e-3, 0.0, nan, 0.0, inf])
    # level (0-based) = smallest i - 1 with dist < i / 2 and rel < log10(max(i, 1.05)) / 1000
    expected = [0, 1, 9, 10, 1, 9, 10, 10, 10, 10, 10]
    assert check.agreement_level(dist[None], rel[None])[0].tolist() == expected
    weight = check.check(dist[None], rel[None]).weight[0]
    assert weight.tolist() == [float(level < 10) for level in expected]


def test_sources_that_disagree_do_not_enter_the_average():
    # three sources: two agree at level 1 (depths 2.00002 and 1.99998), one is broken (NaN / inf)
    ref_depth = torch.tensor([2.0, 2.0])
    trip_depth = torch.tensor([[2.00002, 2.00002], [1.99998, 1.99998], [float("nan"), float("inf")]])
    dist = torch.tensor([[0.1, 0.1], [0.1, 0.1], [float("nan"), 0.1]])
    rel = (trip_depth - ref_depth).abs() / ref_depth
    consistency = DynamicCheck().check(dist, rel)
    assert consistency.geometric.tolist() == [True, True]
    assert consistency.used_count.tolist() == [2, 2]
    torch.testing.assert_close(average_depth(ref_depth, trip_depth, consistency), torch.full((2,), 2.0))


def test_dynamic_witness_rule_counts_sources_per_level():
    check = DynamicCheck()
    far = (torch.full((10,), 9.0), torch.full((10,), 1.0))  # nobody agrees
    cases = {  # number of sources at (dist, rel) -> passes?
        "one source at level 1": ([(0.1, 0.0)], True),
        "one source at level 2": ([(0.7, 0.0)], False),
        "two sources at level 2": ([(0.7, 0.0)] * 2, True),
        "nine sources at level 10": ([(4.6, 9e-4)] * 9, False),
        "ten sources at level 10": ([(4.6, 9e-4)] * 10, True),
    }
    for name, (agreeing, passes) in cases.items():
        dist, rel = far[0].clone(), far[1].clone()
        for s, (d, r) in enumerate(agreeing):
            dist[s], rel[s] = d, r
        result = check.check(dist[:, None], rel[:, None])
        assert bool(result.geometric[0]) is passes, name
        assert int(result.used_count[0]) == len(agreeing), name


# --- hand-made workspace: exact answers ---------------------------------------------------------
@pytest.mark.parametrize(
    ("options", "min_agreeing", "source_one_agrees"),
    [
        (dict(method="pcd", min_views=3), 3, False),
        (dict(method="pcd", min_views=3, max_reproj_px=1.0, max_rel_depth=0.01), 3, True),
        (dict(method="dynamic"), 1, False),
    ],
)
def test_plane_workspace_keeps_exactly_the_pixels_with_enough_witnesses(plane_ws, options, min_agreeing,
                                                                         source_one_agrees):
    cloud = fuse_cloud(plane_ws, FusionOptions(views=[0], device="cpu", normals="none", **options))
    rows = HEIGHT - LOW_CONFIDENCE_ROWS
    assert cloud.num_points == rows * expected_columns(min_agreeing, source_one_agrees)
    assert (cloud.colors == np.array(COLOUR, np.uint8)).all()
    if cloud.num_points:
        # without source 1 every averaged depth is the plane's; with it, the mean moves off
        z = cloud.points[:, 2]
        if source_one_agrees:
            assert z.max() > PLANE_DEPTH + 1e-4
        else:
            np.testing.assert_allclose(z, PLANE_DEPTH, atol=1e-5)
        # points lie on their pixel's ray: x = (col - cx) z / f
        cols = np.round(cloud.points[:, 0] * FOCAL / z + 32.0)
        assert cols.min() >= 0 and cols.max() < WIDTH


def test_sources_of_another_resolution(tmp_path):
    workspace = make_plane_workspace(tmp_path / "ws", double_size_view=3)
    cloud = fuse_cloud(workspace, FusionOptions(method="pcd", min_views=3, views=[0], device="cpu", normals="none"))
    assert cloud.num_points == (HEIGHT - LOW_CONFIDENCE_ROWS) * expected_columns(3, False)


def test_pcd_default_thresholds_need_five_sources(plane_ws):
    # only columns x >= 25 see sources 1..5, and source 1 never agrees: nothing passes
    with pytest.raises(Exception, match="geometric test"):
        fuse_workspace(plane_ws, plane_ws.parent / "none.ply", FusionOptions(method="pcd", views=[0], device="cpu"))
    assert not (plane_ws.parent / "none.ply").exists()


def test_stats_and_masks_are_written(plane_ws, tmp_path):
    out = tmp_path / "out" / "cloud.ply"
    result = fuse_workspace(plane_ws, out, FusionOptions(method="dynamic", views=[0], device="cpu",
                                                          save_masks=True, normals="depth"))
    stats = json.loads(result.stats_path.read_text())
    assert stats["num_points"] == result.num_points == read_ply(out)["points"].shape[0]
    view = stats["views"][0]
    assert view["photometric"] == pytest.approx((HEIGHT - LOW_CONFIDENCE_ROWS) / HEIGHT)
    assert view["geometric"] == pytest.approx(expected_columns(1, False) / WIDTH)
    assert view["points"] == result.num_points
    masks = {name: cv2.imread(str(result.mask_dir / f"00000000_{name}.png"), cv2.IMREAD_GRAYSCALE) > 0
             for name in ("photo", "geo", "final")}
    assert masks["final"].sum() == result.num_points
    assert (masks["final"] == (masks["photo"] & masks["geo"])).all()
    assert masks["geo"][:LOW_CONFIDENCE_ROWS].any()  # the geometric test ran on every pixel
    normals = read_ply(out)["normals"]
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-4)  # a fronto-parallel plane
    assert (normals[:, 2] < 0).all()  # facing the cameras


# --- the reference fixture --------------------------------------------------------------------
def test_matches_reference_fixture(fixtures_dir):
    workspace = fixtures_dir / "fusion_dino"
    reference = read_ply(workspace / "fused_reference.ply")["points"]
    cloud = fuse_cloud(workspace, FusionOptions(device="cpu", normals="none"))
    ours = cloud.points.astype(np.float64)
    assert abs(len(ours) - len(reference)) <= 0.002 * len(reference)
    near_ours = cKDTree(reference).query(ours, distance_upper_bound=1e-5)[0] < 1e-5
    near_reference = cKDTree(ours).query(reference, distance_upper_bound=1e-5)[0] < 1e-5
    assert near_ours.mean() >= 0.999
    assert near_reference.mean() >= 0.999


def test_views_fused_in_parallel_give_the_same_cloud(fixtures_dir):
    workspace = fixtures_dir / "fusion_dino"
    threads = torch.get_num_threads()
    one = fuse_cloud(workspace, FusionOptions(device="cpu", normals="depth", workers=1))
    three = fuse_cloud(workspace, FusionOptions(device="cpu", normals="depth", workers=3))
    assert [v.view for v in three.views] == [v.view for v in one.views]
    assert [v.points for v in three.views] == [v.points for v in one.views]
    np.testing.assert_array_equal(three.points, one.points)
    np.testing.assert_array_equal(three.colors, one.colors)
    np.testing.assert_array_equal(three.normals, one.normals)
    assert torch.get_num_threads() == threads  # restored after the parallel run


def test_mesh_from_fused_fixture_cloud(fixtures_dir, tmp_path):
    workspace = fixtures_dir / "fusion_dino"
    cloud_path = tmp_path / "cloud.ply"
    result = fuse_workspace(workspace, cloud_path, FusionOptions(views=[0, 1, 2, 3], device="cpu"))
    meshed = mesh_point_cloud(result.points, result.normals, result.colors, tmp_path / "mesh.ply",
                              MeshOptions(depth=7, density_quantile=0.05))
    mesh = o3d.io.read_triangle_mesh(str(meshed.path))
    vertices = np.asarray(mesh.vertices)
    assert len(mesh.triangles) == meshed.num_triangles > 1000
    assert mesh.has_vertex_colors()
    assert meshed.trimmed_vertices > 0
    # trimmed and cropped: the surface stays on the data instead of ballooning around it
    distance = cKDTree(result.points).query(vertices)[0]
    extent = np.ptp(result.points, axis=0).max()
    assert np.median(distance) < 0.01 * extent
    low, high = result.points.min(0), result.points.max(0)
    assert (vertices >= low - 0.03 * extent).all() and (vertices <= high + 0.03 * extent).all()


def _sphere(count: int) -> np.ndarray:
    """(count, 3) points spread evenly over the unit sphere (a Fibonacci lattice)."""
    k = np.arange(count) + 0.5
    polar, azimuth = np.arccos(1 - 2 * k / count), np.pi * (1 + 5 ** 0.5) * k
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)


def test_a_few_stray_points_do_not_coarsen_the_mesh(tmp_path):
    surface = _sphere(20000)
    strays = 30 * _sphere(20)  # 0.1 % of the points, 30 radii away
    cloud = np.concatenate([surface, strays])

    def mesh(points, **options):
        result = mesh_point_cloud(points, points, None, tmp_path / "mesh.ply", MeshOptions(depth=7, **options))
        return result, np.asarray(o3d.io.read_triangle_mesh(str(result.path)).vertices)

    clean, _ = mesh(surface)
    meshed, vertices = mesh(cloud)
    assert meshed.stray_points == len(strays) and clean.stray_points == 0  # every surface point meshed
    assert abs(meshed.num_vertices - clean.num_vertices) < 0.05 * clean.num_vertices
    assert np.abs(vertices).max() < 1.1
    kept_all, _ = mesh(cloud, stray_share=0)  # the octree spans the strays: cells 30 times as large
    assert kept_all.stray_points == 0 and kept_all.num_vertices < 0.2 * clean.num_vertices


def test_the_mesh_preview_of_a_sphere_is_its_shaded_disc():
    """A unit sphere 5 away along the optical axis: its outline is a circle of radius
    f r / sqrt(d^2 - r^2) pixels, lit fully where the surface faces the camera, dimly at the rim."""
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=80)
    focal, size = 200.0, 129
    intrinsic = np.array([[focal, 0, size // 2], [0, focal, size // 2], [0, 0, 1]])
    extrinsic = np.eye(4)
    extrinsic[2, 3] = 5.0  # world to camera: the sphere's centre at depth 5
    image = render_mesh(np.asarray(sphere.vertices), np.asarray(sphere.triangles), intrinsic, extrinsic, size, size)
    assert image.shape == (size, size, 3) and image.dtype == np.uint8
    outline = focal / np.sqrt(5.0 ** 2 - 1.0)
    lit = image[..., 0] > 0
    assert abs(lit.sum() - np.pi * outline ** 2) < 0.03 * np.pi * outline ** 2
    assert image[size // 2, size // 2, 0] >= 250  # facing the camera
    rim = image[size // 2, size // 2 + int(outline) - 1, 0]
    assert 0 < rim < 120  # seen edge-on
    assert image[0, 0].tolist() == [0, 0, 0]  # no surface there


# --- bad input through the real command line ----------------------------------------------------
def _run_fuse(workspace: Path, out: Path, *extra: str):
    result = CliRunner().invoke(app, ["fuse", str(workspace), "--out", str(out), "--device", "cpu",
                                      "--normals", "none", *extra])
    lines = [line for line in result.output.splitlines() if line.strip()]
    return result, lines


def _assert_clean_failure(result, lines, out: Path, *needles: str) -> None:
    assert result.exit_code != 0
    assert len(lines) == 1, lines
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in lines[0], lines[0]
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.stem}")]  # no temp file left


def test_cli_fuses_the_plane(plane_ws, tmp_path):
    out = tmp_path / "cli.ply"
    result, _ = _run_fuse(plane_ws, out, "--views", "0")
    assert result.exit_code == 0, result.output
    assert read_ply(out)["points"].shape[0] == (HEIGHT - LOW_CONFIDENCE_ROWS) * expected_columns(1, False)


def test_cli_missing_pfm(plane_ws, tmp_path):
    missing = plane_ws / "depth_est" / "00000003.pfm"
    missing.unlink()
    out = tmp_path / "o" / "cloud.ply"
    out.parent.mkdir()
    _assert_clean_failure(*_run_fuse(plane_ws, out), out, str(missing), "missing")


def test_cli_truncated_pfm(plane_ws, tmp_path):
    truncated = plane_ws / "confidence" / "00000002.pfm"
    truncated.write_bytes(truncated.read_bytes()[:500])
    out = tmp_path / "o" / "cloud.ply"
    out.parent.mkdir()
    _assert_clean_failure(*_run_fuse(plane_ws, out), out, str(truncated), "truncated")


def test_cli_depth_and_confidence_sizes_differ(plane_ws, tmp_path):
    confidence = plane_ws / "confidence" / "00000001.pfm"
    write_pfm(confidence, np.ones((HEIGHT // 2, WIDTH // 2), np.float32))
    out = tmp_path / "o" / "cloud.ply"
    out.parent.mkdir()
    _assert_clean_failure(*_run_fuse(plane_ws, out), out, str(confidence), "32 x 24", "64 x 48")


def test_cli_cam_file_for_another_resolution(plane_ws, tmp_path):
    cam = plane_ws / "cams" / "00000004_cam.txt"
    intrinsic = _intrinsic()
    intrinsic[:2] *= 4  # intrinsics of a 4x larger image
    write_cam(cam, CamFile(extrinsic=np.eye(4, dtype=np.float32), intrinsic=intrinsic, depth_min=1, depth_interval=1))
    out = tmp_path / "o" / "cloud.ply"
    out.parent.mkdir()
    _assert_clean_failure(*_run_fuse(plane_ws, out), out, str(cam), "64 x 48")


def test_cli_empty_result_names_the_photometric_test(plane_ws, tmp_path):
    out = tmp_path / "o" / "cloud.ply"
    out.parent.mkdir()
    _assert_clean_failure(*_run_fuse(plane_ws, out, "--conf", "1.0"), out, "photometric", "lower --conf")


def test_cli_empty_result_names_the_geometric_test(plane_ws, tmp_path):
    out = tmp_path / "o" / "cloud.ply"
    out.parent.mkdir()
    result, lines = _run_fuse(plane_ws, out, "--method", "pcd", "--min-views", "6")
    _assert_clean_failure(result, lines, out, "geometric test", "lower --conf")


def test_cli_rejects_pcd_options_with_dynamic(plane_ws, tmp_path):
    out = tmp_path / "o" / "cloud.ply"
    out.parent.mkdir()
    _assert_clean_failure(*_run_fuse(plane_ws, out, "--min-views", "3"), out, "--min-views", "pcd")
