"""The learnt factors on the target's placement besides the particles' own scores: the relation
factor (each reference's offset, one relation of one object) and the between factor (pairs of
slots that both name "between"). The free-space factor has no parameters and lives with the
GNN (``ParticleGNN.free_space``).

Notation: B batch, N slots, K particles, D particle dim, Dw word dim.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from paragon_data.model_interface import RELATIONS


class RelationFactor(nn.Module):
    r"""The pairwise factor between the target and each context node, on their geometry: how
    well placement :math:`x_k` stands in relation :math:`r_n` to the object :math:`y_{n,k}` that
    particle k observes in node n (docs/model.md, "Relation factor"; ours):

    .. math::
        \log \psi_k = \textstyle\sum_n g_n\, \log\sigma(s_{n,k}), \qquad
        s_{n,k} = w^\top \mathrm{ReLU}\big(W_2\, \mathrm{ReLU}(W_d d_{n,k} + W_r \mathrm{LN}(r_n))\big)

    with :math:`d_{n,k} = [x_k - y_{n,k},\; \lVert x_k - y_{n,k}\rVert]` (normalised
    coordinates) and :math:`g_n` the slot gate. A composition
    ("left of the mug and in front of the bowl") is then a product of one soft indicator per
    relation, which the particle weights carry; the GNN's latent score has to learn that
    intersection through its messages. The placements are detached: the factor reweighs, it
    does not move particles. It learns from the placement likelihood and, with
    ``relation_factor_weight``, from the relation module's verdicts (``paragon.losses.factor_bce``),
    which it needs: from the likelihood alone it gained nothing (docs/experiments/training-log.md, "q15").

    Shapes:
        x (B, K, 2), seen (B, N, K, 2), relation_emb (B, N, Dw), gate (B, N) -> (B, K).
    """

    def __init__(self, word_dim: int, dim: int):
        super().__init__()
        self.offset = nn.Linear(3, dim)
        self.relation = nn.Sequential(nn.LayerNorm(word_dim), nn.Linear(word_dim, dim, bias=False))
        self.out = nn.Sequential(nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 1))

    def logits(self, offsets: Tensor, relation_emb: Tensor) -> Tensor:
        """s (B, N, P) for offsets (B, N, P, 2) of P points from node n's object, relations (B, N, Dw)."""
        d = torch.cat([offsets, offsets.norm(dim=-1, keepdim=True)], dim=-1)  # (B, N, P, 3)
        return self.out(self.offset(d) + self.relation(relation_emb)[:, :, None]).squeeze(-1)

    def forward(self, x: Tensor, seen: Tensor, relation_emb: Tensor, gate: Tensor) -> Tensor:
        s = self.logits(x.detach()[:, None] - seen, relation_emb)  # (B, N, K)
        return (F.logsigmoid(s) * gate[..., None]).sum(dim=1)  # (B, K)


BETWEEN = RELATIONS.index("between")


BETWEEN_FEATURES = 4


BETWEEN_REACH = 4.0  # the pair-frame coordinates are clipped here (two slots on one object have no segment)


class BetweenFactor(nn.Module):
    r"""The factor of "between A and B" (docs/model.md, "Between factor"; ours): how well
    placement :math:`x_k` lies between the objects :math:`y_{n,k}` and :math:`y_{m,k}` that
    particle k observes in two context nodes, for every pair n < m of nodes that both name
    "between":

    .. math::
        \log \psi_k = \textstyle\sum_{n<m} \beta_n \beta_m\, \log\sigma(s_{nm,k}), \qquad
        s_{nm,k} = \mathrm{MLP}\big(|u_{nm,k}|,\; v_{nm,k},\; \ell_{nm,k},\; \max_{e \in \{n,m\}}
        \lVert x_k - y_{e,k}\rVert\big)

    with :math:`u, v` the placement's coordinates along and across the segment from its midpoint
    in units of its half length :math:`\ell` (normalised units), and :math:`\beta_n` the mass
    slot n's relation head puts on "between" (gate included). The features are symmetric in the
    two ends, as the relation is. :class:`RelationFactor` sees one object per slot, so it cannot
    express a relation of two; without this factor "between" was the weakest relation
    (docs/experiments/training-log.md, "q20"). It learns the shape from the relation module's verdicts
    (``paragon.losses.between_bce``) and reweighs only: the placements are detached.

    Shapes:
        x (B, K, 2), seen (B, N, K, 2), weight (B, N) -> (B, K).
    """

    def __init__(self, dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(BETWEEN_FEATURES, dim), nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 1)
        )

    @staticmethod
    def features(x: Tensor, a: Tensor, b: Tensor) -> Tensor:
        """(..., BETWEEN_FEATURES) of placements x between ends a and b, each (..., 2) (broadcast)."""
        x, a, b = torch.broadcast_tensors(x, a, b)
        half = (b - a) / 2
        length = half.norm(dim=-1, keepdim=True)  # (..., 1)
        unit = half / length.clamp(min=1e-6)
        rel = x - (a + b) / 2
        scale = length.clamp(min=1 / BETWEEN_REACH)
        along = ((rel * unit).sum(dim=-1, keepdim=True).abs() / scale).clamp(max=BETWEEN_REACH)
        across = ((rel[..., :1] * unit[..., 1:] - rel[..., 1:] * unit[..., :1]).abs() / scale).clamp(max=BETWEEN_REACH)
        far = torch.maximum((x - a).norm(dim=-1, keepdim=True), (x - b).norm(dim=-1, keepdim=True))
        return torch.cat([along, across, length, far], dim=-1)

    def logits(self, x: Tensor, a: Tensor, b: Tensor) -> Tensor:
        """s (...) for placements x between ends a and b, each (..., 2)."""
        return self.net(self.features(x, a, b)).squeeze(-1)

    def target_logits(self, points: Tensor, ends: Tensor) -> Tensor:
        """s (B, P) at ``between_points`` (B, P, 2) for ``between_ends`` (B, 2, 2): what ``J_between`` reads."""
        return self.logits(points, ends[:, :1], ends[:, 1:])

    def forward(self, x: Tensor, seen: Tensor, weight: Tensor) -> Tensor:
        n, m = torch.triu_indices(seen.shape[1], seen.shape[1], offset=1, device=seen.device)  # (P,) each
        s = self.logits(x.detach()[:, None], seen[:, n], seen[:, m])  # (B, P, K)
        return (F.logsigmoid(s) * (weight[:, n] * weight[:, m])[..., None]).sum(dim=1)  # (B, K)
