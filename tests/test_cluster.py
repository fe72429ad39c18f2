"""Depth and fusion on a real local Ray cluster: the same files as one process, faults, errors.

The module starts one Ray head (``ray start --head --block``, two CPUs, every server on
127.0.0.1) in a folder of its own and stops it at the end; the workers are separate processes of
that head. Views here are small (256 x 192, three views per estimate) so that the module stays
short.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
import torch

from cli_helpers import assert_one_line_error, run_cli
from etmvs_cli.depth import view_is_done
from etmvs_cli.errors import InputError
from etmvs_cli.io.mvsnet import read_pair, write_pair
from etmvs_cli.run import ClusterOptions, ViewJob, intra_op_threads, map_views

if importlib.util.find_spec("ray") is None:
    pytest.skip('Ray is not installed (pip install "etmvs[cluster]")', allow_module_level=True)
psutil = pytest.importorskip("psutil")

pytestmark = pytest.mark.cluster
TESTS_DIR = Path(__file__).resolve().parent
SRC_DIR = TESTS_DIR.parent / "src"
NUM_VIEWS = 4
DEPTH_ARGS = ["--num-views", "3", "--max-width", "256", "--max-height", "192"]
#: one PyTorch thread per worker, as in the single-process reference: the confidence maps' last
#: bits depend on the thread count (the order of a float sum), the depth maps' do not
WORKER_ARGS = ["--ray-cpus", "1"]
START_TIMEOUT_S = 90
#: Ray reads these as it is imported and as it starts: one machine, every server on 127.0.0.1
#: (Ray otherwise takes the machine's network address), and no token, as the head has none.
RAY_ENVIRONMENT = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_AUTH_MODE": "disabled",
                   "RAY_USAGE_STATS_ENABLED": "0"}


@pytest.fixture(scope="module", autouse=True)
def ray_environment():
    """:data:`RAY_ENVIRONMENT` in this process for the module (set before Ray is first imported)."""
    before = {key: os.environ.get(key) for key in RAY_ENVIRONMENT}
    os.environ.update(RAY_ENVIRONMENT)
    yield
    for key, value in before.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _descendants(pid: int) -> list:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _alive(process) -> bool:
    try:
        return process.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _view_workers(head_pid: int) -> list:
    """The worker actor processes of the head started by this module (a process title per actor)."""
    found = []
    for process in _descendants(head_pid):
        try:
            if process.cmdline() and process.cmdline()[0].startswith("ray::ViewWorker"):
                found.append(process)
        except psutil.NoSuchProcess:
            pass
    return found


@pytest.fixture(scope="module")
def ray_head():
    """``(address, head process)`` of a Ray head on 127.0.0.1 with 2 CPUs; stopped afterwards."""
    temp_dir = tempfile.mkdtemp(prefix="etmvs-ray-")  # short: Ray's socket paths must stay < 108 bytes
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(SRC_DIR), str(TESTS_DIR), os.environ.get("PYTHONPATH", "")]))
    log = open(Path(temp_dir) / "head.log", "w")
    head = subprocess.Popen(
        [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--block", "--node-ip-address", "127.0.0.1",
         "--port", str(port), "--num-cpus", "2", "--num-gpus", "0", "--include-dashboard", "false",
         "--disable-usage-stats", "--temp-dir", temp_dir],
        env=env, stdout=log, stderr=subprocess.STDOUT)
    address = f"127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if head.poll() is not None:
                pytest.fail(f"ray start exited with {head.returncode}: {Path(log.name).read_text()[-2000:]}")
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    pytest.fail(f"the Ray head did not come up within {START_TIMEOUT_S} s")
                time.sleep(0.5)
        yield address, head
    finally:
        started = _descendants(head.pid)
        head.send_signal(signal.SIGTERM)  # ray start --block then stops every process it started
        try:
            head.wait(timeout=30)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait(timeout=10)
        _, alive = psutil.wait_procs(started, timeout=15)
        for process in alive:  # only processes of this head, by their id
            process.kill()
        log.close()
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def scene(fixtures_dir, tmp_path_factory) -> Path:
    """The first :data:`NUM_VIEWS` views of the dino scene, each with its sources among them."""
    root = tmp_path_factory.mktemp("scene")
    kept = [entry for entry in read_pair(fixtures_dir / "scene_dino" / "pair.txt") if entry.ref < NUM_VIEWS]
    for entry in kept:
        entry.sources, entry.scores = map(list, zip(*[(s, c) for s, c in zip(entry.sources, entry.scores)
                                                     if s < NUM_VIEWS]))
        for folder, name in (("images", f"{entry.ref:08d}.jpg"), ("cams", f"{entry.ref:08d}_cam.txt")):
            (root / folder).mkdir(exist_ok=True)
            shutil.copyfile(fixtures_dir / "scene_dino" / folder / name, root / folder / name)
    write_pair(root / "pair.txt", kept)
    return root


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory) -> Path:
    """Depth maps and a fused cloud (with masks) from one process, with one PyTorch thread."""
    out = tmp_path_factory.mktemp("one_process")
    with intra_op_threads(1):
        result = run_cli("depth", scene, "--out", out / "depth", *DEPTH_ARGS)
        assert result.exit_code == 0, result.output
        result = run_cli("fuse", out / "depth", "--out", out / "cloud.ply", "--save-masks", "--workers", "1")
        assert result.exit_code == 0, result.output
    return out


def _files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones included) by relative path -> its bytes."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _assert_same_files(ours: Path, expected: Path) -> None:
    ours_files, expected_files = _files(ours), _files(expected)
    assert sorted(ours_files) == sorted(expected_files)
    different = [name for name in expected_files if ours_files[name] != expected_files[name]]
    assert not different, f"differ from the single-process run: {different}"


def _finished_views(out: Path) -> list[int]:
    """The views whose five files are all written."""
    return [view for view in range(NUM_VIEWS) if view_is_done(out, view)]


def _wait_for_no_local_instance(head_pid: int, timeout_s: float = 30) -> list:
    """Processes of this process (the head's aside) still alive after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        head = {p.pid for p in _descendants(head_pid)} | {head_pid}
        left = [p for p in _descendants(os.getpid()) if p.pid not in head and _alive(p)]
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.5)


