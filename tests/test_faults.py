"""Faults and awkward inputs through the real command line: bad numbers in files, operating-system
faults (a full disk, a read-only or forbidden folder, a file where a folder belongs), two runs on
one output, and photos of mixed sizes and formats in folders with awkward names."""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import shutil
import signal
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cli_helpers import assert_one_line_error, run_cli
from fault_helpers import TINY, check_left_behind, etmvs_command, process_env, small_scene
from etmvs_cli.io.lock import LOCK_NAME, folder_lock
from etmvs_cli.io.mvsnet import read_cam, read_pfm, write_pfm
from etmvs_cli.scene import Scene, read_image_rgb


@pytest.fixture(scope="module")
def checkpoint(fixtures_dir) -> Path:
    return fixtures_dir / "model_dino_trained" / "model.ckpt"


@pytest.fixture(scope="module")
def tiny_scene(fixtures_dir, tmp_path_factory) -> Path:
    return small_scene(fixtures_dir, tmp_path_factory.mktemp("tiny") / "scene")


@pytest.fixture
def scene(tiny_scene, tmp_path) -> Path:
    """A writable copy of the tiny scene, for a test to break."""
    return Path(shutil.copytree(tiny_scene, tmp_path / "scene"))


@pytest.fixture(scope="module")
def tiny_depth(tiny_scene, checkpoint, tmp_path_factory) -> Path:
    """``etmvs depth`` of the tiny scene (4 views, 128 x 64)."""
    out = tmp_path_factory.mktemp("tiny_depth") / "out"
    result = run_cli("depth", tiny_scene, "--out", out, "--weights", checkpoint, *TINY)
    assert result.exit_code == 0, result.output
    return out


