"""Running the real ``etmvs`` command line in-process, and checking its one-line errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from typer.testing import CliRunner

from etmvs_cli.cli import app

runner = CliRunner()


def run_cli(*args):
    """Invoke ``etmvs ARGS...`` (paths and numbers are turned into strings)."""
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def assert_one_line_error(result, *fragments: str) -> str:
    """The command failed with exactly one ``error:`` line holding every fragment, no traceback."""
    assert result.exit_code != 0, result.output
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.output
    for fragment in fragments:
        assert fragment in errors[0], (fragment, result.output)
    return errors[0]


def noise_photos(folder: Path, count: int) -> Path:
    """``count`` 320 x 240 photos of random noise (nothing to match) in a new ``folder``."""
    rng = np.random.default_rng(7)
    folder.mkdir(parents=True)
    for i in range(count):
        cv2.imwrite(str(folder / f"img{i}.jpg"), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    return folder
