"""Typed errors raised by the library; the CLI turns each into a one-line message."""

from __future__ import annotations

from pathlib import Path


class EtmvsError(Exception):
    """Base class of every error the library raises on purpose."""


class InputError(EtmvsError):
    """Bad input: a missing, unreadable or malformed file, or an invalid value.

    ``path`` names the file (or option) at fault, when there is one.
    """

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


class CheckpointError(EtmvsError):
    """A file that is not a checkpoint, or one whose tensors do not fit the model."""


class EmptyResultError(EtmvsError):
    """A stage produced nothing usable (no fused point, too few registered images, ...)."""


class ReconstructionError(EtmvsError):
    """Structure-from-motion failed or registered too few images."""


class TrainingError(EtmvsError):
    """Training cannot go on (NaN loss, a dataset in the wrong layout, ...)."""


class ClusterError(EtmvsError):
    """The cluster cannot be used: Ray missing, its head unreachable, or workers dead beyond retries."""