@pytest.mark.slow
def test_depth_and_fusion_on_the_cluster_write_what_one_process_writes(ray_head, scene, reference, tmp_path):
    address, _ = ray_head
    out = tmp_path / "depth"
    result = run_cli("depth", scene, "--out", out, *DEPTH_ARGS, "--cluster", "ray", "--ray-address", address,
                     *WORKER_ARGS)
    assert result.exit_code == 0, result.output
    assert f"{NUM_VIEWS} view(s) written" in result.output
    _assert_same_files(out, reference / "depth")

    again = run_cli("depth", scene, "--out", out, *DEPTH_ARGS, "--cluster", "ray", "--ray-address", address)
    assert again.exit_code == 0, again.output
    assert "0 view(s) written" in again.output and f"{NUM_VIEWS} already done" in again.output

    # fusion on a local instance started for the run (no --ray-address), shut down after it
    cloud = tmp_path / "cloud.ply"
    result = run_cli("fuse", out, "--out", cloud, "--save-masks", "--cluster", "ray", *WORKER_ARGS)
    assert result.exit_code == 0, result.output
    assert cloud.read_bytes() == (reference / "cloud.ply").read_bytes()
    _assert_same_files(tmp_path / "cloud_masks", reference / "cloud_masks")
    assert not _wait_for_no_local_instance(ray_head[1].pid)


@pytest.mark.slow
def test_a_killed_worker_costs_only_its_views(ray_head, scene, reference, tmp_path):
    address, head = ray_head
    out = tmp_path / "depth"
    killed = {}

    def kill_a_worker_after_the_first_view() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            done = _finished_views(out)
            workers = _view_workers(head.pid)
            if done and workers:
                killed["views_done"] = len(done)
                killed["pid"] = workers[0].pid
                workers[0].send_signal(signal.SIGKILL)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_a_worker_after_the_first_view)
    killer.start()
    result = run_cli("depth", scene, "--out", out, *DEPTH_ARGS, "--cluster", "ray", "--ray-address", address,
                     *WORKER_ARGS)
    killer.join()
    assert result.exit_code == 0, result.output
    assert killed and killed["views_done"] < NUM_VIEWS, killed  # the worker died mid-run
    _assert_same_files(out, reference / "depth")


@pytest.mark.slow
def test_tiled_fusion_on_the_cluster_survives_a_killed_tile_worker(ray_head, reference, tmp_path):
    address, head = ray_head
    tiled = ["--tile-points", "3000", "--merge", "always"]
    with intra_op_threads(1):
        result = run_cli("fuse", reference / "depth", "--out", tmp_path / "one.ply", *tiled, "--workers", "1")
    assert result.exit_code == 0, result.output
    folder, killed = tmp_path / "cluster_tiles", {}

    def kill_a_worker_after_the_first_tile() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            workers = _view_workers(head.pid)
            if list(folder.glob("tile_*.json")) and workers:
                killed["complete"] = json.loads((folder / "index.json").read_text())["complete"]
                workers[0].send_signal(signal.SIGKILL)
                return
            time.sleep(0.02)

    killer = threading.Thread(target=kill_a_worker_after_the_first_tile)
    killer.start()
    result = run_cli("fuse", reference / "depth", "--out", tmp_path / "cluster.ply", *tiled, "--cluster", "ray",
                     "--ray-address", address, *WORKER_ARGS)
    killer.join()
    assert result.exit_code == 0, result.output
    assert killed == {"complete": False}  # a tile worker died in the tiles pass
    one, cluster = _files(tmp_path / "one_tiles"), _files(folder)
    assert sorted(one) == sorted(cluster) and len(one) > 10
    assert [name for name in one if one[name] != cluster[name]] == ["index.json"]  # which names the merged cloud
    assert (tmp_path / "cluster.ply").read_bytes() == (tmp_path / "one.ply").read_bytes()


