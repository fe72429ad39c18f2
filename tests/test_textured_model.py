"""The model a person takes away: mesh clean-up, the texture, the OBJ and GLB files (read back by
trimesh and by the Khronos glTF validator) and the report page in a real headless Chromium."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from cli_helpers import assert_one_line_error, noise_photos, run_cli
from etmvs_cli.evaluation.image_metrics import exposure_matched, masked_psnr, masked_ssim, ssim_map
from etmvs_cli.errors import InputError
from etmvs_cli.report import write_report
from etmvs_cli.surface.clean import CleanOptions, PointIndex, clean_mesh, far_area_share
from etmvs_cli.surface.export import read_glb_json, upright_rotation, viewer_orbit, write_glb, write_obj
from etmvs_cli.surface.render import render_textured, render_vertex_colours
from etmvs_cli.surface.texture import TextureOptions, exposure_gains, score_views, texture_mesh
from surface_scene import CENTRES, INTRINSIC, look_at, make_scene, pattern, photograph, sheet

JS_DIR = Path(__file__).resolve().parent / "js"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def need_js_tools(*, browser: bool = False) -> None:
    """Skip where Node.js or the checks' packages (``npm ci`` in tests/js) are missing, but fail
    in CI, whose .ci/run installs them."""
    missing = [name for name, ok in (("node", shutil.which("node")), ("tests/js/node_modules", (JS_DIR / "node_modules").is_dir()),
                                     ("chromium", CHROMIUM or not browser)) if not ok]
    if missing:
        message = f"{', '.join(missing)} not installed (.ci/run installs them)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("sheet"))


@pytest.fixture(scope="module")
def textured(scene):
    """Textured from the first four photos; the fifth is held back."""
    return texture_mesh(scene.vertices, scene.triangles, scene.views[:4], TextureOptions(size=1024))


# --- clean-up ---------------------------------------------------------------------------------


def test_clean_removes_the_surface_far_from_the_points_and_small_pieces():
    """A sphere whose points cover only its lower half (the upper half is what Poisson invents
    over the sky), plus a small separate blob near some points: the upper half and the blob go."""
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=80)
    blob = o3d.geometry.TriangleMesh.create_sphere(radius=0.05, resolution=6).translate((0.0, 0.0, -1.5))
    mesh = sphere + blob
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(200_000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    lower = directions[directions[:, 2] < 0]
    points = np.concatenate([lower, 0.05 * directions[:4000] + (0.0, 0.0, -1.5)])
    index = PointIndex(points)
    spacing = index.median_spacing()
    before = far_area_share(np.asarray(mesh.vertices), np.asarray(mesh.triangles), index, 4 * spacing)
    assert 0.45 < before < 0.52  # the upper half of the unit sphere (the blob's area is tiny)
    blob_faces, faces = len(blob.triangles), len(mesh.triangles)
    cleaned, report = clean_mesh(mesh, index, CleanOptions(far_spacings=4.0, min_piece_share=0.01))
    assert report.small_piece_faces == blob_faces
    assert abs(report.far_faces - len(sphere.triangles) / 2) < 0.06 * len(sphere.triangles)
    centres = np.asarray(cleaned.vertices)[np.asarray(cleaned.triangles)].mean(axis=1)
    assert centres[:, 2].max() < 0.1  # the bubble is gone, the supported half stays
    assert far_area_share(np.asarray(cleaned.vertices), np.asarray(cleaned.triangles), index, 4 * spacing) < 0.02
    kept, nothing = clean_mesh(sphere + blob, index, CleanOptions(far_spacings=0.0, min_piece_share=0.0))
    assert nothing.far_faces == nothing.small_piece_faces == 0 and len(kept.triangles) == faces


# --- texture ----------------------------------------------------------------------------------


def test_texture_reproduces_a_photo_it_never_saw(scene, textured):
    """Exact geometry: the texture rendered from the held-back camera matches that photo (the
    pattern's stripes are a few pixels wide, so a misplaced texel shows), far better than
    vertex colours can at this tessellation."""
    mesh, report = textured
    assert report.unseen_faces == 0 and report.views_used == 4
    held = scene.views[4]
    photo = held.load_rgb()
    image, covered = render_textured(mesh, held.intrinsic, held.extrinsic, held.height, held.width)
    vertex_image, _ = render_vertex_colours(scene.vertices, scene.triangles, np.clip(pattern(scene.vertices), 0, 255),
                                            held.intrinsic, held.extrinsic, held.height, held.width)
    assert covered.sum() > 30_000
    texture_psnr = masked_psnr(image, photo, covered)
    assert texture_psnr > 31.0  # each texel and each rendered pixel interpolates: no more on stripes this fine
    assert texture_psnr > masked_psnr(vertex_image, photo, covered) + 5.0
    assert masked_ssim(image, photo, covered) > 0.95
    one_view, _ = texture_mesh(scene.vertices, scene.triangles, scene.views[:4], TextureOptions(size=1024, blend_views=1))
    assert masked_psnr(render_textured(one_view, held.intrinsic, held.extrinsic, held.height, held.width)[0],
                       photo, covered) > texture_psnr  # one view is the sharper where the surface is exact


def test_exposure_matched_scores_a_rendering_at_the_held_back_photos_exposure(scene, textured, tmp_path):
    """The held-back camera's photo taken at 0.8 the exposure of the four the texture saw: as
    rendered, PSNR counts the exposure on every pixel; brought to the photo's exposure, the
    rendering scores as the same photo at the same exposure does."""
    mesh, _ = textured
    held = scene.views[4]
    darker = photograph(scene.vertices, scene.triangles, held.extrinsic, tmp_path / "darker.png", exposure=0.8).load_rgb()
    image, covered = render_textured(mesh, held.intrinsic, held.extrinsic, held.height, held.width)
    same_exposure = masked_psnr(image, held.load_rgb(), covered)
    assert masked_psnr(image, darker, covered) < same_exposure - 8.0
    assert masked_psnr(exposure_matched(image, darker, covered), darker, covered) > same_exposure - 1.5


def test_equal_and_score_weighted_blends(scene, textured):
    """Both blends reproduce the held-back photo on exact geometry; an unknown weighting is refused."""
    held = scene.views[4]
    by_score, _ = texture_mesh(scene.vertices, scene.triangles, scene.views[:4],
                               TextureOptions(size=1024, blend_weights="area"))
    equal = render_textured(textured[0], held.intrinsic, held.extrinsic, held.height, held.width)
    weighted = render_textured(by_score, held.intrinsic, held.extrinsic, held.height, held.width)
    covered = equal[1] & weighted[1]
    assert masked_psnr(weighted[0], held.load_rgb(), covered) > 31.0
    assert 0 < np.abs(equal[0][covered].astype(int) - weighted[0][covered]).mean() < 2.0
    with pytest.raises(InputError, match="blend weights must be one of equal, area"):
        TextureOptions(blend_weights="median").validate()


def test_texture_coordinates_and_vertices(scene, textured):
    mesh, _ = textured
    assert mesh.texture.shape == (1024, 1024, 3) and mesh.texture.dtype == np.uint8
    assert len(mesh.triangles) == len(scene.triangles)
    assert mesh.uvs.min() >= 0.0 and mesh.uvs.max() <= 1.0
    # every output vertex is an input vertex: split at patch borders, never moved
    inputs = {tuple(v) for v in np.round(scene.vertices, 9)}
    assert all(tuple(v) in inputs for v in np.round(mesh.vertices, 9))
    assert len(mesh.vertices) > len(scene.vertices)
    np.testing.assert_allclose(mesh.vertices[mesh.triangles], scene.vertices[scene.triangles], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-5)


def test_exposure_levelling_recovers_the_photos_gains(tmp_path):
    exposures = [1.0, 0.7, 1.25, 0.9, 1.1]
    scene = make_scene(tmp_path, exposures)
    candidates = score_views(scene.vertices, scene.triangles, scene.views, keep=4)
    gains = exposure_gains(candidates, len(scene.views))
    # levelled, every photo has the same brightness: gain x exposure the same for all of them
    levelled = gains * np.array(exposures)[:, None]
    assert np.ptp(levelled / levelled.mean(axis=0), axis=0).max() < 0.03


def test_faces_no_photo_sees_take_the_vertex_colours(tmp_path):
    """One zoomed-in photo sees only the middle of the sheet: the rest is coloured from the
    vertex colours, one flat cell a face."""
    vertices, triangles = sheet()
    zoomed = INTRINSIC.copy()
    zoomed[:2, :2] *= 3.0
    view = photograph(vertices, triangles, look_at(np.array(CENTRES[0])), tmp_path / "zoomed.png", intrinsic=zoomed)
    colours = np.tile(np.array([[10.0, 200.0, 30.0]]), (len(vertices), 1))
    mesh, report = texture_mesh(vertices, triangles, [view], TextureOptions(size=512), vertex_colours=colours)
    assert 0.3 * len(triangles) < report.unseen_faces < len(triangles)
    texel = np.floor(mesh.uvs[mesh.triangles].mean(axis=1) * 512).astype(int)
    sampled = mesh.texture[texel[:, 1], texel[:, 0]]
    assert (sampled == (10, 200, 30)).all(axis=1).sum() == report.unseen_faces


def test_image_metrics_against_scikit_image():
    skimage_metrics = pytest.importorskip("skimage.metrics")
    rng = np.random.default_rng(3)
    photo = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)
    noisy = np.clip(photo + rng.normal(0, 12, photo.shape), 0, 255).astype(np.uint8)
    theirs = skimage_metrics.structural_similarity(noisy, photo, channel_axis=2, gaussian_weights=True, sigma=1.5,
                                                   use_sample_covariance=False, data_range=255, full=True)[1]
    np.testing.assert_allclose(ssim_map(noisy, photo)[8:-8, 8:-8], theirs.mean(axis=2)[8:-8, 8:-8], atol=1e-6)
    everywhere = np.ones(photo.shape[:2], bool)
    assert masked_psnr(noisy, photo, everywhere) == pytest.approx(
        skimage_metrics.peak_signal_noise_ratio(photo, noisy, data_range=255), abs=1e-9)


# --- files ------------------------------------------------------------------------------------


def test_obj_loads_in_trimesh_with_its_texture(textured, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    mesh, _ = textured
    obj, mtl, png = write_obj(tmp_path, mesh)
    assert [p.name for p in (obj, mtl, png)] == ["model.obj", "model.mtl", "model.png"]
    loaded = trimesh.load(obj, process=False)
    assert len(loaded.faces) == len(mesh.triangles) and len(loaded.vertices) == len(mesh.vertices)
    assert loaded.visual.kind == "texture"
    assert loaded.visual.material.image.size == (1024, 1024)
    np.testing.assert_allclose(loaded.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_allclose(loaded.visual.uv[:, 0], mesh.uvs[:, 0], atol=1e-6)
    np.testing.assert_allclose(loaded.visual.uv[:, 1], 1.0 - mesh.uvs[:, 1], atol=1e-6)  # OBJ's v runs up


def test_glb_passes_the_khronos_validator(textured, tmp_path):
    need_js_tools()
    mesh, _ = textured
    path = write_glb(tmp_path / "model.glb", mesh, up=np.array([0.0, -1.0, 0.0]), extras={"faces": 7200})
    report = json.loads(subprocess.run(["node", str(JS_DIR / "validate_gltf.mjs"), str(path)], check=True,
                                       capture_output=True, text=True, timeout=120).stdout)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"]
    assert report["info"]["totalTriangleCount"] == len(mesh.triangles)
    assert report["info"]["totalVertexCount"] == len(mesh.vertices)
    document = read_glb_json(path)
    assert document["asset"]["extras"] == {"faces": 7200}
    assert document["images"][0]["mimeType"] == "image/jpeg"


def test_glb_loads_in_trimesh(textured, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    mesh, _ = textured
    path = write_glb(tmp_path / "model.glb", mesh)
    scene = trimesh.load(path)
    (geometry,) = scene.geometry.values()
    assert len(geometry.faces) == len(mesh.triangles)
    assert geometry.visual.material.baseColorTexture.size == (1024, 1024)


def test_upright_rotation_and_the_viewer_orbit():
    for up in ([0.0, -1.0, 0.0], [0.3, 0.2, -0.9], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]):
        up = np.array(up) / np.linalg.norm(up)
        np.testing.assert_allclose(Rotation.from_quat(upright_rotation(up)).apply(up), [0.0, 1.0, 0.0], atol=1e-9)
    # up already +Y: a camera on +Z is at azimuth 0, on the equator; one on +X at azimuth 90
    assert viewer_orbit(np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 5.0]), np.zeros(3)) == pytest.approx((0.0, 90.0))
    assert viewer_orbit(np.array([0.0, 1.0, 0.0]), np.array([2.0, 2.0, 0.0]), np.zeros(3)) == pytest.approx((90.0, 45.0))


# --- the report page --------------------------------------------------------------------------


@pytest.mark.slow
def test_report_page_draws_the_model_in_chromium(textured, tmp_path):
    """The page opens from the disk in a real headless Chromium, the viewer loads the embedded
    model and draws it (many pixels unlike the background), and the console stays clean."""
    need_js_tools(browser=True)
    mesh, _ = textured
    (tmp_path / "model").mkdir()
    write_glb(tmp_path / "model" / "model.glb", mesh, up=np.array([0.0, -1.0, 0.0]))
    summary = {"images": 5, "registered": 5, "views": 5, "points": 1234, "seconds": {"poses": 1.5, "model": 0.4},
               "stages": {"poses": {"status": "done"}, "model": {"status": "done"}},
               "outputs": {"model_glb": "model/model.glb"}}
    page = write_report(tmp_path, summary)
    text = page.read_text()
    assert not re.search(r'(src|href)="https?:', text)  # nothing to fetch: the page works offline
    result = subprocess.run(["node", str(JS_DIR / "check_page.mjs"), str(page), str(tmp_path / "shot.png"), CHROMIUM],
                            capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr
    outcome = json.loads(result.stdout.strip().splitlines()[-1])
    assert outcome["errors"] == []
    assert outcome["loaded"] is True
    assert outcome["drawn"]["share"] > 0.05  # the sheet fills a good part of the view
    assert (tmp_path / "shot.png").stat().st_size > 10_000


def test_report_without_a_model_still_opens(tmp_path):
    page = write_report(tmp_path, {"images": 3, "registered": 2, "stages": {"poses": {"status": "failed"}}})
    text = page.read_text()
    assert "No textured model" in text and "2 of 3" in text


# --- the command line -------------------------------------------------------------------------


@pytest.mark.parametrize(("option", "value", "fragment"), [
    ("--faces", "0", "--faces must be at least 4"),
    ("--texture-size", "1000", "--texture-size must be a power of two"),
    ("--texture-size", "32768", "from 256 to 16384"),
    ("--mesh-far", "-1", "--mesh-far"),
    ("--texture-views", "0", "--texture-views must be at least 1"),
    ("--mesh-min-piece", "1.5", "--mesh-min-piece"),
])
def test_bad_model_options_fail_before_any_work(tmp_path, option, value, fragment):
    result = run_cli("reconstruct", noise_photos(tmp_path / "photos", 3), "--workspace", tmp_path / "ws", option, value)
    assert_one_line_error(result, fragment)
    assert not (tmp_path / "ws" / "summary.json").exists()


def test_view_and_model_need_a_workspace_with_them(tmp_path):
    assert_one_line_error(run_cli("view", tmp_path / "empty", "--no-open"), "no report.html")
    folder = noise_photos(tmp_path / "photos", 3)
    result = run_cli("reconstruct", folder, "--workspace", tmp_path / "ws", "--from", "model")
    assert_one_line_error(result, "--from model needs the poses stage done first")
    write_report(tmp_path / "ws2", {"stages": {}})
    shown = run_cli("view", tmp_path / "ws2", "--no-open")
    assert shown.exit_code == 0 and str(tmp_path / "ws2" / "report.html") in shown.output
    assert "no textured model" in shown.output
