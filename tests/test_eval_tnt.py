"""``etmvs eval-tnt``: the Tanks and Temples metric on synthetic scenes (see tests/tnt_scene.py),
against values known by construction and, side by side, against the benchmark's toolbox."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from cli_helpers import assert_one_line_error, run_cli
from conftest import REPO_ROOT, SHARED
from etmvs_cli.errors import InputError
from etmvs_cli.evaluation.tnt import TNTEvalOptions, evaluate_tnt
from etmvs_cli.evaluation.tnt_data import read_crop_volume, write_crop_volume
from etmvs_cli.io.ply import read_ply, write_ply
from etmvs_cli.io.trajectory import read_log, read_mapping_reference, trajectory_from_extrinsics, write_log
from tnt_scene import (
    SCENE,
    TAU,
    apply,
    box_scene,
    lattice_scene,
    ring_poses,
    similarity,
    trajectory,
    write_reconstruction,
    write_scene_dir,
)

TOOLBOX = SHARED / "baseline" / "tanksandtemples_evaluation"
REFERENCE_TO_SCAN = similarity(0.7, [0.1, 0.2, -0.3], [1.0, 2.0, 3.0])
RECON_TO_SCAN = similarity(2.5, [-0.4, 0.1, 0.9], [-3.0, 0.5, 1.0])


@pytest.fixture(scope="module")
def lattice(tmp_path_factory):
    """The lattice scene's folder, its reconstruction in the scan's frame, and the scene itself."""
    root = tmp_path_factory.mktemp("lattice")
    scene = lattice_scene()
    poses = ring_poses(40, 1.0, 0.5, (0.09, 0.09, 0.0))
    scene_dir = write_scene_dir(root, scene.scan, scene.crop, REFERENCE_TO_SCAN, poses)
    write_ply(root / "in_scan_frame.ply", scene.reconstruction)
    return scene_dir, root / "in_scan_frame.ply", scene, poses


# --------------------------------------------------------------------------- files
def test_crop_volume_selects_what_open3d_selects(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(1)
    polygon = np.array([[0, 0], [1, 0], [1.3, 0.5], [1, 1], [0.5, 0.6], [0, 1]], dtype=float)
    # random points, and points on a 0.1 grid: on the vertices, edges and both axis bounds
    points = np.concatenate([rng.uniform(-0.5, 1.5, (50_000, 3)), rng.integers(-2, 14, (4000, 3)) / 10.0])
    for axis in "XYZ":
        others = [a for a in range(3) if a != "XYZ".index(axis)]
        corners = np.zeros((len(polygon), 3))
        corners[:, others] = polygon
        write_crop_volume(tmp_path / f"{axis}.json", axis, -0.2, 0.3, corners)
        volume = o3d.visualization.read_selection_polygon_volume(str(tmp_path / f"{axis}.json"))
        expected = np.asarray(volume.crop_point_cloud(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))).points)
        ours = points[read_crop_volume(tmp_path / f"{axis}.json").contains(points)]
        assert 1000 < len(ours) < len(points) // 2
        np.testing.assert_array_equal(ours, expected)


def test_trajectory_log_round_trip_and_layout(tmp_path):
    world_to_camera = np.linalg.inv(ring_poses(3, 1.0, 0.5))
    traj = trajectory_from_extrinsics(["b.jpg", "a.jpg", "d.jpg"], world_to_camera, ["a.jpg", "b.jpg", "c.jpg", "d.jpg"])
    write_log(tmp_path / "t.log", traj)
    lines = (tmp_path / "t.log").read_text().splitlines()
    assert len(lines) == 20 and lines[0] == "0 0 0" and lines[10] == "2 -1 0"
    assert lines[11] == "1.000000000000 0.000000000000 0.000000000000 0.000000000000"
    back = read_log(tmp_path / "t.log")
    np.testing.assert_array_equal(back.metadata[:, 1], [0, 1, -1, 3])
    np.testing.assert_allclose(back.poses[0], np.linalg.inv(world_to_camera[1]), atol=1e-12)  # a.jpg
    np.testing.assert_allclose(back.poses[1], np.linalg.inv(world_to_camera[0]), atol=1e-12)  # b.jpg
    np.testing.assert_array_equal(back.poses[2], np.identity(4))


@pytest.mark.parametrize("text, fragment", [
    ("0 0 0\n1 0 0 0\n0 1 0 0\n0 0 1 0\n", "5 lines per camera"),
    ("0 0 0\n1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n", "malformed record of camera 0"),
    ("0 0\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "expected 3 integers"),
])
def test_malformed_trajectory_names_the_file(tmp_path, text, fragment):
    (tmp_path / "bad.log").write_text(text)
    with pytest.raises(InputError, match=fragment) as caught:
        read_log(tmp_path / "bad.log")
    assert "bad.log" in str(caught.value)


def test_mapping_reference_is_zero_based(tmp_path):
    (tmp_path / "m.txt").write_text("3\n100\n1 1\n2 40\n3 100\n")
    np.testing.assert_array_equal(read_mapping_reference(tmp_path / "m.txt"), [0, 39, 99])
    (tmp_path / "m.txt").write_text("3\n100\n1 1\n2 140\n3 100\n")
    with pytest.raises(InputError, match="frames in 1..100"):
        read_mapping_reference(tmp_path / "m.txt")


# --------------------------------------------------------------------------- known by construction
def test_no_align_gives_the_counts_known_by_construction(lattice):
    scene_dir, cloud, scene, _ = lattice
    result = evaluate_tnt(cloud, scene_dir, options=TNTEvalOptions(align=False))
    assert 0.85 < scene.precision < 0.95 and 0.85 < scene.recall < 0.95  # the construction bites
    assert result.precision == pytest.approx(scene.precision, abs=1e-12)
    assert result.recall == pytest.approx(scene.recall, abs=1e-12)
    assert result.fscore == pytest.approx(scene.fscore, abs=1e-12)
    assert result.num_ground_truth == 120 * 120  # one point per voxel; the patch outside is cropped
    assert result.tau == TAU and result.registration == []
    # the curves: shares of points closer than each bin edge, reaching P and R at tau
    assert result.curve_distances[-1] == pytest.approx(5 * TAU - TAU / 100)
    at_tau = np.searchsorted(result.curve_distances, TAU) - 1
    assert result.precision_curve[at_tau] == pytest.approx(scene.precision, abs=1e-12)
    assert np.all(np.diff(result.recall_curve) >= 0)


def test_alignment_through_the_trajectory_recovers_the_frame(lattice, tmp_path):
    """A transformed copy (holes, noise, outliers beyond the ICP's reach, points outside the
    crop) with an exact trajectory: the frame is found and the counts are the constructed ones."""
    scene_dir, _, _, poses = lattice
    scene = lattice_scene(lifted=False, near_outliers=False)
    cloud, log = write_reconstruction(tmp_path, scene.reconstruction, RECON_TO_SCAN, poses)
    result = evaluate_tnt(cloud, scene_dir, log)
    assert result.precision == pytest.approx(scene.precision, abs=1e-12)
    assert result.recall == pytest.approx(scene.recall, abs=1e-12)
    lattice_points = apply(np.linalg.inv(RECON_TO_SCAN), scene.scan[: 120 * 120])
    error = np.abs(apply(result.transformation, lattice_points) - scene.scan[: 120 * 120]).max()
    assert error < 0.1 * TAU
    assert [p["threshold"] for p in result.registration] == pytest.approx([80 * TAU, 20 * TAU, 2 * TAU])

    # the same cameras inside a log of every video frame, sampled by the mapping file
    frames = np.sort(np.random.default_rng(3).choice(1700, size=len(poses), replace=False))
    full = np.tile(np.identity(4), (1700, 1, 1))
    full[frames] = read_log(log).poses
    write_log(tmp_path / "full.log", trajectory(full))
    mapping = scene_dir.parent / "mapped" / SCENE
    mapping.mkdir(parents=True)
    for item in scene_dir.iterdir():
        (mapping / item.name).symlink_to(item)
    (mapping / f"{SCENE}_mapping_reference.txt").unlink()
    lines = [str(len(frames)), "1700"] + [f"{k + 1} {f + 1}" for k, f in enumerate(frames)]
    (mapping / f"{SCENE}_mapping_reference.txt").write_text("\n".join(lines) + "\n")
    sampled = evaluate_tnt(cloud, mapping, tmp_path / "full.log")
    assert (sampled.precision, sampled.recall) == (result.precision, result.recall)


def test_refit_alignment_is_repeatable_with_noisy_and_missing_cameras(lattice, tmp_path):
    """Cameras jittered by 1 cm and three without a pose (identity, centre at the origin): the
    refitted start does not depend on the RANSAC's draw, and ICP lands near the constructed counts."""
    scene_dir, _, _, poses = lattice
    scene = lattice_scene(lifted=False, near_outliers=False)
    cloud, log = write_reconstruction(tmp_path, scene.reconstruction, RECON_TO_SCAN, poses, camera_noise=0.01)
    traj = read_log(log)
    traj.poses[[3, 17, 30]] = np.identity(4)
    write_log(log, traj)
    results = [evaluate_tnt(cloud, scene_dir, log, TNTEvalOptions(alignment="refit", seed=seed)) for seed in (0, 1, 2)]
    for result in results:
        np.testing.assert_allclose(result.transformation, results[0].transformation, atol=1e-12)
    # a flat scene leaves ICP some sliding from a noisy start: within half a percent
    assert results[0].precision == pytest.approx(scene.precision, abs=5e-3)
    assert results[0].recall == pytest.approx(scene.recall, abs=5e-3)


