"""The ``etmvs`` command line: one module per command, all registered on one Typer app."""

from __future__ import annotations

import atexit
import os
import sys
import threading

from etmvs_cli.cli import depth, evaluate, export, fuse, import_poses, reconstruct, sfm, synth, train  # noqa: F401  (registration)
from etmvs_cli.cli.app import app


def main() -> None:
    """Run the command; after a successful one, leave without tearing the interpreter down.

    Finalising an interpreter that has loaded PyTorch (its modules, its kernels' caches, the
    tensors still referenced) takes about half a second, a tenth of a one-view ``etmvs depth``.
    Once the command has returned and no other non-daemon thread runs, nothing is left for that
    teardown to do: the exit handlers run (logging, Ray, multiprocessing), the streams are
    flushed, and the process ends with the command's status. Any other ending (an error, an
    interrupt) takes the ordinary way out.
    """
    try:
        app()
    except SystemExit as exit_:
        if exit_.code not in (None, 0) or _other_threads_running():
            raise
    else:
        if _other_threads_running():
            return
    atexit._run_exitfuncs()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):  # a closed or broken stream: let Python report it
        return
    os._exit(0)


def _other_threads_running() -> bool:
    main_thread = threading.main_thread()
    return any(thread is not main_thread and not thread.daemon and thread.is_alive()
               for thread in threading.enumerate())


__all__ = ["app", "main"]
