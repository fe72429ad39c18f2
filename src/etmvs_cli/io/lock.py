"""An exclusive lock on an output folder, so that two runs never write into one folder at once.

The lock is an advisory ``flock`` on ``FOLDER/.etmvs.lock``. The kernel releases it when the
holder exits, however it exits (SIGKILL and power loss included), so a killed run never leaves
a lock behind that blocks the next one; the file itself holds the holder's pid and command, for
the message the second run prints. The holder removes the file when it is done.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

from etmvs_cli.errors import InputError

try:
    import fcntl
except ImportError:  # Windows: no flock; the folder is then not locked
    fcntl = None

LOCK_NAME = ".etmvs.lock"


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return "another run"
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("started", 0)))
    return f"'{info.get('command', 'etmvs')}' (pid {info.get('pid', '?')} on {info.get('host', '?')}, since {started})"


@contextlib.contextmanager
def folder_lock(folder: str | Path, command: str) -> Iterator[Path]:
    """Hold the lock of ``folder`` (created if missing) for the block; yields the lock file's path.

    Raises :class:`InputError` at once, naming the folder and the run holding it, when another
    process holds the lock.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    if fcntl is None:
        yield path
        return
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise InputError(f"another run is writing into this folder: {_holder(path)}; wait for it to "
                             "finish or choose another output folder (a run that was killed holds no lock)",
                             folder) from None
        # the previous holder may have removed the file between our open and our lock: retry on the new one
        try:
            same_file = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same_file = False
        if same_file:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": command,
                                 "started": time.time()}).encode())
        yield path
    finally:
        with contextlib.suppress(OSError):
            path.unlink()
        os.close(fd)
