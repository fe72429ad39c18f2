"""Epoch-wise sample order, split across processes, resumable mid-epoch."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from torch.utils.data import Sampler


class EpochSampler(Sampler):
    """Yields ``(epoch, index)`` keys for :class:`..datasets.core.MVSTrainingDataset`.

    Epoch ``e`` uses the permutation ``default_rng([seed, e])`` (or the plain order with
    ``shuffle=False``). With ``world`` processes, rank ``r`` takes every ``world``-th entry
    starting at ``r``, all ranks the same count (the remainder is dropped, so no rank waits for
    another at the end of an epoch). :meth:`set_epoch` picks the epoch and how many of this
    rank's samples are already done (to resume mid-epoch).
    """

    def __init__(self, size: int, seed: int = 0, shuffle: bool = True, rank: int = 0, world: int = 1):
        self.size, self.seed, self.shuffle, self.rank, self.world = size, seed, shuffle, rank, world
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    @property
    def per_rank(self) -> int:
        return self.size // self.world

    def indices(self) -> np.ndarray:
        """This rank's dataset indices for the current epoch, from the start."""
        order = np.random.default_rng([self.seed, self.epoch]).permutation(self.size) if self.shuffle else (
            np.arange(self.size))
        return order[self.rank :: self.world][: self.per_rank]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        for index in self.indices()[self.start :]:
            yield self.epoch, int(index)

    def __len__(self) -> int:
        return max(0, self.per_rank - self.start)