@pytest.mark.slow
def test_a_killed_driver_leaves_a_workspace_a_rerun_finishes(ray_head, scene, reference, tmp_path):
    address, head = ray_head
    out = tmp_path / "depth"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(SRC_DIR), os.environ.get("PYTHONPATH", "")]))
    driver = subprocess.Popen(
        [sys.executable, "-m", "etmvs_cli", "depth", str(scene), "--out", str(out), *DEPTH_ARGS,
         "--cluster", "ray", "--ray-address", address, *WORKER_ARGS],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not _finished_views(out):
            assert driver.poll() is None, "the driver ended before it could be killed"
            assert time.monotonic() < deadline, "no view was written within 120 s"
            time.sleep(0.05)
    finally:
        driver.send_signal(signal.SIGKILL)
        driver.wait(timeout=30)
    deadline = time.monotonic() + 60  # the driver's workers go with it
    while _view_workers(head.pid):
        assert time.monotonic() < deadline, "workers outlived their driver"
        time.sleep(0.5)
    # counted once the workers are gone: one that was writing a view when the driver died may finish it
    written_before = len(_finished_views(out))
    assert written_before < NUM_VIEWS

    result = run_cli("depth", scene, "--out", out, *DEPTH_ARGS, "--cluster", "ray", "--ray-address", address,
                     *WORKER_ARGS)
    assert result.exit_code == 0, result.output
    assert f"{written_before} already done" in result.output
    visible = tmp_path / "visible"  # a kill inside a write may leave a hidden temporary file, never a partial one
    for path in out.rglob("*"):
        if path.is_file() and not path.name.startswith("."):
            target = visible / path.relative_to(out)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(path.read_bytes())
    _assert_same_files(visible, reference / "depth")


@pytest.mark.slow
def test_an_error_on_a_worker_is_one_line_naming_its_file(ray_head, scene, tmp_path):
    address, _ = ray_head
    bogus = tmp_path / "weights.ckpt"
    # a readable checkpoint (the driver reads its card) whose tensors do not fit the network: the
    # workers find that out as they load it
    torch.save({"model": {"not.a.layer": torch.zeros(1)}}, bogus)
    result = run_cli("depth", scene, "--out", tmp_path / "out", *DEPTH_ARGS, "--weights", bogus,
                     "--cluster", "ray", "--ray-address", address, *WORKER_ARGS)
    assert_one_line_error(result, "weights.ckpt")


def _square_later_first(state: float, item: int) -> int:
    time.sleep(state * (8 - item))  # early items finish last
    if item == 6:
        raise InputError("item 6 is bad", "item6.txt")
    return item * item


@pytest.mark.slow
def test_results_come_in_item_order_and_errors_as_themselves(ray_head):
    address, _ = ray_head
    job = ViewJob(setup=lambda: 0.05, work=_square_later_first, item_name="item")
    cluster = ClusterOptions(backend="ray", address=address, actors=2, cpus_per_actor=1)
    results = []
    with pytest.raises(InputError, match="item6.txt: item 6 is bad"):
        for result in map_views(job, range(8), cluster):
            results.append(result)
    assert results == [i * i for i in range(6)]
    assert list(map_views(job, range(6), cluster)) == [i * i for i in range(6)]


def test_an_unreachable_address_is_one_line_naming_it(tmp_path):
    address = f"127.0.0.1:{_free_port()}"  # nothing listens there
    started = time.monotonic()
    result = run_cli("fuse", tmp_path, "--out", tmp_path / "cloud.ply", "--cluster", "ray", "--ray-address", address)
    assert time.monotonic() - started < 30
    assert_one_line_error(result, address)


def test_a_malformed_address_is_one_line(fixtures_dir, tmp_path):
    result = run_cli("depth", fixtures_dir / "scene_dino", "--out", tmp_path / "out", "--views", "0",
                     "--cluster", "ray", "--ray-address", "head-without-port")
    assert_one_line_error(result, "--ray-address", "head-without-port")


def test_without_ray_the_error_says_how_to_install_it(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` meets where Ray is not installed
    result = run_cli("depth", tmp_path, "--out", tmp_path / "out", "--cluster", "ray")
    assert_one_line_error(result, 'pip install "etmvs[cluster]"')


def test_an_unknown_cluster_is_one_line(tmp_path):
    result = run_cli("fuse", tmp_path, "--out", tmp_path / "cloud.ply", "--cluster", "spark")
    assert_one_line_error(result, "--cluster", "spark")
