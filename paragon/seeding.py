"""Seeds and random generators: every random draw of training, evaluation and prediction comes
from a ``torch.Generator`` seeded by integers (run seed, step, rank ...), never from torch's
global state, so a run, a resumed run and an evaluation draw the same numbers wherever they run.
"""

from __future__ import annotations

import numpy as np
import torch


def seed_for(*parts: int) -> int:
    """A 63-bit seed derived from integers (run seed, step ...), stable across platforms."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(2, np.uint64)[0] >> 1)


def generator_for(device: torch.device | str, *parts: int) -> torch.Generator:
    """A generator on ``device`` seeded by :func:`seed_for` ``(*parts)``."""
    return torch.Generator(device=device).manual_seed(seed_for(*parts))
