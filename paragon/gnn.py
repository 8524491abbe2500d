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

MIN_ROWS = 4  # a matrix product of fewer rows rounds differently (``through_rows``)
BLOCK_ROWS = 4096  # particle rows (examples x nodes x particles) per block of evaluation's GNN: ~1 MB at D = 64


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

    def reweigh(self, score: Tensor, gate: Tensor, log_w: Tensor) -> Tensor:
        """New log-weights (B, K): ``log_w`` plus the target's and the gated context nodes' scores (B, V, K)."""
        score = score[:, :1] + (score[:, 1:] * gate[:, :, None]).sum(dim=1, keepdim=True)  # (B, 1, K)
        return torch.log_softmax(log_w + score[:, 0], dim=-1)

    def iterate(
        self,
        h: Tensor,
        upd_obs: Tensor,
        score_obs: Tensor,
        e_fwd: Tensor,
        e_rev: Tensor,
        gate: Tensor,
        log_w: Tensor,
        seen: Tensor,
        anchor: Tensor,
        alpha: float,
        generator: torch.Generator | None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The T iterations of message passing, reweighting and resampling, differentiably.

        Shapes:
            h, upd_obs, score_obs (B, V, K, D), e_fwd, e_rev (B, N, 1, D), gate (B, N), log_w (B, K),
            seen (B, N, K, 2), anchor (B, K, 2) -> the target's particles (B, K, D), log_w, seen
            and anchor after the last resampling.
        """
        K = h.shape[2]
        for _ in range(self.iters):
            hm = self.msg_h(h)  # (B, V, K, D)
            to_target = (F.relu(hm[:, 1:] + e_fwd) * gate[:, :, None, None]).sum(dim=1, keepdim=True)  # (B, 1, K, D)
            to_context = F.relu(hm[:, :1] + e_rev)  # (B, N, K, D) target -> each context node
            agg = torch.cat([to_target, to_context], dim=1)  # (B, V, K, D)
            h = h + self.upd_out(F.relu(self.upd_h(self.upd_norm(h)) + self.upd_in(agg) + upd_obs))
            score = self.score_out(F.relu(self.score_h(h) + score_obs)).squeeze(-1)  # (B, V, K)
            log_w = self.reweigh(score, gate, log_w)  # (B, K)
            if self.resampling and K > 1:
                ancestors, log_w = soft_resample(log_w, alpha, generator)  # (B, K)
                h, upd_obs, score_obs, seen = (gather_particles(x, ancestors) for x in (h, upd_obs, score_obs, seen))
                anchor = anchor.gather(1, ancestors[..., None].expand(-1, -1, 2))
        return h[:, 0], log_w, seen, anchor

    def iterate_blocked(
        self,
        h: Tensor,
        obs_terms: tuple[Tensor, Tensor],
        obs_index: Tensor,
        e_fwd: Tensor,
        e_rev: Tensor,
        gate: Tensor,
        log_w: Tensor,
        seen: Tensor,
        anchor: Tensor,
        alpha: float,
        generator: torch.Generator | None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """:meth:`iterate` without autograd (evaluation), to the last bit, in less time.

        Resampling copies particles: after it, many joint particles of an example are the same
        (with ``alpha = 1`` about 37% of them after one resampling, more after each). Here each
        distinct one is computed once: the state is a list of distinct joint particles (U, V, D)
        and each particle's place in it (B, K). A joint particle's observation terms, ``seen``
        and anchor follow from its lineage (its particle before the first resampling). The
        arithmetic runs on blocks of ``BLOCK_ROWS`` rows (in cache) with in-place elementwise
        steps (:meth:`step_block`). The draws and the score's output layer stay on the whole
        batch as in :meth:`iterate`: the one-wide product may round a row differently with other
        rows beside it; every other product gives a row the same bits whatever the rows around
        it (``through_rows``; checked by the tests against :meth:`iterate`).

        Shapes:
            h (B, V, K, D), obs_terms: the update's and the score's observation rows (R, D) each,
            obs_index (B, V, K) each particle's row, then as :meth:`iterate`.
        """
        B, V, K, D = h.shape
        block = max(1, BLOCK_ROWS // V)  # joint particles per block
        h = h.permute(0, 2, 1, 3).reshape(B * K, V, D).contiguous()  # (U, V, D) distinct joint particles, U = B*K
        place = torch.arange(B * K, device=h.device).view(B, K)  # (B, K) each particle's row in h
        origin = torch.arange(B * K, device=h.device)  # (U,) each row's particle b*K + k before resampling
        obs_rows = obs_index.permute(0, 2, 1).reshape(B * K, V)  # (B*K, V) observation rows of each particle
        e_fwd, e_rev, gate = e_fwd[:, :, 0], e_rev[:, :, 0], gate[:, :, None]  # (B, N, D), (B, N, D), (B, N, 1)
        nodes = torch.arange(V, device=h.device)[None, :, None]  # (1, V, 1)
        for _ in range(self.iters):
            new_h, hidden = torch.empty_like(h), torch.empty_like(h)  # (U, V, D), contiguous as h
            example = origin.div(K, rounding_mode="floor")  # (U,)
            rows = obs_rows.index_select(0, origin)  # (U, V)
            for u in runs(len(h), block, -(-MIN_ROWS // V)):
                upd_obs, score_obs = (x.index_select(0, rows[u].reshape(-1)).view(-1, V, D) for x in obs_terms)
                of = example[u]
                edges = (e_fwd.index_select(0, of), e_rev.index_select(0, of), gate.index_select(0, of))
                self.step_block(h[u], upd_obs, score_obs, *edges, new_h[u], hidden[u])
            full = hidden.view(-1, D).index_select(0, (place[:, None] * V + nodes).reshape(-1))  # (B*V*K, D)
            log_w = self.reweigh(self.score_out(full).view(B, V, K), gate[..., 0], log_w)  # (B, K)
            h = new_h
            if self.resampling and K > 1:
                ancestors, log_w = soft_resample(log_w, alpha, generator)  # (B, K)
                kept, place = torch.unique(place.gather(1, ancestors), return_inverse=True)  # (U',), (B, K)
                if len(kept) * V < MIN_ROWS:  # a row copied again: every product keeps MIN_ROWS rows
                    kept = kept[torch.arange(-(-MIN_ROWS // V), device=kept.device) % len(kept)]
                h, origin = h.index_select(0, kept), origin.index_select(0, kept)
        lineage = origin[place] % K  # (B, K) each particle's particle before resampling
        seen = seen.gather(2, lineage[:, None, :, None].expand_as(seen))
        return h[:, 0][place], log_w, seen, anchor.gather(1, lineage[..., None].expand(-1, -1, 2))

    def step_block(
        self,
        h: Tensor,
        upd_obs: Tensor,
        score_obs: Tensor,
        e_fwd: Tensor,
        e_rev: Tensor,
        gate: Tensor,
        new_h: Tensor,
        hidden: Tensor,
    ) -> None:
        """One iteration's arithmetic for u joint particles, as :meth:`iterate` computes it for
        each (the same operations on the same operands, sums in the same order), without
        autograd: writes the updated particles into ``new_h`` and the score's hidden layer into
        ``hidden``.

        Shapes:
            h, upd_obs, score_obs, new_h, hidden (u, V, D) (the last two views of buffers),
            e_fwd, e_rev (u, N, D), gate (u, N, 1): the particle's example's.
        """
        hm = self.msg_h(h)  # (u, V, D)
        to_target = hm[:, 1:].add_(e_fwd).relu_().mul_(gate).sum(dim=1, keepdim=True)  # (u, 1, D)
        to_context = (hm[:, :1] + e_rev).relu_()  # (u, N, D) target -> each context node
        agg = torch.cat([to_target, to_context], dim=1)  # (u, V, D)
        z = self.upd_h(self.upd_norm(h))  # (u, V, D)
        z.view(-1, z.shape[-1]).addmm_(agg.view(-1, agg.shape[-1]), self.upd_in.weight.t())
        linear_into(self.upd_out, z.add_(upd_obs).relu_(), new_h).add_(h)
        linear_into(self.score_h, new_h, hidden).add_(score_obs).relu_()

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
        enc = self.object_encodings(obj_pos, obj_box, obj_mask)  # (B, O, D)
        if K == 1:
            context = self.obs(object_belief @ enc)[:, :, None]  # (B, N, 1, D): the expectation
            log_iw = object_belief.new_zeros(B, N, 1)
            seen = (object_belief @ obj_pos)[:, :, None]  # (B, N, 1, 2)
        else:
            picks, log_iw, seen = self.sample_objects(object_belief, obj_pos, obj_mask, alpha, generator)
            sampled = enc.gather(1, picks.reshape(B, N * K, 1).expand(-1, -1, enc.shape[-1])).reshape(B, N, K, -1)
            context = self.obs(sampled) + self.obs(object_belief @ enc)[:, :, None]  # (B, N, K, D)
        target = self.target_obs.expand(B, 1, K, -1)  # (B, 1, K, D)
        return torch.cat([target, context.expand(B, N, K, -1)], dim=1), log_iw, seen

    def observation_rows(
        self,
        object_belief: Tensor,
        obj_pos: Tensor,
        obj_box: Tensor,
        obj_mask: Tensor,
        alpha: float,
        generator: torch.Generator | None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """:meth:`observations` without autograd, as distinct rows (R, D) and each particle's row
        (B, V, K), then the same log-weights (B, N, K) and positions (B, N, K, 2): a context
        particle's observation depends only on its node and its sampled object, so each
        (node, object) row is computed once instead of once per particle, to the same bits."""
        B, N, n_obj = object_belief.shape
        K = self.K
        if K == 1:
            obs, log_iw, seen = self.observations(object_belief, obj_pos, obj_box, obj_mask, alpha, generator)
            index = torch.arange(B * (N + 1), device=obs.device).view(B, N + 1, 1)  # (B, V, 1)
            return obs.reshape(B * (N + 1), -1), index, log_iw, seen
        enc = self.object_encodings(obj_pos, obj_box, obj_mask)  # (B, O, D)
        picks, log_iw, seen = self.sample_objects(object_belief, obj_pos, obj_mask, alpha, generator)
        per_object = through_rows(self.obs, enc.reshape(B * n_obj, -1)).view(B, 1, n_obj, -1)  # (B, 1, O, D)
        table = per_object + self.obs(object_belief @ enc)[:, :, None]  # (B, N, O, D) each (node, object)
        rows = torch.cat([self.target_obs[None], table.reshape(B * N * n_obj, -1)])  # (1 + B*N*O, D)
        first = 1 + torch.arange(B * N, device=picks.device).view(B, N, 1) * n_obj  # (B, N, 1) each node's first row
        index = torch.cat([picks.new_zeros(B, 1, K), first + picks], dim=1)  # (B, V, K); row 0: the target's
        return rows, index, log_iw, seen

    def object_encodings(self, obj_pos: Tensor, obj_box: Tensor, obj_mask: Tensor) -> Tensor:
        r""":math:`f_\text{pos}(y_m)` of each object (B, O, D), zero for padding."""
        return self.pos(torch.cat([obj_pos, obj_box], dim=-1)) * obj_mask[..., None]

    def sample_objects(
        self, object_belief: Tensor, obj_pos: Tensor, obj_mask: Tensor, alpha: float, generator: torch.Generator | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Each context particle's observed object (B, N, K) drawn from :math:`q_n`, its importance
        log-weight (B, N, K) and its position (B, N, K, 2)."""
        B, N, n_obj = object_belief.shape
        K = self.K
        uniform = obj_mask[:, None, :] / obj_mask.sum(dim=-1).clamp(min=1)[:, None, None]  # (B, 1, O)
        q = alpha * object_belief + (1 - alpha) * uniform  # (B, N, O)
        picks = torch.multinomial(q.detach().reshape(B * N, n_obj), K, replacement=True, generator=generator)
        picks = picks.reshape(B, N * K)  # (B, N*K) object index of each context particle
        tiny = torch.finfo(q.dtype).tiny
        log_ratio = (object_belief.clamp(min=tiny).log() - q.clamp(min=tiny).log()).reshape(B, N * n_obj)
        offsets = (torch.arange(N, device=picks.device) * n_obj).repeat_interleave(K)  # (N*K,)
        log_iw = log_ratio.gather(1, picks + offsets).reshape(B, N, K)  # (B, N, K)
        seen = obj_pos.gather(1, picks[..., None].expand(-1, -1, 2)).reshape(B, N, K, 2)
        return picks.reshape(B, N, K), log_iw, seen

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
        differentiable = torch.is_grad_enabled()
        observe = self.observations if differentiable else self.observation_rows
        *obs, log_iw, seen = observe(object_belief, obj_pos, obj_box, obj_mask, alpha, generator)
        anchor = self.anchor(seen, gate)  # (B, K, 2)
        log_w = torch.log_softmax((log_iw * gate[..., None]).sum(dim=1), dim=-1)  # (B, K)
        e_fwd, e_rev = self.edge_fwd(relation_emb)[:, :, None], self.edge_rev(relation_emb)[:, :, None]  # (B, N, 1, D)
        if h0 is not None:
            h = h0
        elif K == 1:
            h = relation_emb.new_zeros(B, V, K, D)
        else:
            h = self.init_std * torch.randn(B, V, K, D, generator=generator, device=seen.device, dtype=seen.dtype)
        if differentiable:
            (obs,) = obs  # (B, V, K, D)
            state = (h, self.upd_in(obs), self.score_o(obs), e_fwd, e_rev, gate, log_w, seen, anchor)
            h_target, log_w, seen, anchor = self.iterate(*state, alpha, generator)
        else:
            rows, index = obs  # (R, D), (B, V, K)
            terms = (through_rows(self.upd_in, rows), through_rows(self.score_o, rows))  # (R, D) each
            state = (h, terms, index, e_fwd, e_rev, gate, log_w, seen, anchor)
            h_target, log_w, seen, anchor = self.iterate_blocked(*state, alpha, generator)
        particles = self.decode(h_target, anchor)  # (B, K, 2)
        if self.free_space is not None and (obj_radius is None or bounds is None or subject_belief is None):
            raise ValueError(
                "free_space needs subject_belief (B, O), and obj_radius (B, O) and bounds (B, 4) from the batch"
            )
        scene = FactorInputs(
            relation_emb, gate, between_share if self.between is not None else None,
            obj_pos, obj_radius, obj_mask.float(), subject_belief, bounds,
        )  # fmt: skip
        factors = self.factors()

        # Without autograd, the factors with a network on every particle run on blocks of examples.
        block = B if differentiable else max(1, BLOCK_ROWS // (V * K))  # examples

        def phi(x: Tensor, seen: Tensor) -> Tensor:
            """The target's factors (B, K) at placements x (B, K, 2) whose references stand at seen (B, N, K, 2)."""
            out = x.new_zeros(x.shape[:2])
            for factor in factors:
                blocks = block if factor.per_particle_network else B
                out = out + log_potential_blocked(factor, x, seen, scene, blocks)
            return out

        if factors:
            log_w = torch.log_softmax(log_w + phi(particles, seen), dim=-1)
            if self.sampling_std and not self.training:
                particles, log_w = self.sample_free_space(particles, log_w, seen, phi, generator)
        return particles, log_w


def log_potential_blocked(factor: TargetFactor, x: Tensor, seen: Tensor, scene: FactorInputs, block: int) -> Tensor:
    """``factor.log_potential`` (B, K) at placements x (B, K, 2), references at seen (B, N, K, 2),
    its network's hidden layers ``block`` examples at a time, with tensors that stay in cache: the
    same bits, since a factor works example by example and its one-wide output layer (whose
    rounding of a row may depend on the rows beside it) still runs on the whole batch."""
    parts = runs(x.shape[0], max(block, MIN_ROWS), MIN_ROWS)  # a product on per-example rows: >= MIN_ROWS
    if len(parts) == 1:
        return factor.log_potential(x, seen, scene)
    return factor.from_hidden(torch.cat([factor.hidden(x[b], seen[b], scene.examples(b)) for b in parts]), scene)


def runs(n: int, size: int, least: int) -> list[slice]:
    """``n`` items in runs of ``size``, the last merged into the one before when shorter than
    ``least`` (so that no matrix product gets fewer than ``MIN_ROWS`` rows)."""
    starts = list(range(0, n, size))
    if len(starts) > 1 and n - starts[-1] < least:
        starts.pop()
    return [slice(a, b) for a, b in zip(starts, starts[1:] + [n])]


def through_rows(layer: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """``layer`` on the rows of ``x`` (R, D_in) -> (R, D_out), given at least ``MIN_ROWS`` rows (zero
    rows added, their outputs dropped): with fewer, MKL's matrix product takes another kernel
    that rounds differently, and a row's bits must not depend on how many rows came with it."""
    if len(x) >= MIN_ROWS:
        return layer(x)
    return layer(torch.cat([x, x.new_zeros(MIN_ROWS - len(x), x.shape[1])]))[: len(x)]


def linear_into(layer: nn.Linear, x: Tensor, out: Tensor) -> Tensor:
    """``layer(x)`` written into ``out`` (contiguous, x's shape but the layer's width): the
    matrix product ``layer`` runs (``addmm`` of its bias), without a new tensor."""
    torch.addmm(layer.bias, x.reshape(-1, x.shape[-1]), layer.weight.t(), out=out.view(-1, out.shape[-1]))
    return out


def gather_particles(x: Tensor, ancestors: Tensor) -> Tensor:
    """Particles ``x`` (B, V, K, D) reindexed by ``ancestors`` (B, K), the same for every node
    (V may be any node count, D any feature width)."""
    B, V, K, D = x.shape
    # Row copies by flat index: the same values as ``gather`` along K, several times faster on CPU.
    rows = torch.arange(B * V, device=x.device).view(B, V, 1) * K + ancestors[:, None, :]  # (B, V, K)
    return x.reshape(B * V * K, D).index_select(0, rows.reshape(-1)).view(B, V, K, D)
