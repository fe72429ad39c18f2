"""The learning-rate schedule of the recipe: linear warm-up, then step decay at epoch milestones."""

from __future__ import annotations

from collections.abc import Sequence


def learning_rate(base: float, step: int, epoch_progress: float, warmup_steps: int = 500,
                  warmup_start: float = 1.0 / 3.0, milestones: Sequence[float] = (6, 8, 10, 12),
                  decay: float = 0.5) -> float:
    """The rate at optimiser ``step`` (0-based) after ``epoch_progress`` epochs (fractional).

    Warm-up goes linearly from ``base * warmup_start`` to ``base`` over ``warmup_steps`` steps;
    the rate is multiplied by ``decay`` at each milestone already passed.
    """
    factor = 1.0
    if warmup_steps > 0 and step < warmup_steps:
        factor = warmup_start + (1.0 - warmup_start) * step / warmup_steps
    passed = sum(1 for m in milestones if epoch_progress >= m)
    return base * factor * decay**passed
