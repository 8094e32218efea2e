"""Seeds and determinism shared by the trainers (TIWM and the ego-history MLP).

A run seeded `seed` draws its weights after `seed_everything(seed)` and the shuffling and dropout
of epoch e after `seed_everything(epoch_seed(seed, e))`, so an epoch's draws do not depend on how
many numbers earlier epochs took, and a resumed run repeats an uninterrupted one.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch


def epoch_seed(seed: int, epoch: int) -> int:
    """A 32-bit seed for epoch `epoch` (1-based) of a run seeded `seed`."""
    return int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


@contextmanager
def deterministic(enabled: bool) -> Iterator[None]:
    """`torch.use_deterministic_algorithms(True)` for the block (then the caller's setting again)."""
    previous = torch.are_deterministic_algorithms_enabled()
    if enabled:
        torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous)