# --------------------------------------------------------------------------- the toolbox, side by side
def _run_toolbox(scene_dir: Path, cloud: Path, log: Path, out_dir: Path) -> dict:
    if not (TOOLBOX / "run.py").is_file():
        pytest.skip("../shared/baseline/tanksandtemples_evaluation is absent")
    pytest.importorskip("matplotlib", reason="the toolbox imports matplotlib")
    command = [sys.executable, str(REPO_ROOT / "benchmarks" / "tnt_toolbox_shim.py"), str(TOOLBOX),
               "--dataset-dir", str(scene_dir), "--traj-path", str(log), "--ply-path", str(cloud),
               "--out-dir", str(out_dir)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    assert done.returncode == 0, done.stderr[-3000:]
    line = [s for s in done.stdout.splitlines() if s.startswith("TOOLBOX_RESULT ")][-1]
    return json.loads(line.split(" ", 1)[1])


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["box", "lattice"])
def test_equal_to_the_toolbox(tmp_path, kind):
    """Perturbed, transformed reconstructions: our P/R/F are the toolbox's.

    The cameras are exact, so that every sample of the RANSAC gives the same start: with noisy
    cameras the toolbox's RANSAC (threads racing for open3d's random numbers) may draw other
    samples in each run, and its ICP passes, which stop after a few iterations, keep much of
    the difference.
    """
    if kind == "box":
        scan, recon, crop = box_scene()
        poses = ring_poses(60, 1.0, 0.5, (0.2, 0.2, 0.1))
    else:
        scene = lattice_scene()
        scan, recon, crop = scene.scan, scene.reconstruction, scene.crop
        poses = ring_poses(40, 1.0, 0.5, (0.09, 0.09, 0.0))
    scene_dir = write_scene_dir(tmp_path, scan, crop, REFERENCE_TO_SCAN, poses)
    cloud, log = write_reconstruction(tmp_path / "recon", recon, RECON_TO_SCAN, poses)
    theirs = _run_toolbox(scene_dir, cloud, log, tmp_path / "toolbox")
    ours = evaluate_tnt(cloud, scene_dir, log)
    for name in ("precision", "recall", "fscore"):
        assert getattr(ours, name) == pytest.approx(theirs[name], abs=1e-4), name
    assert 0.5 < ours.fscore < 0.99
    curves = np.loadtxt(tmp_path / "toolbox" / f"{SCENE}.precision.txt")
    np.testing.assert_allclose(ours.precision_curve, curves, atol=1e-4)


