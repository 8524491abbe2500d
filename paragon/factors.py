"""The target's factors: log-potentials on the placement that reweigh the GNN's particles.

Each factor is a :class:`TargetFactor`: ``log_potential(x, seen, scene)`` scores placements
``x`` (B, K, 2) whose references (the objects particle k observes in each context node) stand at
``seen`` (B, N, K, 2), reading what else it needs from :class:`FactorInputs`; the GNN sums the
factors that are on (``ParticleGNN.factors``). Placements are detached in every factor: they
reweigh, they never move a particle. Three factors, all ours (docs/model.md):

- :class:`FreeSpaceFactor`: the placement is on the table and clear of every other object (no
  parameters; the generator's rule, with soft edges);
- :class:`RelationFactor`: each reference's offset stands in the slot's relation (learnt);
- :class:`BetweenFactor`: the placement lies between the references of two slots that both
  name "between" (learnt).

Notation: B batch, N slots, O objects, K particles, D particle dim, Dw word dim.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from paragon.configuration_paragon import ParagonConfig
from paragon_data.model_interface import COLLISION_CLEARANCE, RELATIONS


@dataclass
class FactorInputs:
    """What the target's factors read of the scene and the parse, beside the placements."""

    relation_emb: Tensor  # (B, N, Dw) each slot's relation phrase
    gate: Tensor  # (B, N) how much each slot is a real reference
    between_share: Tensor | None  # (B, N) the share of the gate naming "between" (with the between factor)
    obj_pos: Tensor  # (B, O, 2) normalised
    obj_radius: Tensor | None  # (B, O) table metres
    obj_mask: Tensor  # (B, O) float
    subject_belief: Tensor | None  # (B, O) the moved object's grounding
    bounds: Tensor | None  # (B, 4) workspace bounds, table metres

    def examples(self, index: slice) -> FactorInputs:
        """The same inputs for some of the examples (every field is per example)."""
        return FactorInputs(*(None if (v := getattr(self, f.name)) is None else v[index] for f in fields(self)))


class TargetFactor(nn.Module):
    """A log-potential on the target's placements (the interface the GNN loops over)."""

    # Whether it runs a network on every particle (and slot): evaluation then runs all but its
    # one-wide output layer on blocks of examples, whose tensors stay in cache (``hidden``,
    # ``from_hidden``; ``paragon.gnn.log_potential_blocked``).
    per_particle_network = False

    @property
    def active(self) -> bool:
        """Whether the factor weighs placements in the current mode."""
        return True

    def log_potential(self, x: Tensor, seen: Tensor, scene: FactorInputs) -> Tensor:
        """(B, K) at placements x (B, K, 2), references at seen (B, N, K, 2)."""
        raise NotImplementedError

    def hidden(self, x: Tensor, seen: Tensor, scene: FactorInputs) -> Tensor:
        """With ``per_particle_network``: its network's last hidden layer (B, R, K, D), R rows per particle."""
        raise NotImplementedError

    def from_hidden(self, hidden: Tensor, scene: FactorInputs) -> Tensor:
        """With ``per_particle_network``: ``log_potential`` (B, K) from ``hidden``'s output."""
        raise NotImplementedError


class FreeSpaceFactor(TargetFactor):
    r"""The placement lies in free space on the table: the target node's observation factor,
    which the paper's CRF leaves out (docs/model.md, "Free-space factor"; ours).

    .. math::
        \phi_k = \sum_m (1 - b^\text{subj}_m)\,\log\sigma\big((\lVert x_k - y_m\rVert
            - r_m - r_\text{subj} - c)/\tau\big) + \log\sigma\big((\min_a (1 - |x_{k,a}|)
            \tfrac{w_a}{2} - r_\text{subj})/\tau\big)

    in table metres: :math:`r_m` object m's footprint radius, :math:`r_\text{subj}` the moved
    object's (belief-weighted), :math:`c` the generator's clearance (``COLLISION_CLEARANCE``, the
    one success demands), :math:`w_a` the workspace width along axis a, :math:`\tau`
    ``free_space_temperature`` (in eval mode ``free_space_eval_temperature`` when set: sharper
    edges, closer to the hard rule). It only reweighs: the placements are detached, so the
    likelihood cannot move an unwanted particle into an object to silence it. With
    ``eval_free_space`` off it is off in eval mode (an ablation).

    Shapes:
        x (B, K, 2), obj_pos (B, O, 2), obj_radius (B, O), obj_mask (B, O), subject (B, O),
        bounds (B, 4) -> (B, K).
    """

    def __init__(self, config: ParagonConfig):
        super().__init__()
        self.taus = (config.free_space_temperature, config.free_space_eval_temperature or config.free_space_temperature)
        self.at_eval = config.eval_free_space

    @property
    def active(self) -> bool:
        return self.training or self.at_eval

    def forward(
        self, x: Tensor, obj_pos: Tensor, obj_radius: Tensor, obj_mask: Tensor, subject: Tensor, bounds: Tensor
    ) -> Tensor:
        x = x.detach()
        half = (bounds[:, 1::2] - bounds[:, 0::2]) / 2  # (B, 2) metres per normalised unit
        gap = ((x[:, :, None] - obj_pos[:, None]) * half[:, None, None]).norm(dim=-1)  # (B, K, O)
        r_subject = (subject * obj_radius).sum(dim=-1)[:, None]  # (B, 1)
        clear = gap - obj_radius[:, None] - r_subject[..., None] - COLLISION_CLEARANCE  # (B, K, O)
        others = (1 - subject) * obj_mask  # (B, O)
        tau = self.taus[0] if self.training else self.taus[1]
        on_objects = (F.logsigmoid(clear / tau) * others[:, None]).sum(dim=-1)  # (B, K)
        inside = ((1 - x.abs()) * half[:, None]).min(dim=-1).values - r_subject  # (B, K)
        return on_objects + F.logsigmoid(inside / tau)

    def log_potential(self, x: Tensor, seen: Tensor, scene: FactorInputs) -> Tensor:
        return self(x, scene.obj_pos, scene.obj_radius, scene.obj_mask, scene.subject_belief, scene.bounds)


