"""Atomic file writes: write under a temporary name in the target folder, then rename."""

from __future__ import annotations

import contextlib
import errno
import glob
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` if the block succeeds.

    A run killed inside the block leaves at most a hidden ``.tmp`` file, never a half-written
    ``path``. The temporary name keeps the suffix so that writers that dispatch on it still work.
    An :class:`OSError` raised inside the block without a file name (a ``write`` on a full disk)
    gets ``path`` as its file name, so that the message names the file.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    _use_default_permissions(tmp_path)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as exc:
        if exc.filename is None or exc.filename == str(tmp_path):
            exc.filename = str(path)
        raise
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


#: the names :func:`atomic_path` gives its temporaries: ``.{stem}.{8 random characters}.tmp{suffix}``
_TEMPORARY_NAME = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.tmp(\.[^.]+)?$")


def is_temporary(path: str | Path) -> bool:
    """Whether ``path`` is named as :func:`atomic_path` names its temporaries."""
    return _TEMPORARY_NAME.match(Path(path).name) is not None


def remove_temporaries(folder: str | Path) -> list[Path]:
    """Remove the temporaries a killed run left in ``folder`` and its subfolders; returns them.

    Only safe while no other process writes there (hold the folder's lock,
    :func:`etmvs_cli.io.lock.folder_lock`).
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for path in folder.rglob(".*.tmp*"):
        if path.is_file() and is_temporary(path):
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def remove_temporaries_of(path: str | Path) -> list[Path]:
    """Remove the temporaries that killed :func:`atomic_path` ``(path)`` blocks left beside
    ``path``; returns them. Those of other files in the folder are left alone.

    Only safe while no other process writes ``path``.
    """
    path = Path(path)
    if not path.parent.is_dir():
        return []
    own = re.compile(rf"^\.{re.escape(path.stem)}\.[A-Za-z0-9_]{{8}}\.tmp{re.escape(path.suffix)}$")
    removed = []
    for candidate in path.parent.glob(f".{glob.escape(path.stem)}.*.tmp*"):
        if candidate.is_file() and own.match(candidate.name):
            candidate.unlink(missing_ok=True)
            removed.append(candidate)
    return removed


def _use_default_permissions(path: Path) -> None:
    """mkstemp creates files readable by their owner only; give them the usual mode instead."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_failed(path: str | Path) -> OSError:
    """The error for a writer that failed without saying why (OpenCV, open3d and torch writers):
    ``ENOSPC`` when the folder's file system has no space left, ``EIO`` otherwise."""
    path = Path(path)
    try:
        stats = os.statvfs(path.parent)
        full = stats.f_bavail * stats.f_frsize < 64 * 1024
    except OSError:
        full = False
    code = errno.ENOSPC if full else errno.EIO
    return OSError(code, os.strerror(code), str(path))
