r"""The training objective (paper, "End-to-end Training").

.. math::
    \mathcal{J} = \underbrace{-\log \sum_k w^*_k \exp\big(-\|x^*_k - \bar x\|^2 / 2\sigma^2\big)}_{\text{nll}}
        + \lambda\,\mathcal{J}_s \;[+\; \mu\,\mathrm{CE}(b_\text{subj}, m_\text{subj})]

averaged over the batch, with sigma = 0.12 in normalised coordinates (0.06 of the workspace
size). The Gaussian's normalising constant is left out: it does not depend on the parameters.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from paragon.configuration_paragon import ParagonConfig
from paragon.modeling_paragon import ParagonOutput


def mixture_nll(particles: Tensor, log_weights: Tensor, target: Tensor, sigma: float) -> Tensor:
    """Per-example NLL of the target under the particles' isotropic Gaussian mixture, via logsumexp.

    Shapes:
        particles (B, K, 2), log_weights (B, K) log-normalised, target (B, 2) -> (B,).
    """
    sq_dist = (particles - target[:, None, :]).pow(2).sum(dim=-1)  # (B, K)
    return -torch.logsumexp(log_weights - sq_dist / (2 * sigma**2), dim=-1)


def paragon_loss(
    output: ParagonOutput, batch: dict[str, Tensor], config: ParagonConfig
) -> tuple[Tensor, dict[str, Tensor]]:
    """The scalar loss to back-propagate and its detached parts (``nll``, ``recovery``, and
    ``subject`` when ``config.subject_supervision``; ``loss`` is the total)."""
    nll = mixture_nll(output.particles, output.log_weights, batch["target_pos"], config.sigma).mean()
    recovery = output.recovery_loss.mean()
    loss = nll + config.recovery_weight * recovery
    parts = {"nll": nll, "recovery": recovery}
    if config.subject_supervision:
        subject = F.cross_entropy(output.subject_logits, batch["subject_index"])
        loss = loss + config.subject_weight * subject
        parts["subject"] = subject
    parts["loss"] = loss
    return loss, {name: value.detach() for name, value in parts.items()}
