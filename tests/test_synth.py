"""Synthetic training data: exact ray-cast depth, determinism per seed, the written layouts."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from typer.testing import CliRunner

from etmvs_cli.cli import app
from etmvs_cli.io.mvsnet import read_cam, read_pair, read_pfm
from etmvs_cli.training.synth import SynthOptions, generate
from etmvs_cli.training.synth.generate import raw_depth_camera
from etmvs_cli.training.synth.render import Renderer
from etmvs_cli.training.synth.rigs import Camera, look_at, pinhole
from etmvs_cli.training.synth.scene import Surface, SynthScene
from etmvs_cli.training.synth.textures import TextureStyle, make_texture, pink_noise


def _surface(mesh: o3d.geometry.TriangleMesh, smooth: bool = False) -> Surface:
    mesh.compute_vertex_normals()
    rng = np.random.default_rng(0)
    return Surface(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.int32),
                   np.asarray(mesh.vertex_normals, np.float32) if smooth else None, make_texture(rng, 32),
                   np.hstack([np.eye(3) / 100.0, np.zeros((3, 1))]), 0.0, 1.0, True)


def _camera(eye, target, height=48, width=64, fov=50.0) -> Camera:
    return Camera(pinhole(height, width, fov), look_at(np.asarray(eye, float), np.asarray(target, float), 0.3),
                  height, width)


def _pixel_rays(camera: Camera) -> np.ndarray:
    """(H*W, 3) K^-1 (x, y, 1) in camera coordinates, integer pixel coordinates."""
    ys, xs = np.mgrid[0 : camera.height, 0 : camera.width]
    pixels = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=0).astype(np.float64)
    return (np.linalg.solve(camera.intrinsic, pixels)).T


def test_plane_depth_is_exact():
    ground = o3d.geometry.TriangleMesh()
    ground.vertices = o3d.utility.Vector3dVector([[-1e4, -1e4, 0], [1e4, -1e4, 0], [1e4, 1e4, 0], [-1e4, 1e4, 0]])
    ground.triangles = o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]])
    camera = _camera([150.0, -420.0, 380.0], [20.0, 10.0, 0.0])
    depth, surface = Renderer(SynthScene("object", [_surface(ground)])).depth(camera)
    # plane z = 0: X_world = R^T (z q - t) has zero height  =>  z = (R^T t)_z / (R^T q)_z
    rot, trans = camera.extrinsic[:3, :3], camera.extrinsic[:3, 3]
    q = _pixel_rays(camera)
    expected = (rot.T @ trans)[2] / (q @ rot)[:, 2]
    assert (surface >= 0).all()
    np.testing.assert_allclose(depth.ravel(), expected, rtol=2e-6)


def test_sphere_depth_matches_the_analytic_sphere_within_the_tessellation():
    radius, centre, resolution = 100.0, np.array([10.0, -20.0, 50.0]), 200
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius, resolution).translate(centre)
    camera = _camera([300.0, 250.0, 200.0], centre, 64, 64, 40.0)
    depth, surface = Renderer(SynthScene("object", [_surface(sphere, smooth=True)])).depth(camera)
    # |z q - c| = r in camera coordinates, nearest root
    c = camera.extrinsic[:3, :3] @ centre + camera.extrinsic[:3, 3]
    q = _pixel_rays(camera)
    qq, qc = np.sum(q * q, axis=1), q @ c
    disc = qc**2 - qq * (c @ c - radius**2)
    hit = disc > 0
    z = np.where(hit, (qc - np.sqrt(np.clip(disc, 0, None))) / qq, 0.0)
    # facing pixels: incidence below 60 degrees
    points = z[:, None] * q
    normal = (points - c) / radius
    cos_incidence = -np.sum(normal * q / np.sqrt(qq)[:, None], axis=1)
    facing = hit & (cos_incidence > 0.5)
    assert facing.sum() > 500
    sagitta = radius * (1 - np.cos(np.pi / resolution))  # an inscribed mesh lies at most this far inside
    gap = depth.ravel()[facing] - z[facing]
    assert (gap >= -1e-3).all()
    assert (gap <= sagitta / 0.5 + 1e-3).all()
    assert np.median(np.abs(gap)) < sagitta
    # misses are where the analytic ray misses (up to the silhouette pixels)
    assert np.mean((surface.ravel() >= 0) == hit) > 0.98


def test_pink_noise_has_a_one_over_f_spectrum():
    field = pink_noise(np.random.default_rng(3), 256, exponent=1.0)
    power = np.abs(np.fft.rfft2(field)) ** 2
    fy = np.fft.fftfreq(256)[:, None]
    fx = np.fft.rfftfreq(256)[None, :]
    radius = np.sqrt(fx**2 + fy**2)
    bins = np.geomspace(0.01, 0.4, 12)
    means = [power[(radius >= a) & (radius < b)].mean() for a, b in zip(bins[:-1], bins[1:])]
    slope = np.polyfit(np.log(np.sqrt(bins[:-1] * bins[1:])), np.log(means), 1)[0]
    assert -2.4 < slope < -1.6  # amplitude ~ 1/f  =>  power ~ 1/f^2


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != "synth.json"}


SMALL = dict(scenes=2, views=4, height=48, width=64, supersample=1)


def test_same_seed_same_bytes_other_seed_other_scenes(tmp_path):
    generate(tmp_path / "a", SynthOptions(seed=7, **SMALL))
    generate(tmp_path / "b", SynthOptions(seed=7, **SMALL))
    generate(tmp_path / "c", SynthOptions(seed=8, **SMALL))
    a, b, c = _digest(tmp_path / "a"), _digest(tmp_path / "b"), _digest(tmp_path / "c")
    assert a == b
    assert len(a) == 2 * (4 * 4 + 2) + 1  # 4 files per view, pair.txt and scene.json per scene, scenes.txt
    images = [k for k in a if k.endswith(".jpg")]
    assert all(a[k] != c[k] for k in images)


@pytest.mark.slow
def test_worker_processes_render_the_same_scenes(tmp_path):
    generate(tmp_path / "one", SynthOptions(seed=3, **SMALL))
    generate(tmp_path / "two", SynthOptions(seed=3, workers=2, **SMALL))
    assert _digest(tmp_path / "one") == _digest(tmp_path / "two")


def test_finished_scenes_are_kept_on_a_second_run(tmp_path):
    first = generate(tmp_path, SynthOptions(seed=4, **SMALL))
    stamp = (tmp_path / "scene_00000" / "images" / "00000000.jpg").stat().st_mtime_ns
    again = generate(tmp_path, SynthOptions(seed=4, **{**SMALL, "scenes": 3}))
    assert [s.skipped for s in again] == [True, True, False] and not any(s.skipped for s in first)
    assert (tmp_path / "scene_00000" / "images" / "00000000.jpg").stat().st_mtime_ns == stamp
    assert (tmp_path / "scenes.txt").read_text().split() == ["scene_00000", "scene_00001", "scene_00002"]


def test_mvsnet_layout_files_and_ranges(tmp_path):
    generate(tmp_path, SynthOptions(scenes=1, views=5, height=48, width=64, supersample=1, seed=1))
    scene = tmp_path / "scene_00000"
    assert (tmp_path / "scenes.txt").read_text().split() == ["scene_00000"]
    pairs = read_pair(scene / "pair.txt")
    assert [e.ref for e in pairs] == list(range(5))
    for entry in pairs:
        assert entry.ref not in entry.sources and entry.sources
        assert entry.scores == sorted(entry.scores, reverse=True)
        depth = read_pfm(scene / "depth_gt" / f"{entry.ref:08d}.pfm")
        mask = cv2.imread(str(scene / "masks" / f"{entry.ref:08d}.png"), cv2.IMREAD_GRAYSCALE) > 0
        image = cv2.imread(str(scene / "images" / f"{entry.ref:08d}.jpg"))
        assert depth.shape == mask.shape == image.shape[:2] == (48, 64)
        np.testing.assert_array_equal(mask, depth > 0)
        cam = read_cam(scene / "cams" / f"{entry.ref:08d}_cam.txt")
        far = cam.depth_min + 191 * 1.06 * cam.depth_interval
        assert cam.depth_min < depth[mask].min() and depth[mask].max() < far


def test_dtu_raw_depth_halves_and_crops_to_the_image_grid():
    camera = _camera([0.0, -500.0, 300.0], [0.0, 0.0, 0.0], 64, 128)
    raw = raw_depth_camera(camera)
    # DTU crops 44 of 512 rows and 80 of 640 columns on each side: 5.5 -> 6 rows, 16 columns here
    assert (raw.height, raw.width) == (2 * (64 + 2 * 6), 2 * (128 + 2 * 16))
    # raw pixel (2 (x + mx), 2 (y + my)) sees along the image ray of pixel (x, y)
    x, y = np.array([0, 17, 127]), np.array([0, 33, 63])
    image_rays = np.linalg.solve(camera.intrinsic, np.stack([x, y, np.ones(3)]))
    raw_rays = np.linalg.solve(raw.intrinsic, np.stack([2 * (x + 16), 2 * (y + 6), np.ones(3)]))
    np.testing.assert_allclose(raw_rays, image_rays, atol=1e-12)


def test_synth_command_writes_the_dtu_layout(tmp_path):
    result = CliRunner().invoke(app, ["synth", str(tmp_path), "--scenes", "1", "--views", "4", "--image-size",
                                      "64x64", "--layout", "dtu", "--supersample", "1"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "Cameras" / "pair.txt").is_file()
    assert len(list((tmp_path / "Cameras" / "train").glob("*_cam.txt"))) == 4
    assert len(list((tmp_path / "Rectified" / "scan1_train").glob("rect_*_r5000.png"))) == 4 * 7
    depth = read_pfm(tmp_path / "Depths_raw" / "scan1" / "depth_map_0000.pfm")
    assert depth.shape == (2 * (64 + 12), 2 * (64 + 16))


def test_synth_command_rejects_a_bad_layout(tmp_path):
    result = CliRunner().invoke(app, ["synth", str(tmp_path), "--layout", "colmap"])
    assert result.exit_code == 1
    assert "--layout" in result.output


@pytest.mark.parametrize("rig", ["dtu", "handheld", "ring"])
def test_rigs_look_at_the_scene(rig):
    from etmvs_cli.training.synth.rigs import make_rig

    centre = np.array([0.0, 0.0, 40.0])
    cameras = make_rig(np.random.default_rng(2), rig, centre, 150.0, 12, 96, 128)
    assert len(cameras) == 12
    for cam in cameras:
        point = cam.extrinsic[:3, :3] @ centre + cam.extrinsic[:3, 3]
        assert point[2] > 0  # in front
        u, v, _ = cam.intrinsic @ point / point[2]
        assert 0 <= u < 128 and 0 <= v < 96  # the centre is in the picture
        np.testing.assert_allclose(cam.extrinsic[:3, :3] @ cam.extrinsic[:3, :3].T, np.eye(3), atol=1e-12)


def test_half_float_depth_matches_the_pfm_within_its_precision(tmp_path):
    generate(tmp_path / "pfm", SynthOptions(seed=9, **{**SMALL, "scenes": 1}))
    generate(tmp_path / "half", SynthOptions(seed=9, depth_format="npy16", **{**SMALL, "scenes": 1}))
    exact = read_pfm(tmp_path / "pfm" / "scene_00000" / "depth_gt" / "00000001.pfm")
    half = np.load(tmp_path / "half" / "scene_00000" / "depth_gt" / "00000001.npy")
    assert half.dtype == np.float16
    np.testing.assert_allclose(half.astype(np.float32), exact, rtol=5e-4)
    from etmvs_cli.training.datasets import MVSNetLayout

    layout = MVSNetLayout(tmp_path / "half")
    spec = layout.specs()[1]
    loaded = layout.reference_depth(spec, layout.camera(spec, spec.ref))
    assert loaded.depth.dtype == np.float32 and (loaded.mask == (exact > 0)).all()


def test_turntable_scenes_have_no_table_and_a_dark_background():
    from etmvs_cli.training.synth.scene import build_scene

    turntable = build_scene(np.random.default_rng(5), "turntable", TextureStyle(32))
    on_table = build_scene(np.random.default_rng(5), "object", TextureStyle(32))
    assert all(s.foreground for s in turntable.surfaces)
    assert len(on_table.surfaces) == len(turntable.surfaces) + 1 and not on_table.surfaces[-1].foreground
    assert turntable.background.max() < 0.25 * 0.02 + 1e-12


def test_ring_rig_writes_long_lens_views_around_the_object(tmp_path):
    generate(tmp_path, SynthOptions(scenes=1, views=8, height=48, width=64, supersample=1, seed=5, rig="ring"))
    scene = tmp_path / "scene_00000"
    info = json.loads((scene / "scene.json").read_text())
    assert (info["kind"], info["rig"]) == ("turntable", "ring")
    cams = [read_cam(scene / "cams" / f"{v:08d}_cam.txt") for v in range(8)]
    fov = np.degrees(2 * np.arctan(32 / cams[0].intrinsic[0, 0]))
    assert 8.0 <= fov <= 20.0
    centres = np.stack([-c.extrinsic[:3, :3].T @ c.extrinsic[:3, 3] for c in cams])
    # the point nearest to every optical axis: the object the ring turns around
    projectors = [np.eye(3) - np.outer(c.extrinsic[2, :3], c.extrinsic[2, :3]) for c in cams]
    middle = np.linalg.solve(sum(projectors), sum(q @ c for q, c in zip(projectors, centres)))
    radii = np.linalg.norm(centres - middle, axis=1)
    np.testing.assert_allclose(radii, radii.mean(), rtol=0.05)
    rays = (centres - middle) / radii[:, None]
    steps = np.degrees(np.arccos(np.clip(np.sum(rays[1:] * rays[:-1], axis=1), -1, 1)))
    assert np.all((steps > 7.0) & (steps < 28.0))
    image = cv2.imread(str(scene / "images" / "00000000.jpg"), cv2.IMREAD_GRAYSCALE)
    mask = cv2.imread(str(scene / "masks" / "00000000.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert mask.any() and not mask.all()
    assert np.median(image[~mask]) < 40


def test_weak_texture_share_sets_how_many_surfaces_are_nearly_uniform():
    def contrast(weak_share: float) -> np.ndarray:
        return np.array([make_texture(np.random.default_rng(seed), 64, weak_share=weak_share).std(axis=(0, 1)).mean()
                         for seed in range(12)])

    weak, strong = contrast(1.0), contrast(0.0)
    assert np.all(weak < strong)


def test_synth_command_rejects_a_share_outside_zero_one(tmp_path):
    result = CliRunner().invoke(app, ["synth", str(tmp_path), "--weak-textures", "1.5"])
    assert result.exit_code == 1
    assert "--weak-textures" in result.output and not any(tmp_path.iterdir())
