"""The exponential moving average of the trained weights (``train.ema``): what validation,
``best.pt`` and every checkpoint's ``model_state`` hold when it is on (docs/training.md)."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Mapping

import torch


class WeightAverage:
    """An exponential moving average of a model's trained parameters (``train.ema``).

    The decay ramps up as ``(1 + step) / (10 + step)`` until it reaches ``decay``, so that the
    first steps are not pinned to the starting weights. Frozen parameters never change and are
    not copied.
    """

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        self.decay = decay
        self.params = {name: p for name, p in model.named_parameters() if p.requires_grad}
        self.average = {name: p.detach().clone() for name, p in self.params.items()}

    @torch.no_grad()
    def update(self, step: int) -> None:
        """Fold in the weights after optimiser step ``step`` (0-based)."""
        weight = 1.0 - min(self.decay, (1 + step) / (10 + step))
        for name, p in self.params.items():
            self.average[name].lerp_(p.detach(), weight)

    def load(self, state: Mapping[str, torch.Tensor]) -> None:
        """Take the average from a checkpoint's ``model_state`` (a resumed run)."""
        for name, value in self.average.items():
            value.copy_(state[name])

    def state_dict(self, model: torch.nn.Module) -> dict[str, torch.Tensor]:
        """``model``'s state dict with the averaged parameters in place of the trained ones."""
        return {**model.state_dict(), **self.average}

    @contextmanager
    def swapped(self):
        """The average inside the model for the ``with`` body; the trained weights after it."""
        trained = {name: p.detach().clone() for name, p in self.params.items()}
        with torch.no_grad():
            for name, p in self.params.items():
                p.copy_(self.average[name])
        try:
            yield
        finally:
            with torch.no_grad():
                for name, p in self.params.items():
                    p.copy_(trained[name])