def _edit_cam_line(path: Path, line: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[line] = text
    path.write_text("\n".join(lines) + "\n")


@contextlib.contextmanager
def mounted_tmpfs(path: Path, options: str):
    """A tmpfs mounted at ``path`` for the block; skips the test where mounting is not allowed."""
    path.mkdir(parents=True, exist_ok=True)
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({mount.stderr.strip() or 'mount failed'}; needs root)")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


# --- numbers in files ---------------------------------------------------------------------------


@pytest.mark.parametrize("line, text, fragment", [
    (1, "nan 0.9696526328 0.1976061715 -0.0104155087", "extrinsic[0][0] = nan"),
    (7, "3310.4 0 inf", "intrinsic[0][2] = inf"),
    (1, "1 0 0 0", "not a rotation"),
    (7, "-827.6 0 79.2", "fx = -827.6"),
    (11, "0 0.00094214 192 0.752085", "depth_min is 0"),
    (11, "-0.5 0.00094214 192 0.752085", "depth_min is -0.5"),
    (11, "0.571195 -0.001", "interval is -0.001"),
    (11, "0.8 0.00094214 192 0.5", "depth_max 0.5 is not above depth_min 0.8"),
])
def test_bad_camera_numbers_stop_before_any_depth_map(scene, tmp_path, checkpoint, line, text, fragment):
    cam = scene / "cams" / "00000002_cam.txt"
    _edit_cam_line(cam, line, text)
    result = run_cli("depth", scene, "--out", tmp_path / "out", "--weights", checkpoint, *TINY)
    assert_one_line_error(result, "00000002_cam.txt", fragment)
    assert not list((tmp_path / "out").rglob("*.pfm"))


def test_questionable_cameras_are_warned_about(scene, caplog):
    _edit_cam_line(scene / "cams" / "00000001_cam.txt", 11, "0.001 0.01 192 1.921")
    far = read_cam(scene / "cams" / "00000003_cam.txt", dtype=np.float64)
    far.extrinsic[:3, 3] += far.extrinsic[:3, :3] @ np.array([0.0, 0.0, -80.0])  # 80 units behind
    from etmvs_cli.io.mvsnet import write_cam

    write_cam(scene / "cams" / "00000003_cam.txt", far)
    with caplog.at_level(logging.WARNING, logger="etmvs_cli"):
        Scene(scene)
    messages = [r.getMessage() for r in caplog.records]
    assert any("00000001_cam.txt" in m and "spans 1921x" in m for m in messages), messages
    assert any("view 3" in m and "farther from the others" in m for m in messages), messages
    assert not any("view 0" in m or "view 1 " in m for m in messages if "farther" in m)


@pytest.mark.parametrize("text, fragment", [
    ("3\n0\n1 1 2.0\n1\n1 0 2.0\n", "announces 3 views"),
    ("2\n0\n1 1 nan\n1\n1 0 2.0\n", "score nan"),
    ("2\n0\n2 1 2.0\n1\n1 0 2.0\n", "announces 2 sources but lists 1"),
    ("1\n0\n1 1 2.0\n1\n1 0 2.0\n", "more lines follow"),
    ("2\n0\n1 1 2.0\n0\n1 1 2.0\n", "view 0 is listed twice"),
])
def test_bad_pair_files_name_the_fault(scene, tmp_path, checkpoint, text, fragment):
    (scene / "pair.txt").write_text(text)
    result = run_cli("depth", scene, "--out", tmp_path / "out", "--weights", checkpoint, *TINY)
    assert_one_line_error(result, "pair.txt", fragment)


def test_a_checkpoint_with_nan_is_refused(scene, tmp_path, checkpoint):
    content = torch.load(checkpoint, weights_only=True)
    name = next(n for n, v in content["model"].items() if v.is_floating_point())
    content["model"][name] = content["model"][name].clone()
    content["model"][name].view(-1)[0] = float("nan")
    broken = tmp_path / "diverged.ckpt"
    torch.save(content, broken)
    result = run_cli("depth", scene, "--out", tmp_path / "out", "--weights", broken, *TINY)
    assert_one_line_error(result, "diverged.ckpt", name, "non-finite")


@pytest.mark.slow
def test_maps_with_nan_are_refused_by_fusion(tiny_depth, tmp_path):
    workspace = Path(shutil.copytree(tiny_depth, tmp_path / "ws"))
    confidence_path = workspace / "confidence" / "00000001.pfm"
    confidence = read_pfm(confidence_path)
    confidence[10, 20] = np.nan
    write_pfm(confidence_path, confidence)
    result = run_cli("fuse", workspace, "--out", tmp_path / "cloud.ply", "--device", "cpu")
    assert_one_line_error(result, "confidence/00000001.pfm", "not finite at 1 pixel", "row 10, column 20")
    depth_path = workspace / "depth_est" / "00000002.pfm"
    write_pfm(depth_path, np.full_like(read_pfm(depth_path), np.inf))
    write_pfm(confidence_path, read_pfm(tiny_depth / "confidence" / "00000001.pfm"))
    result = run_cli("fuse", workspace, "--out", tmp_path / "cloud.ply", "--device", "cpu")
    assert_one_line_error(result, "depth_est/00000002.pfm", "no finite value")
    assert not (tmp_path / "cloud.ply").exists()


# --- the operating system -----------------------------------------------------------------------


@pytest.mark.slow
def test_an_output_path_that_is_a_file(scene, tmp_path, checkpoint, tiny_depth):
    blocker = tmp_path / "taken"
    blocker.write_text("not a folder")
    result = run_cli("depth", scene, "--out", blocker, "--weights", checkpoint, *TINY)
    assert_one_line_error(result, "taken", "a file has this name where a folder is needed")
    result = run_cli("depth", scene, "--out", blocker / "out", "--weights", checkpoint, *TINY)
    assert_one_line_error(result, "taken", "a file stands where a folder is needed")
    (tmp_path / "cloud.ply").mkdir()
    result = run_cli("fuse", tiny_depth, "--out", tmp_path / "cloud.ply", "--device", "cpu")
    assert_one_line_error(result, "cloud.ply", "folder where a file is needed")
    result = run_cli("reconstruct", tmp_path, "--workspace", blocker)
    assert_one_line_error(result, "taken", "must be a folder")
    assert blocker.read_text() == "not a folder"


def test_a_read_only_folder(scene, tmp_path, checkpoint):
    with mounted_tmpfs(tmp_path / "ro", "size=1m,ro") as folder:
        result = run_cli("depth", scene, "--out", folder / "out", "--weights", checkpoint, *TINY)
        assert_one_line_error(result, "ro/out", "read-only")


def test_a_folder_root_may_not_write(scene, tmp_path, checkpoint):
    # root ignores permission bits, but not the kernel's own refusal to create files under /sys
    target = Path("/sys/kernel/etmvs_out")
    probe = subprocess.run(["mkdir", str(target)], capture_output=True, text=True)
    if probe.returncode == 0 or not Path("/sys/kernel").is_dir():
        shutil.rmtree(target, ignore_errors=True)
        pytest.skip("no folder refuses writing here (/sys/kernel accepted a new folder)")
    result = run_cli("depth", scene, "--out", target, "--weights", checkpoint, *TINY)
    line = assert_one_line_error(result, "/sys/kernel/etmvs_out")
    assert "operation not permitted" in line or "permission denied" in line, line


@pytest.mark.slow
def test_a_full_disk(scene, tmp_path, checkpoint, tiny_depth):
    with mounted_tmpfs(tmp_path / "small_disk", "size=120k") as disk:
        result = run_cli("depth", scene, "--out", disk / "out", "--weights", checkpoint, *TINY)
        line = assert_one_line_error(result, "no space left on the device", "free some space")
        assert "small_disk/out/" in line
        assert not check_left_behind(disk)  # finished views are whole, the failed write left nothing
        assert (disk / "out" / "depth_est" / "00000000.pfm").is_file()
        for path in disk.rglob("*"):
            if path.is_file() and path.name != "pair.txt" and path.name != LOCK_NAME:
                path.unlink()
        free = shutil.disk_usage(disk).free
        (disk / "filler.txt").write_bytes(b"\0" * (free - 4096))  # the cloud of 8 kB no longer fits
        result = run_cli("fuse", tiny_depth, "--out", disk / "cloud.ply", "--device", "cpu", "--normals", "depth")
        assert_one_line_error(result, "cloud.ply", "no space left")
        assert not (disk / "cloud.ply").exists() and not check_left_behind(disk)
        from etmvs_cli.model import load_checkpoint, save_checkpoint

        with pytest.raises(OSError) as caught:
            save_checkpoint(disk / "weights.ckpt", load_checkpoint(checkpoint))
        assert caught.value.errno == errno.ENOSPC and caught.value.filename == str(disk / "weights.ckpt")
        assert not (disk / "weights.ckpt").exists() and not check_left_behind(disk)


@pytest.mark.slow
def test_an_input_that_vanishes_mid_run(scene, tmp_path, checkpoint):
    from etmvs_cli.depth import DepthOptions, run_depth
    from etmvs_cli.errors import InputError

    def remove_next_image(view: int, skipped: bool) -> None:
        (scene / "images" / f"{view + 1:08d}.jpg").unlink(missing_ok=True)

    options = DepthOptions(weights=checkpoint, num_views=3, max_width=128, max_height=128, device="cpu")
    with pytest.raises(InputError, match="00000001.jpg"):
        run_depth(scene, tmp_path / "out", options, on_view=remove_next_image)
    assert check_left_behind(tmp_path / "out") == []


# --- two runs on one output -------------------------------------------------------------------


def test_a_second_run_on_a_locked_folder_stops_with_a_message(scene, tmp_path, checkpoint):
    out = tmp_path / "out"
    with folder_lock(out, "etmvs depth (a test)"):
        result = run_cli("depth", scene, "--out", out, "--weights", checkpoint, *TINY)
        assert_one_line_error(result, "another run is writing into this folder", "etmvs depth (a test)", "pid")
    assert not (out / LOCK_NAME).exists()
    assert not list(out.rglob("*.pfm"))


@pytest.mark.slow
def test_two_depth_processes_on_one_folder(scene, tmp_path, checkpoint):
    """The second of two runs on one folder stops at once with the message, while the first (held
    still with SIGSTOP meanwhile) goes on to write every map."""
    out = tmp_path / "out"
    args = ["depth", scene, "--out", out, "--weights", checkpoint, *TINY]
    first = subprocess.Popen(etmvs_command(*args), env=process_env(), text=True, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while not (out / LOCK_NAME).exists() or not (out / LOCK_NAME).read_text():
            assert first.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        first.send_signal(signal.SIGSTOP)
        second = subprocess.run(etmvs_command(*args), env=process_env(), text=True, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, timeout=120)
        first.send_signal(signal.SIGCONT)
        first_output, _ = first.communicate(timeout=300)
    finally:
        first.kill()
    assert second.returncode == 1 and "Traceback" not in second.stdout
    assert f"another run is writing into this folder: 'etmvs depth' (pid {first.pid}" in second.stdout
    assert first.returncode == 0, first_output
    assert len(list((out / "depth_est").glob("*.pfm"))) == 4
    assert check_left_behind(out) == []


# --- awkward photos and paths -------------------------------------------------------------------


@pytest.mark.slow
def test_mixed_photos_in_a_folder_with_spaces_and_accents(tiny_scene, tmp_path, checkpoint):
    """16-bit, RGBA and grey PNGs and a photo of another size in one scene, under a name with
    spaces and non-ASCII letters: depth and fusion run; the 16-bit and RGBA photos decode to the
    same pixels as their 8-bit RGB originals."""
    root = Path(shutil.copytree(tiny_scene, tmp_path / "scène d'essai ü" / "dino 4"))
    images = root / "images"
    originals = {v: cv2.imread(str(images / f"{v:08d}.jpg")) for v in range(4)}
    for v in range(4):
        (images / f"{v:08d}.jpg").unlink()
    cv2.imwrite(str(images / "00000000.png"), originals[0].astype(np.uint16) * 257)
    cv2.imwrite(str(images / "00000001.png"), cv2.cvtColor(originals[1], cv2.COLOR_BGR2BGRA))
    cv2.imwrite(str(images / "00000002.png"), cv2.cvtColor(originals[2], cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(images / "00000003.png"), cv2.resize(originals[3], (320, 240), interpolation=cv2.INTER_LINEAR))
    cam = read_cam(root / "cams" / "00000003_cam.txt", dtype=np.float64)
    cam.intrinsic[:2] *= 2
    from etmvs_cli.io.mvsnet import write_cam

    write_cam(root / "cams" / "00000003_cam.txt", cam)
    for v in (0, 1):
        decoded = read_image_rgb(images / f"{v:08d}.png")
        np.testing.assert_array_equal(decoded, originals[v][:, :, ::-1].astype(np.float32) / np.float32(255))
    assert read_image_rgb(images / "00000002.png").shape == (120, 160, 3)

    out = tmp_path / "sortie à côté"
    result = run_cli("depth", root, "--out", out, "--weights", checkpoint, *TINY)
    assert result.exit_code == 0, result.output
    for v in range(4):
        depth = read_pfm(out / "depth_est" / f"{v:08d}.pfm")
        assert depth.shape == (64, 128) and np.isfinite(depth).all() and (depth > 0).all()
    result = run_cli("fuse", out, "--out", out / "nuage é.ply", "--device", "cpu", "--conf", "0.3")
    assert result.exit_code == 0, result.output
    assert check_left_behind(out) == []
    assert json.loads((out / "nuage é.stats.json").read_text())["num_points"] > 0


# --- diagnostics --------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_wrong_depth_range_is_reported_as_a_flat_volume(scene, tmp_path, checkpoint):
    """View 0's range moved far behind the object: its volume is flat, the others are not."""
    _edit_cam_line(scene / "cams" / "00000000_cam.txt", 11, "2.0 0.01")
    out = tmp_path / "out"
    result = run_cli("depth", scene, "--out", out, "--weights", checkpoint, *TINY, "--views", "0,1")
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.output.splitlines() if line.startswith("warning:")]
    assert any("view 0: the probability volume is nearly flat" in w for w in warnings), result.output
    assert not any("view 1:" in w for w in warnings), result.output
    assert any("1 view(s) with a nearly flat probability volume: 0 (" in w for w in warnings), result.output
    diagnosis = json.loads((out / "diagnostics" / "00000000.json").read_text())
    assert diagnosis["flat"] > 0.5 > json.loads((out / "diagnostics" / "00000001.json").read_text())["flat"]


@pytest.mark.slow
def test_fusion_explains_views_that_keep_little(tiny_depth, tmp_path):
    result = run_cli("fuse", tiny_depth, "--out", tmp_path / "cloud.ply", "--device", "cpu")
    assert result.exit_code == 0, result.output
    notes = [line for line in result.output.splitlines() if line.startswith("note: fusion: view")]
    stats = json.loads((tmp_path / "cloud.stats.json").read_text())["views"]
    low = [v["view"] for v in stats if v["final"] < 0.03]
    assert low, stats  # the tiny views of the small fixture model keep little
    assert [int(n.split()[3]) for n in notes] == low
    assert all("photometric test (confidence > 0.55" in n and "geometric test (dynamic" in n for n in notes)


def _posed_points_model(tiny_scene: Path, with_stray_point: bool):
    """The tiny scene's cameras with 300 points on the object (0.55-0.7 in front of the cameras) and,
    optionally, a stray point close to camera 0, seen 12 times."""
    from etmvs_cli.poses.model import SparseModel

    cams = [read_cam(tiny_scene / "cams" / f"{v:08d}_cam.txt", dtype=np.float64) for v in range(4)]
    rng = np.random.default_rng(3)
    centre = np.linalg.inv(cams[0].extrinsic)[:3, :4] @ np.array([0.0, 0.0, 0.62, 1.0])
    points = centre + rng.uniform(-0.03, 0.03, size=(300, 3))
    if with_stray_point:
        stray = np.linalg.inv(cams[0].extrinsic)[:3, :4] @ np.array([0, 0, 0.05, 1.0])
        points = np.vstack([points, np.tile(stray, (12, 1))])  # 4 % of the points: below the 1st percentile
    return SparseModel(names=[f"{v:08d}.jpg" for v in range(4)], image_dir=tiny_scene / "images",
                       intrinsics=[c.intrinsic for c in cams], extrinsics=[c.extrinsic for c in cams],
                       sizes=[(160, 120)] * 4, points=points, observations=[np.arange(len(points))] * 4)


def test_depth_range_notes_say_how_ranges_were_chosen(tiny_scene, tmp_path):
    from etmvs_cli.diagnostics import depth_range_notes
    from etmvs_cli.poses.scene_writer import SceneOptions, write_scene

    model = _posed_points_model(tiny_scene, with_stray_point=False)
    options = SceneOptions(depth_range=(0.3, 0.5))
    notes = depth_range_notes(model, options, write_scene(model, tmp_path / "given", options))
    assert len(notes) == 4 and all("given by --depth-range" in n and "100% of the sparse points" in n for n in notes)
    options = SceneOptions()
    assert depth_range_notes(model, options, write_scene(model, tmp_path / "points", options)) == []
    model = _posed_points_model(tiny_scene, with_stray_point=True)
    notes = depth_range_notes(model, options, write_scene(model, tmp_path / "stray", options))
    assert len(notes) == 1 and "clamped at half the nearest point's depth for" in notes[0], notes
    assert "from the sparse points each view sees" in notes[0]


def test_a_second_reconstruct_on_a_locked_workspace_stops(tmp_path):
    workspace = tmp_path / "ws"
    with folder_lock(workspace, "etmvs reconstruct (a test)"):
        result = run_cli("reconstruct", tmp_path, "--workspace", workspace)
        assert_one_line_error(result, "ws", "another run is writing into this folder", "etmvs reconstruct (a test)")
        result = run_cli("import", tmp_path, "--workspace", workspace)
        assert_one_line_error(result, "another run is writing into this folder")
    assert not (workspace / "summary.json").exists()


@pytest.mark.slow
def test_fusion_clears_the_temporaries_of_its_outputs_only(tiny_depth, tmp_path):
    """What a killed writer of these outputs left (a view worker dies between writing a mask's
    temporary and renaming it) goes; another file's temporary in the same folder stays."""
    cloud, masks = tmp_path / "cloud.ply", tmp_path / "cloud_masks"
    masks.mkdir()
    stale = [masks / ".00000001_geo.k3j9x0q2.tmp.png", tmp_path / ".cloud.a8d2m4z1.tmp.ply",
             tmp_path / ".cloud.stats.q0w9e8r7.tmp.json"]
    others = [tmp_path / ".cloud2.a8d2m4z1.tmp.ply", tmp_path / ".other.b7c6v5n4.tmp.ply"]
    for path in stale + others:
        path.write_bytes(b"half")
    result = run_cli("fuse", tiny_depth, "--out", cloud, "--save-masks", "--device", "cpu", "--conf", "0.3")
    assert result.exit_code == 0, result.output
    assert [p for p in stale if p.exists()] == []
    assert all(p.exists() for p in others)
    assert check_left_behind(tmp_path) == sorted(others)
