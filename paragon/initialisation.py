"""Initial weights drawn from an explicit ``torch.Generator``, never from torch's global state.

``initial_model(config, generator)`` builds the model without drawing anything (on the meta
device), then draws every parameter from ``generator``: first each layer type's own default
(the distributions torch's layers use: Kaiming-uniform weights and fan-in uniform biases for
linear and convolution layers, N(0, 1) embeddings with a zero padding row, uniform recurrent
weights, unit affine norms), then each of the model's parts' ``reset_parameters(generator)``
(slot means, scales, the zero-initialised layers fine-tuning adds). Training draws its initial
weights this way from the run seed, so the same seed gives the same model wherever it runs and
whatever the caller did with torch's random state.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from paragon.configuration_paragon import ParagonConfig


def initial_model(config: ParagonConfig, generator: torch.Generator) -> nn.Module:
    """A :class:`paragon.modeling_paragon.ParagonModel` of ``config`` on the CPU, its weights
    drawn from ``generator`` (module doc)."""
    from paragon.modeling_paragon import ParagonModel

    with torch.device("meta"):
        model = ParagonModel(config)
    model.to_empty(device="cpu")
    initialise(model, generator)
    return model


@torch.no_grad()
def initialise(model: nn.Module, generator: torch.Generator) -> None:
    """Draw every parameter of ``model`` from ``generator``: layer defaults, then the parts' own."""
    for module in model.modules():
        default_init(module, generator)
    for module in model.modules():
        if type(module).__module__.startswith("paragon.") and hasattr(module, "reset_parameters"):
            module.reset_parameters(generator)


def default_init(module: nn.Module, generator: torch.Generator) -> None:
    """``module``'s own parameters (not its children's) as torch's layer of that type starts them."""
    if isinstance(module, (nn.Linear, nn.Conv2d)):
        nn.init.kaiming_uniform_(module.weight, a=math.sqrt(5), generator=generator)
        if module.bias is not None:
            fan_in = module.weight[0].numel()
            bound = 1 / math.sqrt(fan_in) if fan_in > 0 else 0.0
            nn.init.uniform_(module.bias, -bound, bound, generator=generator)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, generator=generator)
        if module.padding_idx is not None:
            module.weight[module.padding_idx].zero_()
    elif isinstance(module, (nn.GRU, nn.GRUCell)):
        bound = 1 / math.sqrt(module.hidden_size)
        for weight in module.parameters(recurse=False):
            nn.init.uniform_(weight, -bound, bound, generator=generator)
    elif isinstance(module, (nn.LayerNorm, nn.GroupNorm)):
        if module.weight is not None:
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)
    elif any(True for _ in module.parameters(recurse=False)) and not type(module).__module__.startswith("paragon."):
        raise TypeError(f"no initialisation from a generator for {type(module).__name__}")
