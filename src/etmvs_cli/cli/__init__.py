"""The ``etmvs`` command line: one module per command, all registered on one Typer app."""

from etmvs_cli.cli import depth, evaluate, fuse, import_poses, reconstruct, sfm, synth, train  # noqa: F401  (registration)
from etmvs_cli.cli.app import app


def main() -> None:
    app()


__all__ = ["app", "main"]
