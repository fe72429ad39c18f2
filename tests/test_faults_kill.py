"""SIGKILL anywhere: ``etmvs depth``, ``fuse``, ``reconstruct`` and ``train`` killed in the middle of
a file write and at a random moment, then run again. Every file left behind after each kill is
readable (the hidden temporaries of atomic writes aside), and the final outputs are the very bytes
(the same tensors for checkpoints) of an uninterrupted run.

Each command runs as a real process with one thread, on a 3-view scene of 128 x 64 pixels; a kill
"in the middle of a write" cuts the file being written to half its size before the SIGKILL, as a
kill during ``write`` leaves it.
"""

from __future__ import annotations

import random
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from etmvs_cli.io.ply import read_ply
from fault_helpers import TINY, check_left_behind, etmvs_command, process_env, run_etmvs, small_scene

pytestmark = pytest.mark.slow
SEED = 13


@pytest.fixture(scope="module")
def checkpoint(fixtures_dir) -> Path:
    return fixtures_dir / "model_dino_trained" / "model.ckpt"


@pytest.fixture(scope="module")
def scene(fixtures_dir, tmp_path_factory) -> Path:
    return small_scene(fixtures_dir, tmp_path_factory.mktemp("kill") / "scene", views=3)


def _timed(*args) -> float:
    started = time.monotonic()
    result = run_etmvs(*args)
    assert result.returncode == 0, result.stdout
    return time.monotonic() - started


def _kill_at_random(args, seconds: float, rng: random.Random) -> None:
    """Start ``etmvs ARGS`` and SIGKILL it at a random moment of the first ``seconds``."""
    process = subprocess.Popen(etmvs_command(*args), env=process_env(), stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    try:
        process.wait(timeout=rng.uniform(0.3, 0.9) * seconds)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGKILL)
    process.wait()


def _kill_during_write(args, write: int) -> None:
    result = run_etmvs(*args, kill_at_write=write)
    assert result.returncode == -signal.SIGKILL, f"the run ended before its write {write}:\n{result.stdout}"
    assert "Traceback" not in result.stdout


def _same_files(expected: Path, actual: Path, names: list[str]) -> None:
    for name in names:
        assert (expected / name).read_bytes() == (actual / name).read_bytes(), name


def read_ply_faces(path: Path) -> int:
    """The face count in a PLY header."""
    header = path.read_bytes().split(b"end_header")[0].decode("ascii")
    return next(int(line.split()[2]) for line in header.splitlines() if line.startswith("element face"))


def _relative_files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())


def _depth_args(scene: Path, checkpoint: Path, out: Path) -> list:
    return ["depth", scene, "--out", out, "--weights", checkpoint, *TINY]


@pytest.fixture(scope="module")
def straight_depth(scene, checkpoint, tmp_path_factory) -> tuple[Path, float]:
    """The uninterrupted ``etmvs depth`` of the scene, and how long it took."""
    out = tmp_path_factory.mktemp("straight") / "depth"
    return out, _timed(*_depth_args(scene, checkpoint, out))


def test_depth_killed_anywhere(scene, checkpoint, straight_depth, tmp_path):
    rng = random.Random(SEED)
    args = lambda out: _depth_args(scene, checkpoint, out)  # noqa: E731
    straight, seconds = straight_depth
    out = tmp_path / "killed"
    _kill_during_write(args(out), write=4)  # view 0's confidence map, half written
    check_left_behind(out)
    _kill_during_write(args(out), write=10)  # the run redoes view 0, then dies in view 1's confidence map
    check_left_behind(out)
    _kill_at_random(args(out), seconds, rng)
    check_left_behind(out)
    result = run_etmvs(*args(out))
    assert result.returncode == 0, result.stdout
    assert check_left_behind(out) == []  # the last run cleared the temporaries of the killed ones
    assert _relative_files(out) == _relative_files(straight)
    _same_files(straight, out, _relative_files(out))


def test_fuse_killed_anywhere(straight_depth, tmp_path):
    depth = Path(shutil.copytree(straight_depth[0], tmp_path / "depth"))
    args = lambda cloud: ["fuse", depth, "--out", cloud, "--device", "cpu", "--conf", "0.3",  # noqa: E731
                          "--save-masks"]
    _timed(*args(tmp_path / "straight.ply"))
    cloud = tmp_path / "killed.ply"
    masks = 3 * 3  # photometric, geometric and final masks of each of the 3 views come first
    _kill_during_write(args(cloud), write=2)  # a mask, half written
    assert check_left_behind(tmp_path)  # its hidden temporary
    _kill_during_write(args(cloud), write=masks + 1)  # the PLY
    assert not cloud.exists()
    check_left_behind(tmp_path)
    _kill_during_write(args(cloud), write=masks + 2)  # its statistics
    check_left_behind(tmp_path)
    assert run_etmvs(*args(cloud)).returncode == 0
    assert cloud.read_bytes() == (tmp_path / "straight.ply").read_bytes()
    assert check_left_behind(tmp_path) == []  # the last run cleared the temporaries of the killed ones
    _same_files(tmp_path / "straight_masks", tmp_path / "killed_masks", _relative_files(tmp_path / "straight_masks"))


