"""Learning-rate schedules shared by the training loops."""

from __future__ import annotations

import math


def warmup_cosine(lr: float, step: int, warmup_steps: int, progress: float, min_fraction: float) -> float:
    """Linear warm-up over the first ``warmup_steps`` steps, then cosine decay from ``lr`` to ``lr × min_fraction``
    as ``progress`` (the share of the run done, in [0, 1]) goes from 0 to 1. ``min_fraction`` 1 keeps it constant."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    return lr * (min_fraction + (1 - min_fraction) * 0.5 * (1 + math.cos(math.pi * min(max(progress, 0.0), 1.0))))