# --------------------------------------------------------------------------- the command
def test_command_writes_table_json_and_curves(lattice, tmp_path):
    scene_dir, cloud, scene, _ = lattice
    out = run_cli("eval-tnt", cloud, "--gt", scene_dir, "--no-align", "--json", tmp_path / "r.json",
                  "--plot", tmp_path / "pr.png", "--vis", tmp_path / "vis")
    assert out.exit_code == 0, out.output
    recall_cloud = read_ply(tmp_path / "vis" / f"{SCENE}.recall.ply")
    assert len(recall_cloud["points"]) == 120 * 120
    colours = read_ply(tmp_path / "vis" / f"{SCENE}.precision.ply")["colors"]
    white, black = (colours == 255).all(axis=1), (colours == [11, 0, 0]).all(axis=1)
    assert white.sum() > 5000  # the columns on the scan
    assert black.sum() == 200  # the outliers, 5 tau and 0.3 m above it
    assert f"{scene.fscore:.4f}" in out.output
    content = json.loads((tmp_path / "r.json").read_text())
    assert content["precision"] == pytest.approx(scene.precision) and content["scene"] == SCENE
    assert len(content["curves"]["recall"]) == len(content["curves"]["distance"]) == 499
    image = cv2.imread(str(tmp_path / "pr.png"))
    assert image is not None and image.shape[2] == 3
    assert (np.abs(image.astype(int) - [40, 40, 220]).sum(axis=2) < 60).sum() > 200  # the red curve


