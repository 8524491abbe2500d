"""Small building blocks the model's parts share: masked softmax and logits, an MLP, a zero-
initialised linear layer (a part that starts as the identity) and sinusoidal token positions."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def masked_softmax(logits: Tensor, mask: Tensor, dim: int = -1) -> Tensor:
    """Softmax over the entries where ``mask`` is True; the others get exactly 0 (so do rows
    with no True entry). A finite fill value (not -inf) keeps gradients free of NaNs."""
    logits = logits.masked_fill(~mask, torch.finfo(logits.dtype).min)
    return torch.softmax(logits, dim=dim) * mask


def masked_logits(logits: Tensor, mask: Tensor) -> Tensor:
    return logits.masked_fill(~mask, torch.finfo(logits.dtype).min)


def zero_linear(layer: nn.Linear) -> nn.Linear:
    """``layer`` with weight and bias at zero: the last layer of a part that is the identity (or
    adds nothing) when fine-tuning adds it to a trained model (docs/model.md, "Parts fine-tuning adds")."""
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


def sinusoidal_positions(length: int, dim: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    r"""Transformer position encodings (Vaswani et al., 2017), :math:`P_{l,2i} = \sin(l / 10^{4 \cdot
    2i/d})` and :math:`P_{l,2i+1} = \cos(\cdot)`: their dot product depends on the distance
    between two positions, so attention can prefer nearby tokens. Shapes: -> (L, dim)."""
    position = torch.arange(length, device=device, dtype=dtype)[:, None]  # (L, 1)
    freq = torch.exp(torch.arange(0, dim, 2, device=device, dtype=dtype) * (-math.log(10000.0) / dim))  # (dim/2,)
    table = torch.zeros(length, dim, device=device, dtype=dtype)
    table[:, 0::2] = torch.sin(position * freq)
    table[:, 1::2] = torch.cos(position * freq)[:, : dim // 2]
    return table