def test_tiled_fuse_killed_anywhere(straight_depth, tmp_path):
    rng = random.Random(SEED)
    depth = Path(shutil.copytree(straight_depth[0], tmp_path / "depth"))
    args = lambda cloud: ["fuse", depth, "--out", cloud, "--device", "cpu", "--conf", "0.3",  # noqa: E731
                          "--tile-points", 2000]
    seconds = _timed(*args(tmp_path / "straight.ply"))
    straight = tmp_path / "straight_tiles"
    assert len(list(straight.glob("tile_*.ply"))) >= 4
    cloud = tmp_path / "killed.ply"
    # writes (one worker): the plan's index, then each view's part and its record, then each tile
    # and its record; a rerun writes only what is missing
    _kill_during_write(args(cloud), write=4)  # view 1's part, half written
    check_left_behind(tmp_path)
    _kill_during_write(args(cloud), write=3)  # view 1 done again, then view 2's part, half written
    check_left_behind(tmp_path)
    _kill_during_write(args(cloud), write=5)  # view 2 done again, tile 0, then tile 1, half written
    check_left_behind(tmp_path)
    _kill_at_random(args(cloud), seconds, rng)
    check_left_behind(tmp_path)
    result = run_etmvs(*args(cloud))
    assert result.returncode == 0, result.stdout
    assert check_left_behind(tmp_path) == []
    killed = tmp_path / "killed_tiles"
    assert _relative_files(killed) == _relative_files(straight)
    _same_files(straight, killed, [name for name in _relative_files(straight) if name != "index.json"])
    assert cloud.read_bytes() == (tmp_path / "straight.ply").read_bytes()


def test_reconstruct_killed_anywhere(scene, checkpoint, tmp_path):
    rng = random.Random(SEED)
    imported = tmp_path / "imported"
    assert run_etmvs("import", scene, "--workspace", imported).returncode == 0
    args = lambda ws: ["reconstruct", scene / "images", "--workspace", ws, "--weights", checkpoint, *TINY]  # noqa: E731
    straight = Path(shutil.copytree(imported, tmp_path / "straight"))
    seconds = _timed(*args(straight))
    ws = Path(shutil.copytree(imported, tmp_path / "killed"))
    _kill_during_write(args(ws), write=5)  # the depth stage: view 0's confidence map
    check_left_behind(ws)
    _kill_during_write(args(ws), write=19)  # later: the fusion or the mesh stage
    check_left_behind(ws)
    _kill_at_random(args(ws), seconds, rng)
    check_left_behind(ws)
    result = run_etmvs(*args(ws))
    assert result.returncode == 0, result.stdout
    check_left_behind(ws)
    maps = [f"depth/{kind}/{view:08d}.pfm" for kind in ("depth_est", "confidence") for view in range(3)]
    _same_files(straight, ws, ["fused.ply", *maps])
    # open3d's Poisson solver is not bit-reproducible, even on one thread: from run to run its vertices
    # come in another order and differ in the last float32 bit (~1e-7 here, on an object 0.1 across),
    # and the low-density trim can then keep a vertex (and its faces) more or fewer
    expected, actual = read_ply(straight / "mesh.ply"), read_ply(ws / "mesh.ply")
    faces = read_ply_faces(straight / "mesh.ply")
    assert abs(read_ply_faces(ws / "mesh.ply") - faces) <= max(2, 0.005 * faces)
    for one, other in ((expected["points"], actual["points"]), (actual["points"], expected["points"])):
        assert abs(len(one) - len(other)) <= max(2, 0.005 * len(other))
        assert np.quantile(cKDTree(other).query(one)[0], 0.99) < 1e-6


def test_train_killed_anywhere(tmp_path):
    from etmvs_cli.training.synth.generate import SynthOptions, generate

    data = tmp_path / "synth"
    generate(data, SynthOptions(scenes=2, views=5, height=64, width=96, supersample=1, seed=11, lighting_jitter=0.0))
    rng = random.Random(SEED)
    args = lambda run: ["train", data, "--out", run, "--image-size", "64x64", "--views", "3",  # noqa: E731
                        "--batch-size", "1", "--max-steps", "4", "--log-every", "1", "--workers", "0",
                        "--device", "cpu"]
    # what a user runs after a kill: --resume where a checkpoint was saved, else the command again
    again = lambda run: (["train", "--resume", run, "--workers", "0"] if (run / "last.ckpt").exists()  # noqa: E731
                         else args(run))
    seconds = _timed(*args(tmp_path / "straight"))
    run = tmp_path / "killed"
    _kill_at_random(args(run), seconds, rng)
    check_left_behind(tmp_path)
    _kill_during_write(again(run), write=3)  # a fresh run: the final weights.ckpt, after last.ckpt
    check_left_behind(run)
    result = run_etmvs(*again(run))
    assert result.returncode == 0, result.stdout
    check_left_behind(run)
    expected = torch.load(tmp_path / "straight" / "weights.ckpt", weights_only=True)["model"]
    actual = torch.load(run / "weights.ckpt", weights_only=True)["model"]
    assert expected.keys() == actual.keys()
    for name, value in expected.items():
        assert torch.equal(value, actual[name]), name