def _scene_copy(scene_dir: Path, root: Path) -> Path:
    copy = root / SCENE
    copy.mkdir(parents=True)
    for item in scene_dir.iterdir():
        (copy / item.name).write_bytes(item.read_bytes())
    return copy


@pytest.mark.parametrize("damage, fragments", [
    ("missing_crop", [f"{SCENE}.json", "not found"]),
    ("missing_scan", [f"{SCENE}.ply", "not found"]),
    ("bad_crop", [f"{SCENE}.json", "malformed crop volume"]),
    ("bad_alignment", [f"{SCENE}_trans.txt", "4 x 4"]),
    ("bad_reference_log", [f"{SCENE}_COLMAP_SfM.log", "5 lines per camera"]),
    ("few_cameras", ["recon.log", "39 cameras", "reference trajectory 40"]),
    ("outside_crop", ["no point of the reconstruction", "crop volume"]),
    ("unknown_scene", ["Sculpture", "--tau"]),
])
def test_one_line_errors(lattice, tmp_path, damage, fragments):
    scene_dir, _, scene, poses = lattice
    scene_dir = _scene_copy(scene_dir, tmp_path / "gt")
    recon, log = write_reconstruction(tmp_path / "recon", scene.reconstruction[:5000], RECON_TO_SCAN, poses)
    args = [recon, "--gt", scene_dir, "--plot", tmp_path / "pr.png"]
    if damage == "missing_crop":
        (scene_dir / f"{SCENE}.json").unlink()
    elif damage == "missing_scan":
        (scene_dir / f"{SCENE}.ply").unlink()
    elif damage == "bad_crop":
        (scene_dir / f"{SCENE}.json").write_text('{"orthogonal_axis": "Q", "axis_min": 0}')
    elif damage == "bad_alignment":
        (scene_dir / f"{SCENE}_trans.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    elif damage == "bad_reference_log":
        with open(scene_dir / f"{SCENE}_COLMAP_SfM.log", "a") as fh:
            fh.write("0 0 0\n")
    elif damage == "few_cameras":
        write_log(log, trajectory(read_log(log).poses[:-1]))
    elif damage == "outside_crop":
        write_ply(recon, scene.reconstruction[:5000] + [5.0, 0.0, 0.0])
        args.append("--no-align")
    elif damage == "unknown_scene":
        scene_dir = scene_dir.rename(scene_dir.parent / "Sculpture")
        args[2] = scene_dir
    assert_one_line_error(run_cli("eval-tnt", *args), *fragments)
    assert not (tmp_path / "pr.png").exists()


# --------------------------------------------------------------------------- the trajectory beside the cloud
def test_import_writes_the_trajectory_for_eval_tnt(dino_dir, tmp_path):
    """``etmvs import`` writes WS/cameras.log: one camera per image in name order, each the
    inverse of the imported world-to-camera pose (the views' cam files)."""
    from etmvs_cli.io.mvsnet import read_cam

    out = run_cli("import", dino_dir / "dinoSR_par.txt", "--workspace", tmp_path / "ws",
                  "--bbox", "-0.061897,-0.018874,-0.057845,0.010897,0.068227,0.015495")
    assert out.exit_code == 0, out.output
    traj = read_log(tmp_path / "ws" / "cameras.log")
    assert len(traj) == 16
    np.testing.assert_array_equal(traj.metadata[:, 1], np.arange(16))
    for view in (0, 7, 15):  # views are numbered in name order too
        cam = read_cam(tmp_path / "ws" / "scene" / "cams" / f"{view:08d}_cam.txt", np.float64)
        np.testing.assert_allclose(traj.poses[view] @ cam.extrinsic, np.identity(4), atol=1e-6)
    summary = json.loads((tmp_path / "ws" / "summary.json").read_text())
    assert summary["outputs"]["trajectory"] == "cameras.log"