class RelationFactor(TargetFactor):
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

    per_particle_network = True

    def __init__(self, word_dim: int, dim: int):
        super().__init__()
        self.offset = nn.Linear(3, dim)
        self.relation = nn.Sequential(nn.LayerNorm(word_dim), nn.Linear(word_dim, dim, bias=False))
        self.out = nn.Sequential(nn.ReLU(), nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 1))

    def logits(self, offsets: Tensor, relation_emb: Tensor) -> Tensor:
        """s (B, N, P) for offsets (B, N, P, 2) of P points from node n's object, relations (B, N, Dw)."""
        return self.out[-1](self.hidden_at(offsets, relation_emb)).squeeze(-1)

    def hidden_at(self, offsets: Tensor, relation_emb: Tensor) -> Tensor:
        """The last hidden layer (B, N, P, D) of :meth:`logits`."""
        d = torch.cat([offsets, offsets.norm(dim=-1, keepdim=True)], dim=-1)  # (B, N, P, 3)
        return self.out[:-1](self.offset(d) + self.relation(relation_emb)[:, :, None])

    def weighed(self, hidden: Tensor, gate: Tensor) -> Tensor:
        """(B, K): the gated log-sigmoid of the logits out of ``hidden`` (B, N, K, D), summed over slots."""
        s = self.out[-1](hidden).squeeze(-1)  # (B, N, K)
        return (F.logsigmoid(s) * gate[..., None]).sum(dim=1)

    def forward(self, x: Tensor, seen: Tensor, relation_emb: Tensor, gate: Tensor) -> Tensor:
        return self.weighed(self.hidden_at(x.detach()[:, None] - seen, relation_emb), gate)

    @staticmethod
    def slot_weights(scene: FactorInputs) -> Tensor:
        """Each slot's gate (B, N), less the share of it that names "between" (a relation of two
        objects, :class:`BetweenFactor`'s) when that factor is on."""
        return scene.gate if scene.between_share is None else scene.gate * (1 - scene.between_share)

    def log_potential(self, x: Tensor, seen: Tensor, scene: FactorInputs) -> Tensor:
        return self(x, seen, scene.relation_emb, self.slot_weights(scene))

    def hidden(self, x: Tensor, seen: Tensor, scene: FactorInputs) -> Tensor:
        return self.hidden_at(x.detach()[:, None] - seen, scene.relation_emb)  # (B, N, K, D)

    def from_hidden(self, hidden: Tensor, scene: FactorInputs) -> Tensor:
        return self.weighed(hidden, self.slot_weights(scene))


BETWEEN = RELATIONS.index("between")


BETWEEN_FEATURES = 4


BETWEEN_REACH = 4.0  # the pair-frame coordinates are clipped here (two slots on one object have no segment)


class BetweenFactor(TargetFactor):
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

    per_particle_network = True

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
        return self.net[-1](self.hidden_at(x, a, b)).squeeze(-1)

    def hidden_at(self, x: Tensor, a: Tensor, b: Tensor) -> Tensor:
        """The last hidden layer (..., D) of :meth:`logits`."""
        return self.net[:-1](self.features(x, a, b))

    def target_logits(self, points: Tensor, ends: Tensor) -> Tensor:
        """s (B, P) at ``between_points`` (B, P, 2) for ``between_ends`` (B, 2, 2): what ``J_between`` reads."""
        return self.logits(points, ends[:, :1], ends[:, 1:])

    def forward(self, x: Tensor, seen: Tensor, weight: Tensor) -> Tensor:
        return self.weighed(self.pair_hidden(x, seen), weight)

    def pair_hidden(self, x: Tensor, seen: Tensor) -> Tensor:
        """The last hidden layer (B, P, K, D) for every pair n < m of the N nodes."""
        n, m = torch.triu_indices(seen.shape[1], seen.shape[1], offset=1, device=seen.device)  # (P,) each
        return self.hidden_at(x.detach()[:, None], seen[:, n], seen[:, m])

    def weighed(self, hidden: Tensor, weight: Tensor) -> Tensor:
        """(B, K): each pair's log-sigmoid of the logits out of ``hidden`` (B, P, K, D) weighed by
        its two slots' ``weight`` (B, N), summed over pairs."""
        n, m = torch.triu_indices(weight.shape[1], weight.shape[1], offset=1, device=weight.device)  # (P,) each
        s = self.net[-1](hidden).squeeze(-1)  # (B, P, K)
        return (F.logsigmoid(s) * (weight[:, n] * weight[:, m])[..., None]).sum(dim=1)

    def log_potential(self, x: Tensor, seen: Tensor, scene: FactorInputs) -> Tensor:
        return self(x, seen, scene.gate * scene.between_share)

    def hidden(self, x: Tensor, seen: Tensor, scene: FactorInputs) -> Tensor:
        return self.pair_hidden(x, seen)

    def from_hidden(self, hidden: Tensor, scene: FactorInputs) -> Tensor:
        return self.weighed(hidden, scene.gate * scene.between_share)
