"""Bundled network weights and where to find them."""

from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent
#: The checkpoint ``etmvs depth`` and ``etmvs reconstruct`` use when ``--weights`` is not given.
DEFAULT_WEIGHTS_NAME = "etmvs_synth_v9.ckpt"


def default_weights() -> Path | None:
    """The bundled checkpoint, or ``None`` where the package ships none."""
    path = WEIGHTS_DIR / DEFAULT_WEIGHTS_NAME
    return path if path.is_file() else None
