"""``etmvs reconstruct``, ``etmvs sfm`` and ``etmvs import`` through the real command line."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import pytest

from cli_helpers import assert_one_line_error, noise_photos, run_cli
from etmvs_cli.io.mvsnet import read_pair, read_pfm
from etmvs_cli.io.ply import read_ply
from etmvs_cli.reconstruct import DepthStageOptions, PipelineOptions, Progress, run_pipeline

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "dino"
DINO_BOX = "-0.061897,-0.018874,-0.057845,0.010897,0.068227,0.015495"


def read_summary(workspace: Path) -> dict:
    return json.loads((workspace / "summary.json").read_text())


@pytest.fixture(scope="module")
def weights(fixtures_dir) -> Path:
    return fixtures_dir / "model_dino_trained" / "model.ckpt"


@pytest.mark.parametrize("command", ["sfm", "reconstruct"])
def test_empty_folder(tmp_path, command, weights):
    (tmp_path / "photos").mkdir()
    extra = ["--weights", weights] if command == "reconstruct" else []
    result = run_cli(command, tmp_path / "photos", "--workspace", tmp_path / "ws", *extra)
    assert_one_line_error(result, "photos", "the folder is empty", "point at the folder")
    assert not (tmp_path / "ws" / "summary.json").exists()


def test_folder_without_images(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "readme.txt").write_text("hello")
    (photos / "data.csv").write_text("1,2")
    result = run_cli("sfm", photos, "--workspace", tmp_path / "ws")
    assert_one_line_error(result, "none of its 2 file(s) is an image")


def test_too_few_images(tmp_path):
    photos = noise_photos(tmp_path / "photos", 2)
    (photos / "broken.png").write_bytes(b"\x89PNG not really")
    result = run_cli("sfm", photos, "--workspace", tmp_path / "ws")
    assert_one_line_error(result, "only 2 readable image(s)", "broken.png", "at least 3")


def test_missing_folder_and_bad_options(tmp_path):
    assert_one_line_error(run_cli("sfm", tmp_path / "nowhere", "--workspace", tmp_path / "ws"), "no such folder")
    photos = noise_photos(tmp_path / "photos", 3)
    assert_one_line_error(run_cli("sfm", photos, "--workspace", tmp_path / "ws", "--matcher", "magic"), "--matcher")
    assert_one_line_error(run_cli("sfm", photos, "--workspace", tmp_path / "ws", "--from", "depth"), "--from")
    assert_one_line_error(run_cli("sfm", photos, "--workspace", tmp_path / "ws", "--bbox", "1,2,3"), "--bbox")
    ws = ("--workspace", tmp_path / "ws")
    assert_one_line_error(run_cli("sfm", photos, *ws, "--intrinsics", "300,300,160"), "--intrinsics", "4 numbers fx,fy,cx,cy")
    assert_one_line_error(run_cli("sfm", photos, *ws, "--intrinsics", "300,300,160,120", "--camera-model", "PINHOLE"),
                          "--intrinsics", "drop --camera-model")
    assert not (tmp_path / "ws" / "summary.json").exists()


def test_intrinsics_that_do_not_fit_the_photos(tmp_path):
    photos = noise_photos(tmp_path / "photos", 3)
    result = run_cli("sfm", photos, "--workspace", tmp_path / "ws", "--intrinsics", "300,300,900,120")
    assert_one_line_error(result, "principal point (900, 120)", "320 x 240")
    assert not (tmp_path / "ws" / "sfm" / "database.db").exists()  # stopped before any SfM work


def test_missing_weights_fail_before_any_work(tmp_path):
    photos = noise_photos(tmp_path / "photos", 3)
    result = run_cli("reconstruct", photos, "--workspace", tmp_path / "ws", "--weights", tmp_path / "none.ckpt")
    assert_one_line_error(result, "none.ckpt")
    assert not (tmp_path / "ws" / "sfm").exists()


def test_bad_hypotheses_fail_before_any_work(tmp_path, weights):
    photos = noise_photos(tmp_path / "photos", 3)
    result = run_cli("reconstruct", photos, "--workspace", tmp_path / "ws", "--weights", weights, "--ndepths", "16,8,4")
    assert_one_line_error(result, "--ndepths")
    assert not (tmp_path / "ws" / "sfm").exists()


@pytest.mark.slow
def test_photos_that_do_not_overlap(tmp_path):
    photos = noise_photos(tmp_path / "photos", 4)
    workspace = tmp_path / "ws"
    result = run_cli("sfm", photos, "--workspace", workspace, "--threads", "1")
    assert_one_line_error(result, "registered 0 of 4", "overlap")
    summary = read_summary(workspace)
    assert summary["stages"]["poses"]["status"] == "failed"
    assert "registered 0 of 4" in summary["stages"]["poses"]["error"]
    assert not (workspace / "poses.npz").exists() and not (workspace / "scene").exists()
    # running again meets the same state, not a half-made workspace
    assert_one_line_error(run_cli("sfm", photos, "--workspace", workspace, "--threads", "1"), "registered 0 of 4")


def test_import_middlebury_through_the_cli(dino_dir, tmp_path):
    workspace = tmp_path / "ws"
    result = run_cli("import", dino_dir / "dinoSR_par.txt", "--workspace", workspace, "--bbox", DINO_BOX)
    assert result.exit_code == 0, result.output
    summary = read_summary(workspace)
    assert summary["images"] == 16 and summary["registered"] == 16 and summary["views"] == 16
    assert summary["stages"]["poses"]["settings"]["source"] == "import"
    assert len(read_pair(workspace / "scene" / "pair.txt")) == 16
    bad = tmp_path / "bad_par.txt"
    bad.write_text("1\nx.png 1 2 3\n")
    assert_one_line_error(run_cli("import", bad, "--workspace", tmp_path / "ws2"), "bad_par.txt", "line 2")


@pytest.fixture(scope="module")
def sfm_workspace(tmp_path_factory) -> Path:
    """``etmvs sfm`` on the example photos, single-threaded (reproducible poses)."""
    workspace = tmp_path_factory.mktemp("example") / "ws"
    result = run_cli("sfm", EXAMPLE, "--workspace", workspace, "--threads", "1", "--max-image-size", "640")
    assert result.exit_code == 0, result.output
    return workspace


@pytest.mark.slow
def test_sfm_on_the_example(sfm_workspace):
    summary = read_summary(sfm_workspace)
    names = sorted(p.name for p in EXAMPLE.glob("*.png"))
    assert summary["images"] == len(names) == summary["registered"] == summary["views"]
    assert summary["left_out"] == []
    assert summary["sparse_points"] > 300
    assert set(summary["seconds"]) == {"poses", "views"}
    # the plaster dino is weakly textured and its lens narrow: the low peak threshold, the relaxed
    # mapper thresholds and the pinhole camera are what register all eight photos
    details = summary["stages"]["poses"]["details"]
    assert details["peak_threshold"] == "weak texture" and details["camera_model"] == "SIMPLE_PINHOLE"
    assert 2500 < details["focal_lengths"][0] < 4000  # Middlebury's calibration: 3310 px
    # through an 11-degree lens the principal point trades off against the rotations: not freed
    refinement = details["principal_point_refinement"]
    assert not refinement["refined"] and refinement["principal_point_shift"] > 0.05
    views = json.loads((sfm_workspace / "scene" / "views.json").read_text())
    assert [v["name"] for v in views["views"]] == names
    assert [v["id"] for v in views["views"]] == list(range(len(names)))
    for view in views["views"]:
        assert 0 < view["depth_min"] < view["depth_max"]
        assert (sfm_workspace / "scene" / "images" / f"{view['id']:08d}.jpg").is_file()
        assert (sfm_workspace / "scene" / "cams" / f"{view['id']:08d}_cam.txt").is_file()
    pairs = read_pair(sfm_workspace / "scene" / "pair.txt")
    # neighbours on the ring are the best sources: view k's best source is k - 1 or k + 1
    for entry in pairs:
        assert entry.sources and abs(entry.sources[0] - entry.ref) == 1


@pytest.mark.slow
def test_sfm_resumes_and_redoes_from_a_stage(sfm_workspace, tmp_path):
    workspace = tmp_path / "ws"
    shutil.copytree(sfm_workspace, workspace)
    poses_time = (workspace / "poses.npz").stat().st_mtime_ns
    pair_time = (workspace / "scene" / "pair.txt").stat().st_mtime_ns
    again = run_cli("sfm", EXAMPLE, "--workspace", workspace)
    assert again.exit_code == 0, again.output
    assert "done earlier" in again.output
    assert (workspace / "poses.npz").stat().st_mtime_ns == poses_time
    assert (workspace / "scene" / "pair.txt").stat().st_mtime_ns == pair_time
    redo = run_cli("sfm", EXAMPLE, "--workspace", workspace, "--from", "views", "--num-sources", "3")
    assert redo.exit_code == 0, redo.output
    assert (workspace / "poses.npz").stat().st_mtime_ns == poses_time
    assert all(len(e.sources) <= 3 for e in read_pair(workspace / "scene" / "pair.txt"))
    # other photos into the same workspace: refused, nothing changed
    result = run_cli("sfm", tmp_path, "--workspace", workspace)
    assert_one_line_error(result, "made from the photos in")


class InterruptDepth(Progress):
    """Stands for a Ctrl-C after the first few depth maps."""

    def __init__(self, after: int):
        self.after = after

    def update(self, stage, done=None, total=None, note=""):
        if stage == "depth" and done == self.after:
            raise KeyboardInterrupt


@pytest.mark.slow
def test_reconstruct_the_example_end_to_end(sfm_workspace, weights, tmp_path):
    """Depth (interrupted, then resumed), fusion and mesh on top of the example's poses, then a
    run that finds everything done and one that redoes the fusion with another threshold."""
    workspace = tmp_path / "ws"
    shutil.copytree(sfm_workspace, workspace)
    options = PipelineOptions(depth=DepthStageOptions(weights=weights, device="cpu", num_views=3, max_width=192,
                                                      max_height=128))
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(workspace, EXAMPLE, options, progress=InterruptDepth(after=3))
    assert read_summary(workspace)["stages"]["depth"]["status"] == "running"
    first_maps = sorted((workspace / "depth" / "depth_est").glob("*.pfm"))
    assert len(first_maps) == 3
    first_times = [p.stat().st_mtime_ns for p in first_maps]

    args = ["reconstruct", EXAMPLE, "--workspace", workspace, "--weights", weights, "--max-width", "192",
            "--max-height", "128", "--num-views", "3", "--device", "cpu", "--texture-size", "512"]
    result = run_cli(*args)
    assert result.exit_code == 0, result.output
    assert [p.stat().st_mtime_ns for p in first_maps] == first_times  # resumed, not redone
    summary = read_summary(workspace)
    assert summary["registered"] == summary["images"] == 8
    assert summary["stages"]["depth"]["details"]["views_written"] == 5
    assert summary["weights"] == {"name": None, "fusion_conf": None, "fusion_rule": None,  # the authors' weights have no card
                                  "hypotheses": {"ndepths": [8, 8, 4, 4], "depth_ratios": [0.5, 0.5, 0.5, 0.5]}}
    assert set(summary["seconds"]) == {"poses", "views", "depth", "fusion", "mesh", "model"}
    cloud = read_ply(workspace / summary["outputs"]["cloud"])
    assert summary["points"] == len(cloud["points"]) > 100
    assert (workspace / summary["outputs"]["mesh"]).is_file() and summary["mesh"]["faces"] > 0
    assert (workspace / "contact_sheet.png").is_file()
    preview = cv2.imread(str(workspace / summary["outputs"]["cloud_preview"]))
    first_depth = read_pfm(sorted((workspace / "depth" / "depth_est").glob("*.pfm"))[0])
    assert preview.shape[:2] == first_depth.shape and preview.any()
    mesh_preview = cv2.imread(str(workspace / summary["outputs"]["mesh_preview"]))
    assert mesh_preview.shape[:2] == first_depth.shape and mesh_preview.any()
    assert len(list((workspace / "depth" / "depth_est").glob("*.pfm"))) == 8
    cloud_time = (workspace / "fused.ply").stat().st_mtime_ns

    assert summary["model"]["faces"] == summary["mesh"]["faces"]  # below the default face budget
    assert summary["mesh"]["clean"]["faces_after"] == summary["mesh"]["faces"]
    for key in ("model_glb", "model_obj", "model_texture", "report"):
        assert (workspace / summary["outputs"][key]).is_file(), key

    again = run_cli(*args)
    assert again.exit_code == 0 and again.output.count("done earlier") == 6, again.output
    assert (workspace / "fused.ply").stat().st_mtime_ns == cloud_time

    redo = run_cli(*args, "--from", "fusion", "--conf", "0.3")
    assert redo.exit_code == 0, redo.output
    assert [p.stat().st_mtime_ns for p in first_maps] == first_times
    assert (workspace / "fused.ply").stat().st_mtime_ns != cloud_time
    assert read_summary(workspace)["points"] > summary["points"]

    noted = run_cli(*args, "--ndepths", "16,8,4,4")  # other hypotheses: noted, applied with --from depth
    assert noted.exit_code == 0 and "ndepths" in noted.output, noted.output
    assert [p.stat().st_mtime_ns for p in first_maps] == first_times
    applied = run_cli(*args, "--ndepths", "16,8,4,4", "--from", "depth")
    assert applied.exit_code == 0, applied.output
    assert [p.stat().st_mtime_ns for p in first_maps] != first_times
    assert read_summary(workspace)["weights"]["hypotheses"]["ndepths"] == [16, 8, 4, 4]
