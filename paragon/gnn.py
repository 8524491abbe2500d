"""The particle mean-field GNN (paper, "Relational Reasoning in Mean-field GNN") and soft
resampling: K joint hypotheses of the target's placement, passed messages along the relations
the parser found and reweighed by the observations and the factors (``paragon.factors``).

Notation: B batch, N slots (context nodes), V = N + 1 nodes (node 0 is the target), O objects,
K particles, D particle dim, Dw word dim.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from paragon.configuration_paragon import ParagonConfig
from paragon.factors import BetweenFactor, FactorInputs, FreeSpaceFactor, RelationFactor, TargetFactor
from paragon.layers import mlp


def soft_resample(log_w: Tensor, alpha: float, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    r"""Soft resampling (Ma et al., 2020) of each row of K particles.

    Ancestors are drawn from :math:`q_k = \alpha w_k + (1 - \alpha)/K`; the new weights are the
    importance weights :math:`w'_k = w_{a_k} / q_{a_k}`, normalised. For :math:`\alpha < 1` they
    depend on :math:`w` differentiably; :math:`\alpha = 1` is ordinary resampling (uniform new
    weights, no gradient through them).

    Shapes:
        log_w (R, K) log-normalised -> ancestors (R, K) long, new log-weights (R, K).
    """
    K = log_w.shape[-1]
    log_alpha = math.log(alpha) if alpha > 0 else -math.inf
    log_rest = math.log((1 - alpha) / K) if alpha < 1 else -math.inf
    log_q = torch.logaddexp(log_w + log_alpha, torch.full_like(log_w, log_rest))  # (R, K)
    ancestors = torch.multinomial(log_q.detach().exp(), K, replacement=True, generator=generator)
    new_log_w = log_w.gather(-1, ancestors) - log_q.gather(-1, ancestors)
    return ancestors, torch.log_softmax(new_log_w, dim=-1)


class ParticleGNN(nn.Module):
    r"""Particle mean-field GNN over the target node (0) and the N context nodes (paper,
    "Relational Reasoning in Mean-field GNN").

    Graph: edges join the target and each context node n both ways, with features from the
    relation embedding :math:`r_n` through :math:`f_e` (context -> target) or a separate
    :math:`f_{e'}` (target -> context). Each node carries K particles :math:`h_{i,k}`,
    :math:`h^0 \sim \mathcal{N}(0, 0.2^2 I)`; particle k of every node forms one joint hypothesis
    with log-weight :math:`\ell_k`, and messages pass between the particles of the same k.

    Observations: the paper's deepset message :math:`f_\phi(\sum_m b^n_m f_\text{pos}(y_m))` is
    the expectation of :math:`f_\phi(f_\text{pos}(y_m))` under the belief :math:`b^n`; here each
    context particle also carries one sample of it: object :math:`m_{n,k} \sim q_n = \alpha b^n +
    (1 - \alpha)\,\mathcal{U}(\text{objects})` with importance weight :math:`b^n_{m}/q_{n,m}` in
    :math:`\ell^0` (beliefs get gradients through it for :math:`\alpha < 1`, as in soft
    resampling), and :math:`o_{n,k} = f_\phi(f_\text{pos}(y_{m_{n,k}})) +
    f_\phi(\sum_m b^n_m f_\text{pos}(y_m))`. Referentially ambiguous phrases (two matching
    objects) thus give particles on both objects: the per-node average alone cannot represent two
    modes (measured: docs/model.md); the expectation term keeps the paper's dense gradient path
    to the beliefs. :math:`y_m` = (centre on the table, pixel box). The target has no
    observation factor in the paper's CRF; a learned vector stands in.
    With K = 1 (no particles) the observation is the paper's expectation and :math:`h^0 = 0`:
    the deterministic mean-field GNN.

    Each of the T iterations of the one shared layer:

    .. math::
        m_{ji,k} &= \mathrm{ReLU}(W_\psi h_{j,k} + e_{ji}) && \text{messages} \\
        h_{i,k} &\leftarrow h_{i,k}
            + f_u\big(\mathrm{LN}(h_{i,k}),\; W_a(\textstyle\sum_{j\in N(i)} m_{ji,k} + o_{i,k})\big)
            && \text{sum aggregation, node update} \\
        \ell_k &\leftarrow \log\mathrm{softmax}_k\big(\ell_k + \textstyle\sum_i g(h_{i,k}, o_{i,k})\big)
            && \text{observation-based reweighting} \\
        (h, \ell) &\leftarrow \mathrm{SoftResample}_\alpha(h, \ell) && \text{joint: same ancestors for every node}

    and finally :math:`x_k = \tanh(\operatorname{atanh}(a_k) + W h'_{0,k})`, :math:`w^*_k =
    \exp \ell'_k`, where the anchor :math:`a_k` is 0 (the paper's decoder) or, with
    ``anchored_decoder``, the gate-weighted mean of particle k's observed object positions: the
    decoder then learns an offset from the references rather than an absolute place
    (docs/model.md, "Anchored decoder"). The weights then get the target's factors
    (``paragon.factors``: the free-space factor, the :class:`RelationFactor` of each context node
    and the :class:`BetweenFactor` of pairs of them, each a :class:`TargetFactor` the GNN sums
    the log-potentials of), and with ``free_space_sampling`` evaluation draws its placements
    around the particles (:meth:`sample_free_space`).

    Shapes:
        relation_emb (B, N, Dw), object_belief (B, N, O), obj_pos (B, O, 2), obj_box (B, O, 4),
        obj_mask (B, O) -> particles (B, K, 2), log_weights (B, K). ``h0`` (B, V, K, D) replaces
        the random initial particles (tests use it); ``generator`` drives every random draw.
        ``slot_weight`` (B, N) in [0, 1], when given, scales each context node's message to the
        target and its reweighting score: how much slot n is a real reference (docs/model.md,
        "Slot gating"); None weighs every slot 1, as in the paper. ``subject_belief`` (B, O) is
        the moved object's grounding, read by the free-space factor (``free_space``), which also
        reads ``obj_radius`` (B, O) and ``bounds`` (B, 4) in table metres. ``between_share``
        (B, N), with ``between_factor``: the share of slot n's gate that names "between", which
        :class:`BetweenFactor` weighs and :class:`RelationFactor` leaves out.
    """

    def __init__(self, config: ParagonConfig):
        super().__init__()
        D = config.particle_dim
        self.iters, self.init_std = config.gnn_iters, config.particle_init_std
        self.k_train, self.k_eval = config.effective_particles, config.effective_eval_particles
        self.resampling = config.resampling
        self.anchored = config.anchored_decoder
        self.pos = mlp(6, D, D)
        self.obs = mlp(D, D, D)
        self.target_obs = nn.Parameter(torch.empty(D))
        self.edge_fwd = nn.Sequential(nn.LayerNorm(config.word_dim), mlp(config.word_dim, D, D))
        self.edge_rev = nn.Sequential(nn.LayerNorm(config.word_dim), mlp(config.word_dim, D, D))
        # Each network's first layer is split into a per-particle part and a part computed once
        # outside the loop (edges and observations do not change over iterations). The message
        # network's output layer is folded into the update's input layer: two consecutive linear
        # maps are one, and the sum over neighbours commutes with it.
        self.msg_h = nn.Linear(D, D)
        self.upd_norm, self.upd_h, self.upd_in = nn.LayerNorm(D), nn.Linear(D, D), nn.Linear(D, D, bias=False)
        self.upd_out = nn.Linear(D, D)
        self.score_h, self.score_o, self.score_out = nn.Linear(D, D), nn.Linear(D, D, bias=False), nn.Linear(D, 1)
        self.decoder = nn.Linear(D, 2)
        # The target's factors, in the order their log-potentials are summed (paragon.factors).
        self.free_space = FreeSpaceFactor(config) if config.free_space else None
        self.relation = RelationFactor(config.word_dim, D) if config.relation_factor else None
        self.between = BetweenFactor(D) if config.between_factor else None
        self.sampling_std = config.free_space_sampling
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """The target's stand-in observation (from ``generator`` when given)."""
        nn.init.normal_(self.target_obs, std=0.02, generator=generator)

    @property
    def K(self) -> int:
        """Particles per node: ``num_particles`` in training, ``eval_particles`` in eval mode.
        Every network acts on each particle alone, so a model trained with few particles can
        infer with more (a finer approximation of the same posterior)."""
        return self.k_train if self.training else self.k_eval

    def sample_free_space(
        self,
        particles: Tensor,
        log_w: Tensor,
        seen: Tensor,
        phi: Callable[[Tensor, Tensor], Tensor],
        generator: torch.Generator | None,
    ) -> tuple[Tensor, Tensor]:
        r"""At evaluation, K placements importance-sampled from the particles' kernel mixture
        restricted to free space (docs/model.md, "Free-space sampling"):

        .. math::
            \tilde x_j \sim \textstyle\sum_k w_k\, \mathcal{N}(x_k, s^2 I), \qquad
            \tilde w_j \propto \exp \phi(\tilde x_j)

        with :math:`s` ``free_space_sampling`` and :math:`\phi` the target's factors (free space,
        and with ``relation_factor`` the relations to the references that draw j's particle
        observed). The mixture is the proposal, so the factors alone are each draw's importance
        weight. The decoded particles only reweigh: a mode that sits on an object keeps its weight
        there, whereas draws around it reach the free space beside it.

        Shapes:
            particles (B, K, 2), log_w (B, K), seen (B, N, K, 2), phi maps ((B, K, 2), (B, N, K, 2))
            -> (B, K) -> ((B, K, 2), (B, K)).
        """
        B, K, _ = particles.shape
        picks = torch.multinomial(log_w.exp(), K, replacement=True, generator=generator)  # (B, K)
        centre = particles.gather(1, picks[..., None].expand(B, K, 2))  # (B, K, 2)
        noise = torch.randn(B, K, 2, generator=generator, device=particles.device, dtype=particles.dtype)
        x = (centre + self.sampling_std * noise).clamp(-0.999, 0.999)  # (B, K, 2) in the square
        return x, torch.log_softmax(phi(x, gather_particles(seen, picks)), dim=-1)

    def factors(self) -> list[TargetFactor]:
        """The target's factors that weigh placements now (the free-space factor may be off in
        eval mode, ``eval_free_space``), in a fixed order."""
        return [f for f in (self.free_space, self.relation, self.between) if f is not None and f.active]

    def decode(self, h_target: Tensor, anchor: Tensor) -> Tensor:
        """Placements (B, K, 2) in the normalised square from the target's particles (B, K, D)."""
        return torch.tanh(torch.atanh(anchor) + self.decoder(h_target))

    def anchor(self, seen: Tensor, gate: Tensor) -> Tensor:
        """Where each particle's offset starts from (B, K, 2): the gate-weighted mean of its
        observed reference positions with ``anchored_decoder``, else the centre (the paper)."""
        if not self.anchored:
            return seen.new_zeros(seen.shape[0], seen.shape[2], 2)
        w = gate[..., None, None]  # (B, N, 1, 1)
        mean = (w * seen).sum(dim=1) / w.sum(dim=1).clamp(min=1e-6)  # (B, K, 2)
        return mean.clamp(-0.999, 0.999)  # atanh stays finite

    def observations(
        self,
        object_belief: Tensor,
        obj_pos: Tensor,
        obj_box: Tensor,
        obj_mask: Tensor,
        alpha: float,
        generator: torch.Generator | None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Per-particle observations (B, V, K, D), each context node's importance log-weights of
        its sampled objects (B, N, K), and the observed objects' positions (B, N, K, 2): the
        sampled object's, or with K = 1 the belief-weighted mean."""
        B, N, n_obj = object_belief.shape
        K = self.K
        enc = self.pos(torch.cat([obj_pos, obj_box], dim=-1)) * obj_mask[..., None]  # (B, O, D)
        if K == 1:
            context = self.obs(object_belief @ enc)[:, :, None]  # (B, N, 1, D): the expectation
            log_iw = object_belief.new_zeros(B, N, 1)
            seen = (object_belief @ obj_pos)[:, :, None]  # (B, N, 1, 2)
        else:
            uniform = obj_mask[:, None, :] / obj_mask.sum(dim=-1).clamp(min=1)[:, None, None]  # (B, 1, O)
            q = alpha * object_belief + (1 - alpha) * uniform  # (B, N, O)
            picks = torch.multinomial(q.detach().reshape(B * N, n_obj), K, replacement=True, generator=generator)
            picks = picks.reshape(B, N * K)  # (B, N*K) object index of each context particle
            tiny = torch.finfo(q.dtype).tiny
            log_ratio = (object_belief.clamp(min=tiny).log() - q.clamp(min=tiny).log()).reshape(B, N * n_obj)
            offsets = (torch.arange(N, device=picks.device) * n_obj).repeat_interleave(K)  # (N*K,)
            log_iw = log_ratio.gather(1, picks + offsets).reshape(B, N, K)  # (B, N, K)
            sampled = enc.gather(1, picks[..., None].expand(-1, -1, enc.shape[-1])).reshape(B, N, K, -1)
            context = self.obs(sampled) + self.obs(object_belief @ enc)[:, :, None]  # (B, N, K, D)
            seen = obj_pos.gather(1, picks[..., None].expand(-1, -1, 2)).reshape(B, N, K, 2)
        target = self.target_obs.expand(B, 1, K, -1)  # (B, 1, K, D)
        return torch.cat([target, context.expand(B, N, K, -1)], dim=1), log_iw, seen

    def forward(
        self,
        relation_emb: Tensor,
        object_belief: Tensor,
        obj_pos: Tensor,
        obj_box: Tensor,
        obj_mask: Tensor,
        alpha: float,
        generator: torch.Generator | None = None,
        h0: Tensor | None = None,
        slot_weight: Tensor | None = None,
        subject_belief: Tensor | None = None,
        obj_radius: Tensor | None = None,
        bounds: Tensor | None = None,
        between_share: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        B, N = relation_emb.shape[:2]
        gate = relation_emb.new_ones(B, N) if slot_weight is None else slot_weight  # (B, N)
        if self.between is not None and between_share is None:
            raise ValueError("between_factor needs between_share (B, N), which the relation head gives")
        V, K, D = N + 1, self.K, self.msg_h.in_features
        obs, log_iw, seen = self.observations(object_belief, obj_pos, obj_box, obj_mask, alpha, generator)
        anchor = self.anchor(seen, gate)  # (B, K, 2)
        log_w = torch.log_softmax((log_iw * gate[..., None]).sum(dim=1), dim=-1)  # (B, K)
        upd_obs, score_obs = self.upd_in(obs), self.score_o(obs)  # (B, V, K, D)
        e_fwd, e_rev = self.edge_fwd(relation_emb)[:, :, None], self.edge_rev(relation_emb)[:, :, None]  # (B, N, 1, D)
        if h0 is not None:
            h = h0
        elif K == 1:
            h = relation_emb.new_zeros(B, V, K, D)
        else:
            h = self.init_std * torch.randn(B, V, K, D, generator=generator, device=obs.device, dtype=obs.dtype)
        for _ in range(self.iters):
            hm = self.msg_h(h)  # (B, V, K, D)
            to_target = (F.relu(hm[:, 1:] + e_fwd) * gate[:, :, None, None]).sum(dim=1, keepdim=True)  # (B, 1, K, D)
            to_context = F.relu(hm[:, :1] + e_rev)  # (B, N, K, D) target -> each context node
            agg = torch.cat([to_target, to_context], dim=1)  # (B, V, K, D)
            h = h + self.upd_out(F.relu(self.upd_h(self.upd_norm(h)) + self.upd_in(agg) + upd_obs))
            score = self.score_out(F.relu(self.score_h(h) + score_obs)).squeeze(-1)  # (B, V, K)
            score = score[:, :1] + (score[:, 1:] * gate[:, :, None]).sum(dim=1, keepdim=True)  # (B, 1, K)
            log_w = torch.log_softmax(log_w + score[:, 0], dim=-1)  # (B, K)
            if self.resampling and K > 1:
                ancestors, log_w = soft_resample(log_w, alpha, generator)  # (B, K)
                h, upd_obs, score_obs, seen = (gather_particles(x, ancestors) for x in (h, upd_obs, score_obs, seen))
                anchor = anchor.gather(1, ancestors[..., None].expand(-1, -1, 2))
        particles = self.decode(h[:, 0], anchor)  # (B, K, 2)
        if self.free_space is not None and (obj_radius is None or bounds is None or subject_belief is None):
            raise ValueError(
                "free_space needs subject_belief (B, O), and obj_radius (B, O) and bounds (B, 4) from the batch"
            )
        scene = FactorInputs(
            relation_emb, gate, between_share if self.between is not None else None,
            obj_pos, obj_radius, obj_mask.float(), subject_belief, bounds,
        )  # fmt: skip
        factors = self.factors()

        def phi(x: Tensor, seen: Tensor) -> Tensor:
            """The target's factors (B, K) at placements x (B, K, 2) whose references stand at seen (B, N, K, 2)."""
            out = x.new_zeros(x.shape[:2])
            for factor in factors:
                out = out + factor.log_potential(x, seen, scene)
            return out

        if factors:
            log_w = torch.log_softmax(log_w + phi(particles, seen), dim=-1)
            if self.sampling_std and not self.training:
                particles, log_w = self.sample_free_space(particles, log_w, seen, phi, generator)
        return particles, log_w


def gather_particles(x: Tensor, ancestors: Tensor) -> Tensor:
    """Particles ``x`` (B, V, K, D) reindexed by ``ancestors`` (B, K), the same for every node
    (V may be any node count, D any feature width)."""
    B, V, K, D = x.shape
    # Row copies by flat index: the same values as ``gather`` along K, several times faster on CPU.
    rows = torch.arange(B * V, device=x.device).view(B, V, 1) * K + ancestors[:, None, :]  # (B, V, K)
    return x.reshape(B * V * K, D).index_select(0, rows.reshape(-1)).view(B, V, K, D)
