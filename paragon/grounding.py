"""Visual grounding: each phrase's belief over the scene's objects, and the evaluation-time
rules on those beliefs (the moved object is no reference; a duplicate slot closes).

Notation: B batch, N slots, O objects, Dw word dim, Dv visual dim.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from paragon.configuration_paragon import ParagonConfig
from paragon.layers import masked_logits, masked_softmax, zero_linear


class Grounding(nn.Module):
    r"""Beliefs over objects for each phrase (paper, "Object Reference Grounding").

    .. math::
        b^i_m = \mathrm{softmax}_m\big(e^{\lambda}\cos(\Phi\,\mathrm{LN}(z_m),\;
        \Psi\,\mathrm{LN}(\varphi_i))\big)

    over real objects m only, with the learnable log-scale :math:`\lambda` initialised at
    log(1/0.07) and clamped at ``logit_scale_max`` (CLIP's convention). With
    ``grounding_position`` the logits get a phrase-dependent term on each object's place,
    :math:`+\,\hat t_i^\top P\,y_m` (:math:`\hat t_i` the normalised phrase projection, :math:`y_m`
    the table position and pixel box): a linear preference for one direction, which among the
    objects that match a phrase picks the one "on the left" or "at the back". :math:`P = 0` when
    the term is added, so a trained model that gets it (fine-tuning) keeps its beliefs.

    Shapes:
        phrases (B, P, Dw), obj_feat (B, O, Dv), obj_mask (B, O), obj_geom (B, O, 6) or None
        -> logits (B, P, O), beliefs (B, P, O).
    """

    def __init__(self, config: ParagonConfig):
        super().__init__()
        self.text = nn.Sequential(nn.LayerNorm(config.word_dim), nn.Linear(config.word_dim, config.ground_dim))
        self.visual = nn.Sequential(nn.LayerNorm(config.visual_dim), nn.Linear(config.visual_dim, config.ground_dim))
        self.logit_scale = nn.Parameter(torch.empty(()))
        self.position = nn.Linear(6, config.ground_dim) if config.grounding_position else None
        self.scale_init, self.scale_max = config.logit_scale_init, config.logit_scale_max
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """The temperature's start, and the position term at zero (``generator`` is unused)."""
        nn.init.constant_(self.logit_scale, self.scale_init)
        if self.position is not None:
            zero_linear(self.position)

    def forward(
        self, phrases: Tensor, obj_feat: Tensor, obj_mask: Tensor, obj_geom: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        t = F.normalize(self.text(phrases), dim=-1)  # (B, P, G)
        v = F.normalize(self.visual(obj_feat), dim=-1)  # (B, O, G)
        logits = self.logit_scale.clamp(max=self.scale_max).exp() * (t @ v.transpose(1, 2))  # (B, P, O)
        if self.position is not None:
            if obj_geom is None:
                raise ValueError("grounding_position needs obj_geom (B, O, 6): the objects' positions and boxes")
            logits = logits + t @ self.position(obj_geom).transpose(1, 2)  # (B, P, O)
        mask = obj_mask[:, None, :]
        return masked_logits(logits, mask), masked_softmax(logits, mask)


def exclude_subject(logits: Tensor, belief: Tensor, obj_mask: Tensor) -> tuple[Tensor, Tensor]:
    r"""The moved object is not its own reference: each slot's logits get
    :math:`\log(1 - b^\text{subj}_m)`, so an object the subject grounds drops out of the slots'
    beliefs (the subject's belief is detached: this only reads it). Applied in eval mode only
    (``eval_exclude_subject``): trained with it, models did worse (docs/model.md).

    Shapes:
        logits, belief (B, 1 + N, O) with the subject first, obj_mask (B, O) -> the same.
    """
    keep = torch.log1p(-belief[:, :1].detach().clamp(max=1 - 1e-4))  # (B, 1, O)
    slots = masked_logits(logits[:, 1:] + keep, obj_mask[:, None, :])  # (B, N, O)
    slot_belief = masked_softmax(slots, obj_mask[:, None, :])
    return torch.cat([logits[:, :1], slots], dim=1), torch.cat([belief[:, :1], slot_belief], dim=1)


def close_duplicate_slots(gate: Tensor, belief: Tensor) -> Tensor:
    r"""A slot that grounds what a surer slot grounds reads that reference a second time: its gate
    closes in proportion to the overlap,

    .. math::
        g'_n = g_n \prod_{m \succ n} \big(1 - g_m \min(1, \langle b_m, b_n\rangle / \lVert b_n\rVert^2)\big)

    with :math:`m \succ n` when slot m's gate is higher (of equal gates, the lower index). Two
    open slots on one object otherwise put two relations on it, one of them usually another
    reference's. Applied in eval mode only (``eval_close_duplicates``), like
    :func:`exclude_subject`; it has no parameters.

    Shapes:
        gate (B, N), belief (B, N, O) -> (B, N).
    """
    N = gate.shape[1]
    overlap = (belief @ belief.transpose(1, 2)) / (belief.pow(2).sum(dim=-1)[:, None, :] + 1e-8)  # (B, M, N)
    index = torch.arange(N, device=gate.device)
    higher = gate[:, :, None] > gate[:, None, :]  # (B, M, N): slot m's gate above slot n's
    tied_before = (gate[:, :, None] == gate[:, None, :]) & (index[:, None] < index[None, :])
    keep = 1 - (higher | tied_before) * gate[:, :, None] * overlap.clamp(max=1)  # (B, M, N)
    return gate * keep.prod(dim=1)
