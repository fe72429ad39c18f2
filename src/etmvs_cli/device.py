"""Choosing a torch device from the user's ``auto|cpu|cuda`` words."""

from __future__ import annotations

import torch

from etmvs_cli.errors import InputError


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; ``cpu``; ``cuda`` or ``cuda:N`` (checked)."""
    name = name.strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise InputError("--device cuda asked for, but torch sees no CUDA device")
        return torch.device(name)
    raise InputError(f"--device must be auto, cpu or cuda, got {name!r}")
