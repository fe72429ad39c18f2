"""What the fault tests share: a tiny scene, a check that every file left behind is readable, and
the ``etmvs`` command run as a real process (optionally killed with SIGKILL in the middle of a write)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from etmvs_cli.io.atomic import is_temporary
from etmvs_cli.io.mvsnet import PairEntry, read_cam, read_pair, read_pfm, write_cam, write_pair
from etmvs_cli.io.ply import read_ply
from etmvs_cli.io.trajectory import read_log

#: network input of the tiny scene: 160 x 120 photos fit 128 x 128 as 128 x 64
TINY = ["--max-width", "128", "--max-height", "128", "--num-views", "3", "--device", "cpu"]


def small_scene(fixtures_dir: Path, root: Path, views: int = 4, width: int = 160, height: int = 120) -> Path:
    """The first ``views`` views of the dino fixture scene at ``width x height``, MVSNet layout."""
    source = fixtures_dir / "scene_dino"
    (root / "images").mkdir(parents=True)
    (root / "cams").mkdir()
    for view in range(views):
        image = cv2.imread(str(source / "images" / f"{view:08d}.jpg"))
        scale_x, scale_y = width / image.shape[1], height / image.shape[0]
        cv2.imwrite(str(root / "images" / f"{view:08d}.jpg"), cv2.resize(image, (width, height),
                                                                          interpolation=cv2.INTER_AREA))
        cam = read_cam(source / "cams" / f"{view:08d}_cam.txt", dtype=np.float64)
        cam.intrinsic[0] *= scale_x
        cam.intrinsic[1] *= scale_y
        write_cam(root / "cams" / f"{view:08d}_cam.txt", cam)
    entries = []
    for entry in read_pair(source / "pair.txt")[:views]:
        kept = [(s, sc) for s, sc in zip(entry.sources, entry.scores) if s < views]
        entries.append(PairEntry(entry.ref, [s for s, _ in kept], [sc for _, sc in kept]))
    write_pair(root / "pair.txt", entries)
    return root


def read_any(path: Path) -> None:
    """Read ``path`` with the reader its name calls for; raises when it is not readable."""
    name, suffix = path.name, path.suffix.lower()
    if suffix == ".pfm":
        read_pfm(path)
    elif name.endswith("_cam.txt"):
        read_cam(path)
    elif name == "pair.txt":
        read_pair(path)
    elif suffix in (".jpg", ".png"):
        assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is not None, path
    elif suffix == ".ply":
        read_ply(path)
    elif suffix == ".json":
        json.loads(path.read_text())
    elif suffix == ".jsonl":
        for line in path.read_text().splitlines():
            json.loads(line)
    elif suffix == ".npy":
        np.load(path)
    elif suffix in (".las", ".laz"):
        import laspy

        laspy.read(path)
    elif suffix == ".npz":
        with np.load(path) as data:
            [data[k] for k in data.files]
    elif suffix == ".ckpt":
        import torch

        torch.load(path, weights_only=True)
    elif suffix == ".log":
        read_log(path)
    elif suffix == ".glb":
        from etmvs_cli.surface.export import read_glb_json

        document = read_glb_json(path)
        assert sum(view["byteLength"] for view in document["bufferViews"]) <= path.stat().st_size, path
    elif suffix == ".obj":
        import trimesh

        assert len(trimesh.load(path, process=False).faces) > 0, path
    elif suffix == ".html":
        assert path.read_text().rstrip().endswith("</html>"), path
    elif name == ".etmvs.lock" or suffix in (".txt", ".mtl"):
        path.read_bytes()
    else:
        raise AssertionError(f"no reader for {path}")


def check_left_behind(folder: Path) -> list[Path]:
    """Every file under ``folder`` is readable, except the hidden temporaries of atomic writes,
    which are returned."""
    temporaries = []
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        if is_temporary(path):
            temporaries.append(path)
            continue
        try:
            read_any(path)
        except Exception as exc:  # noqa: BLE001 - any failure to read is the finding
            raise AssertionError(f"{path} is not readable: {exc}") from exc
    return temporaries


#: Runs ``etmvs ARGS`` with ``os.replace`` wrapped: its N-th call cuts the temporary file to half
#: its size and sends SIGKILL to the process, as if it had been killed in the middle of writing.
_KILL_AT_WRITE = """
import os, signal, sys
stop_at, calls, real_replace = int(sys.argv[1]), [0], os.replace
def replace(src, dst, *args, **kwargs):
    calls[0] += 1
    if calls[0] == stop_at:
        os.truncate(src, os.path.getsize(src) // 2)
        os.kill(os.getpid(), signal.SIGKILL)
    return real_replace(src, dst, *args, **kwargs)
os.replace = replace
sys.argv = ["etmvs", *sys.argv[2:]]
from etmvs_cli.cli import app
app()
"""


def etmvs_command(*args, kill_at_write: int | None = None) -> list[str]:
    """The command line of ``etmvs ARGS`` as a process, killed at the ``kill_at_write``-th file
    rename when given."""
    args = [str(a) for a in args]
    if kill_at_write is None:
        return [sys.executable, "-m", "etmvs_cli", *args]
    return [sys.executable, "-c", _KILL_AT_WRITE, str(kill_at_write), *args]


def process_env() -> dict[str, str]:
    """One thread per process: the outputs are then the same bits from run to run."""
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "COLUMNS": "200"}


def run_etmvs(*args, kill_at_write: int | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(etmvs_command(*args, kill_at_write=kill_at_write), env=process_env(), text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=timeout)
