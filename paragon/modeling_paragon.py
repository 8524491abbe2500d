"""The ParaGon model: soft parsing, visual grounding and the particle mean-field GNN.

Reads top to bottom: helpers, the dependency MPNN, slot attention and attention weights, the soft
parser with its sentence-recovery decoder, grounding, soft resampling, the particle GNN, and the
model that composes them (with the paper's ablations). Batches follow docs/model-interface.md.

Notation: B batch, L tokens, E dependency edges, N slots (triplets / context nodes), O objects,
V = N + 1 GNN nodes (node 0 is the target), K particles, Dw word dim, Dv visual dim, S structural
dim, D particle dim.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from paragon.configuration_paragon import ParagonConfig
from paragon.encoders import CropCNN
from paragon.parsing import NUM_EDGE_TYPES, POS_TAGS
from paragon_data.model_interface import COLLISION_CLEARANCE, RELATIONS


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


@dataclass
class ParagonOutput:
    """What :meth:`ParagonModel.forward` returns (docs/model-interface.md)."""

    particles: Tensor  # (B, K, 2) normalised placements in [-1, 1]^2
    log_weights: Tensor  # (B, K) log-softmax normalised
    subject_attn: Tensor  # (B, L)
    object_attn: Tensor  # (B, N, L)
    relation_attn: Tensor  # (B, N, L)
    object_belief: Tensor  # (B, N, O)
    subject_belief: Tensor  # (B, O)
    subject_logits: Tensor  # (B, O) grounding logits, padded objects at the dtype's minimum
    object_logits: Tensor  # (B, N, O) likewise, for each object phrase
    relation_logits: Tensor | None  # (B, N, C + 1) relation classes of each relation phrase (+ none)
    recovery_loss: Tensor  # (B,)
    factor_logits: Tensor | None = None  # (B, N, R, P) the relation factor at the batch's factor_offsets
    between_logits: Tensor | None = None  # (B, P) the between factor at the batch's between_points
    slot_gate: Tensor | None = None  # (B, N) each slot's gate 1 - p(none) as the GNN used it (eval rules applied)


# --------------------------------------------------------------------------------------------
# Soft parsing
# --------------------------------------------------------------------------------------------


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


class DependencyMPNN(nn.Module):
    r"""Structural token features by message passing over the dependency tree.

    .. math::
        h_i^0 = E_\text{pos}[\text{pos}_i] + P_i, \qquad
        m_{j \to i}^l = \mathrm{MLP}_m^l\big([h_j^l \,\|\, E_\text{edge}^l[\tau_{ji}]]\big), \\
        h_i^{l+1} = \mathrm{LayerNorm}\Big(h_i^l + \mathrm{MLP}_u^l\big([h_i^l \,\|\,
        \textstyle\max_{j \in \mathcal{N}(i)} m_{j \to i}^l]\big)\Big)

    with the max over incoming edges; a node without incoming edges aggregates zeros. Node
    features are POS tags, as in the paper (the words enter through the attention-weighted sums),
    plus :math:`P_i`, a fixed sinusoidal encoding of the token's position. Without it two nouns
    in the same grammatical role get the same features, so slots cannot tell "the ball" from "the box" and every slot's
    relation attention came out the same (measured: docs/model.md, "Token positions"). With
    ``parser_words`` the node features also get :math:`W\,\mathrm{LN}(\omega_i)`, the token's
    word embedding projected, with :math:`W = 0` when added: fine-tuning can then learn lexical
    cues ("than", "closer") that crowd syntax needs, starting from the word-blind parser.

    Shapes:
        pos_ids (B, L), token_mask (B, L), edge_index (2, E) over flattened slots b * L + l,
        edge_type (E,), word_emb (B, L, Dw) or None -> (B, L, S), zero at padding.
    """

    def __init__(self, config: ParagonConfig):
        super().__init__()
        dim = config.struct_dim
        self.pos_emb = nn.Embedding(len(POS_TAGS), dim, padding_idx=0)
        self.edge_emb = nn.ModuleList(nn.Embedding(NUM_EDGE_TYPES, dim) for _ in range(config.mpnn_layers))
        self.message = nn.ModuleList(mlp(2 * dim, dim, dim) for _ in range(config.mpnn_layers))
        self.update = nn.ModuleList(mlp(2 * dim, dim, dim) for _ in range(config.mpnn_layers))
        self.norm = nn.ModuleList(nn.LayerNorm(dim) for _ in range(config.mpnn_layers))
        self.words = (
            nn.Sequential(nn.LayerNorm(config.word_dim), zero_linear(nn.Linear(config.word_dim, dim)))
            if config.parser_words
            else None
        )

    def forward(
        self, pos_ids: Tensor, token_mask: Tensor, edge_index: Tensor, edge_type: Tensor, word_emb: Tensor | None = None
    ) -> Tensor:
        B, L = pos_ids.shape
        h = self.pos_emb(pos_ids)  # (B, L, S)
        if self.words is not None:
            if word_emb is None:
                raise ValueError("parser_words needs word_emb (B, L, Dw)")
            h = h + self.words(word_emb)
        h = h + sinusoidal_positions(L, h.shape[-1], h.device, h.dtype)
        h = h.reshape(B * L, -1)  # (B*L, S)
        src, dst = edge_index
        for edge_emb, message, update, norm in zip(self.edge_emb, self.message, self.update, self.norm):
            msg = message(torch.cat([h[src], edge_emb(edge_type)], dim=-1))  # (E, S)
            agg = h.new_zeros(h.shape).scatter_reduce(
                0, dst[:, None].expand_as(msg), msg, reduce="amax", include_self=False
            )  # (B*L, S)
            h = norm(h + update(torch.cat([h, agg], dim=-1)))
        return h.reshape(B, L, -1) * token_mask[..., None]


class SlotAttention(nn.Module):
    r"""Slot attention (Locatello et al., 2020) over token features: N object-phrase slots.

    Each iteration: :math:`A = \mathrm{softmax}_n(q(s_n) \cdot k(x_l) / \sqrt{S})` (slots compete
    for tokens), :math:`a_{n,l} = A_{n,l} / \sum_{l'} A_{n,l'}` (padding gets 0),
    :math:`s_n \leftarrow \mathrm{GRU}(\sum_l a_{n,l} v(x_l), s_n)`, then a residual MLP.

    Slots start from N learned vectors (plus learned-scale Gaussian noise in training) rather
    than one shared Gaussian: evaluation is deterministic and slots are distinct from the start.

    ``claimed`` (B, L), when given, is one more competitor in the softmax over slots: the
    subject's logits (``subject_slot``), so the words the subject reads are not the slots' to read.

    Shapes:
        x (B, L, S), token_mask (B, L), claimed (B, L) or None -> slots (B, N, S), attention
        (B, N, L) summing to 1 over L.
    """

    def __init__(self, config: ParagonConfig):
        super().__init__()
        dim = config.struct_dim
        self.iters, self.scale = config.slot_iters, dim**-0.5
        self.slots_mu = nn.Parameter(torch.empty(config.num_slots, dim))
        self.slots_log_sigma = nn.Parameter(torch.empty(1, dim))
        self.norm_x, self.norm_s, self.norm_mlp = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.q, self.k, self.v = (nn.Linear(dim, dim, bias=False) for _ in range(3))
        self.gru = nn.GRUCell(dim, dim)
        self.mlp = mlp(dim, 2 * dim, dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.xavier_uniform_(self.slots_mu)
        nn.init.constant_(self.slots_log_sigma, math.log(0.1))

    def forward(
        self, x: Tensor, token_mask: Tensor, generator: torch.Generator | None = None, claimed: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        B, N, S = x.shape[0], self.slots_mu.shape[0], x.shape[-1]
        slots = self.slots_mu.expand(B, N, S)  # (B, N, S)
        if self.training:
            noise = torch.randn(B, N, S, generator=generator, device=x.device, dtype=x.dtype)
            slots = slots + self.slots_log_sigma.exp() * noise
        x = self.norm_x(x)
        k, v = self.k(x), self.v(x)  # (B, L, S)
        for _ in range(self.iters):
            logits = torch.einsum("bns,bls->bnl", self.q(self.norm_s(slots)), k) * self.scale
            if claimed is not None:
                logits = torch.cat([logits, claimed[:, None, :]], dim=1)  # (B, N + 1, L)
            attn = torch.softmax(logits, dim=1)[:, :N] * token_mask[:, None, :]  # (B, N, L) over slots
            attn = attn / (attn.sum(dim=-1, keepdim=True) + 1e-8)  # weighted mean over tokens
            updates = attn @ v  # (B, N, S)
            slots = self.gru(updates.reshape(B * N, S), slots.reshape(B * N, S)).reshape(B, N, S)
            slots = slots + self.mlp(self.norm_mlp(slots))
        return slots, attn


class AttentionWeights(nn.Module):
    r"""Multi-head attention weights from queries (slots) to keys (token features), averaged
    over heads: :math:`a_{n,l} = \frac{1}{H}\sum_h \mathrm{softmax}_l(q_h(s_n) \cdot k_h(x_l) /
    \sqrt{S/H})`. Only the weights are used (the phrase embedding is their sum of *word*
    embeddings), so there is no value projection.

    Shapes:
        queries (B, N, S), keys (B, L, S), token_mask (B, L) -> (B, N, L), summing to 1 over L.
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q, self.k = nn.Linear(dim, dim), nn.Linear(dim, dim)

    def forward(self, queries: Tensor, keys: Tensor, token_mask: Tensor) -> Tensor:
        B, N, S = queries.shape
        L, H = keys.shape[1], self.heads
        q = self.q(queries).reshape(B, N, H, S // H)
        k = self.k(keys).reshape(B, L, H, S // H)
        logits = torch.einsum("bnhd,blhd->bhnl", q, k) * (S // H) ** -0.5  # (B, H, N, L)
        return masked_softmax(logits, token_mask[:, None, None, :]).mean(dim=1)  # (B, N, L)


@dataclass
class Triplets:
    """Soft triplets <subject, relation_n, object_n>, n = 1..N, and the attentions behind them."""

    subject_attn: Tensor  # (B, L)
    object_attn: Tensor  # (B, N, L)
    relation_attn: Tensor  # (B, N, L)
    subject_emb: Tensor  # (B, Dw)
    object_emb: Tensor  # (B, N, Dw)
    relation_emb: Tensor  # (B, N, Dw)
    recovery_loss: Tensor  # (B,)


class SentenceRecovery(nn.Module):
    r"""Recover the word embeddings from the triplets (the paper's auxiliary task).

    .. math::
        \tilde\varphi_l = a_{\text{subj},l}\varphi_\text{subj}
            + \sum_n \big(a^n_{\text{obj},l}\varphi^n_\text{obj} + a^n_{\text{rel},l}\varphi^n_\text{rel}\big),
        \qquad \tilde\omega = W\,\mathrm{GRU}(\tilde\varphi), \qquad
        \mathcal{J}_s = \frac{1}{|l|}\sum_l \frac{1}{D_w}\|\omega_l - \tilde\omega_l\|^2

    The GRU is unidirectional, so trailing padding never reaches a real token's output. The
    squared error is averaged over dimensions (not summed as in the paper) so that the weight 10
    keeps it on the scale of the placement NLL whatever the encoder's width.

    Shapes:
        per-token inputs (B, L, Dw), token_mask (B, L) -> (B,).
    """

    def __init__(self, config: ParagonConfig):
        super().__init__()
        self.gru = nn.GRU(config.word_dim, config.recovery_hidden, batch_first=True)
        self.out = nn.Linear(config.recovery_hidden, config.word_dim)

    def forward(self, token_inputs: Tensor, word_emb: Tensor, token_mask: Tensor) -> Tensor:
        recovered = self.out(self.gru(token_inputs)[0])  # (B, L, Dw)
        error = (recovered - word_emb).pow(2).mean(dim=-1) * token_mask  # (B, L)
        return error.sum(dim=-1) / token_mask.sum(dim=-1).clamp(min=1)


class SoftParser(nn.Module):
    r"""Differentiable parsing of an instruction into N soft triplets (paper, "Soft Parsing").

    Structural features :math:`x = \mathrm{MPNN}(\text{tree})`; subject attention
    :math:`a_\text{subj} = \mathrm{softmax}_l(w^\top x_l + b)`; slot attention gives N slots and
    the object-phrase attentions :math:`a^n_\text{obj}`; a multi-head attention from the slots (query) to
    the structural features (key) gives the relation-phrase attentions :math:`a^n_\text{rel}`.
    Phrase embeddings are attention-weighted sums of word embeddings,
    :math:`\varphi_\gamma = \sum_l a_{\gamma,l}\,\omega_l`.

    Shapes:
        word_emb (B, L, Dw), token_mask (B, L), pos_ids (B, L), edge_index (2, E), edge_type (E,)
        -> :class:`Triplets`.
    """

    def __init__(self, config: ParagonConfig):
        super().__init__()
        self.mpnn = DependencyMPNN(config)
        self.subject = nn.Linear(config.struct_dim, 1)
        self.subject_slot = config.subject_slot
        self.slots = SlotAttention(config)
        self.relation_mha = AttentionWeights(config.struct_dim, config.attn_heads)
        self.recovery = SentenceRecovery(config)

    def forward(
        self,
        word_emb: Tensor,
        token_mask: Tensor,
        pos_ids: Tensor,
        edge_index: Tensor,
        edge_type: Tensor,
        generator: torch.Generator | None = None,
    ) -> Triplets:
        x = self.mpnn(pos_ids, token_mask, edge_index, edge_type, word_emb)  # (B, L, S)
        subject_logits = self.subject(x).squeeze(-1)  # (B, L)
        a_subj = masked_softmax(subject_logits, token_mask)  # (B, L)
        claimed = subject_logits if self.subject_slot else None
        slots, a_obj = self.slots(x, token_mask, generator, claimed)  # (B, N, S), (B, N, L)
        a_rel = self.relation_mha(slots, x, token_mask)  # (B, N, L)
        subj = torch.einsum("bl,bld->bd", a_subj, word_emb)  # (B, Dw)
        obj, rel = a_obj @ word_emb, a_rel @ word_emb  # (B, N, Dw)
        per_token = (
            a_subj[..., None] * subj[:, None, :] + a_obj.transpose(1, 2) @ obj + a_rel.transpose(1, 2) @ rel
        )  # (B, L, Dw)
        recovery = self.recovery(per_token, word_emb, token_mask)
        return Triplets(a_subj, a_obj, a_rel, subj, obj, rel, recovery)


class RelationAdapter(nn.Module):
    r"""A residual map on the relation phrases' embeddings, the identity when it is added.

    .. math::
        r'_n = r_n + W_2\,\mathrm{ReLU}(W_1\,\mathrm{LN}(r_n)), \qquad W_2 = 0,\ b_2 = 0 \text{ at init}

    Relation phrases are sums of frozen word embeddings and the GNN reads them through its edge
    networks, so with the GNN frozen (fine-tuning) a new way of saying a relation ("above" for
    behind) has nowhere to be learnt. The adapter is that place: a fine-tuning recipe adds it to a
    parent that has none (``[model] relation_adapter = H``), and the model starts out computing
    exactly the parent's function (docs/model.md, "Parts fine-tuning adds").

    Shapes:
        relation_emb (B, N, Dw) -> (B, N, Dw).
    """

    def __init__(self, config: ParagonConfig):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(config.word_dim),
            nn.Linear(config.word_dim, config.relation_adapter),
            nn.ReLU(),
            nn.Linear(config.relation_adapter, config.word_dim),
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        zero_linear(self.net[-1])

    def forward(self, relation_emb: Tensor) -> Tensor:
        return relation_emb + self.net(relation_emb)


def sentence_triplets(word_emb: Tensor, token_mask: Tensor, num_slots: int) -> Triplets:
    """The no-soft-parsing ablation: one sentence embedding (the masked mean of the word
    embeddings) stands for the subject, every object phrase and every relation; no recovery."""
    a = token_mask.float() / token_mask.sum(dim=-1, keepdim=True).clamp(min=1)  # (B, L)
    sentence = torch.einsum("bl,bld->bd", a, word_emb)  # (B, Dw)
    B, L = a.shape
    a_n = a[:, None, :].expand(B, num_slots, L)
    s_n = sentence[:, None, :].expand(B, num_slots, -1)
    return Triplets(a, a_n, a_n, sentence, s_n, s_n, word_emb.new_zeros(B))


# --------------------------------------------------------------------------------------------
# Visual grounding
# --------------------------------------------------------------------------------------------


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

    def reset_parameters(self) -> None:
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


# --------------------------------------------------------------------------------------------
# Particle mean-field GNN
# --------------------------------------------------------------------------------------------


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
    (docs/model.md, "Anchored decoder"). With ``free_space`` the weights then get the free-space
    factor, with ``relation_factor`` the :class:`RelationFactor` of each context node, and with
    ``free_space_sampling`` evaluation draws its placements around the particles
    (:meth:`sample_free_space`).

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
        self.relation = RelationFactor(config.word_dim, D) if config.relation_factor else None
        self.between = BetweenFactor(D) if config.between_factor else None
        self.free_space_taus = (
            (config.free_space_temperature, config.free_space_eval_temperature or config.free_space_temperature)
            if config.free_space
            else None
        )  # (training, eval mode)
        self.eval_free_space = config.eval_free_space
        self.sampling_std = config.free_space_sampling
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.target_obs, std=0.02)

    @property
    def K(self) -> int:
        """Particles per node: ``num_particles`` in training, ``eval_particles`` in eval mode.
        Every network acts on each particle alone, so a model trained with few particles can
        infer with more (a finer approximation of the same posterior)."""
        return self.k_train if self.training else self.k_eval

    def free_space(
        self, x: Tensor, obj_pos: Tensor, obj_radius: Tensor, obj_mask: Tensor, subject: Tensor, bounds: Tensor
    ) -> Tensor:
        r"""Log-potential (B, K) of each placement lying in free space on the table: the target
        node's observation factor, which the paper's CRF leaves out (docs/model.md, "Free-space
        factor").

        .. math::
            \phi_k = \sum_m (1 - b^\text{subj}_m)\,\log\sigma\big((\lVert x_k - y_m\rVert
                - r_m - r_\text{subj} - c)/\tau\big) + \log\sigma\big((\min_a (1 - |x_{k,a}|)
                \tfrac{w_a}{2} - r_\text{subj})/\tau\big)

        in table metres: :math:`r_m` object m's footprint radius, :math:`r_\text{subj}` the moved
        object's (belief-weighted), :math:`c` the generator's clearance, :math:`w_a` the workspace
        width along axis a, :math:`\tau` ``free_space_temperature`` (in eval mode
        ``free_space_eval_temperature`` when set: sharper edges, closer to the hard rule). It
        only reweighs: the placements are detached, so the likelihood cannot move an unwanted
        particle into an object to silence it.

        Shapes:
            x (B, K, 2), obj_pos (B, O, 2), obj_radius (B, O), obj_mask (B, O), subject (B, O),
            bounds (B, 4) -> (B, K).
        """
        x = x.detach()
        half = (bounds[:, 1::2] - bounds[:, 0::2]) / 2  # (B, 2) metres per normalised unit
        gap = ((x[:, :, None] - obj_pos[:, None]) * half[:, None, None]).norm(dim=-1)  # (B, K, O)
        r_subject = (subject * obj_radius).sum(dim=-1)[:, None]  # (B, 1)
        clear = gap - obj_radius[:, None] - r_subject[..., None] - COLLISION_CLEARANCE  # (B, K, O)
        others = (1 - subject) * obj_mask  # (B, O)
        tau = self.free_space_taus[0] if self.training else self.free_space_taus[1]
        on_objects = (F.logsigmoid(clear / tau) * others[:, None]).sum(dim=-1)  # (B, K)
        inside = ((1 - x.abs()) * half[:, None]).min(dim=-1).values - r_subject  # (B, K)
        return on_objects + F.logsigmoid(inside / tau)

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
        if self.free_space_taus is not None and (obj_radius is None or bounds is None or subject_belief is None):
            raise ValueError(
                "free_space needs subject_belief (B, O), and obj_radius (B, O) and bounds (B, 4) from the batch"
            )

        free_space = self.free_space_taus is not None and (self.training or self.eval_free_space)

        def phi(x: Tensor, seen: Tensor) -> Tensor:
            """The target's factors (B, K) at placements x (B, K, 2) whose references stand at seen (B, N, K, 2)."""
            out = x.new_zeros(x.shape[:2])
            if free_space:
                out = out + self.free_space(x, obj_pos, obj_radius, obj_mask.float(), subject_belief, bounds)
            if self.relation is not None:
                one_object = gate if self.between is None else gate * (1 - between_share)  # (B, N)
                out = out + self.relation(x, seen, relation_emb, one_object)
            if self.between is not None:
                out = out + self.between(x, seen, gate * between_share)
            return out

        if free_space or self.relation is not None:  # between_factor comes with relation_factor
            log_w = torch.log_softmax(log_w + phi(particles, seen), dim=-1)
            if self.sampling_std and not self.training:
                particles, log_w = self.sample_free_space(particles, log_w, seen, phi, generator)
        return particles, log_w


def gather_particles(x: Tensor, ancestors: Tensor) -> Tensor:
    """Particles ``x`` (B, V, K, D) reindexed by ``ancestors`` (B, K), the same for every node
    (V may be any node count, D any feature width)."""
    B, V, K, D = x.shape
    return x.gather(2, ancestors[:, None, :, None].expand(B, V, K, D))


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------


class ParagonModel(nn.Module):
    """ParaGon: soft parsing -> grounding -> particle GNN, trained end to end.

    Ablations (config): ``soft_parsing=False`` replaces the parser by one sentence embedding
    (:func:`sentence_triplets`); ``particles=False`` runs the GNN with K = 1 (zero-initialised,
    expected observation, no resampling: deterministic); ``resampling=False`` keeps K particles but never resamples.

    ``forward(batch, alpha)`` takes the batch of docs/model-interface.md; ``alpha`` defaults to
    ``config.alpha_train`` in training mode and ``config.alpha_eval`` in eval mode. Pass a
    ``torch.Generator`` to make the random draws (particle init, observed objects, resampling,
    slot noise)
    reproducible without touching the global seed.
    """

    def __init__(self, config: ParagonConfig):
        super().__init__()
        self.config = config
        self.crop_cnn = CropCNN(config) if config.vision_encoder == "crop_cnn" else None
        self.parser = SoftParser(config) if config.soft_parsing else None
        self.relation_adapter = RelationAdapter(config) if config.relation_adapter else None
        self.grounding = Grounding(config)
        self.gnn = ParticleGNN(config)
        self.relation_head = (
            nn.Sequential(nn.LayerNorm(config.word_dim), nn.Linear(config.word_dim, len(RELATIONS) + 1))
            if config.relation_supervision
            else None
        )  # relation classes + "none" per slot: the supervision term's logits and the slots' gates

    def object_features(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, O, Dv): cached frozen features, or the crop CNN on the real objects' crops only."""
        if self.crop_cnn is None:
            return batch["obj_feat"]
        crops, mask = batch["obj_crops"], batch["obj_mask"]
        feats = crops.new_zeros(*mask.shape, self.config.visual_dim)
        feats[mask] = self.crop_cnn(crops[mask])
        return feats

    def forward(
        self, batch: dict[str, Tensor], alpha: float | None = None, generator: torch.Generator | None = None
    ) -> ParagonOutput:
        alpha = self.config.alpha(self.training) if alpha is None else alpha
        words, token_mask, obj_mask = batch["word_emb"], batch["token_mask"], batch["obj_mask"]
        if self.parser is not None:
            graph = (batch["pos_ids"], batch["edge_index"], batch["edge_type"])
            t = self.parser(words, token_mask, *graph, generator)
        else:
            t = sentence_triplets(words, token_mask, self.config.num_slots)
        phrases = torch.cat([t.subject_emb[:, None], t.object_emb], dim=1)  # (B, 1 + N, Dw)
        geom = None  # (B, O, 6) the objects' positions and boxes, read only by grounding's position term
        if self.config.grounding_position:
            geom = torch.cat([batch["obj_pos"], batch["obj_box"]], dim=-1)
        logits, belief = self.grounding(phrases, self.object_features(batch), obj_mask, geom)  # (B, 1 + N, O)
        if self.config.eval_exclude_subject and not self.training:
            logits, belief = exclude_subject(logits, belief, obj_mask)
        relations = t.relation_emb if self.relation_adapter is None else self.relation_adapter(t.relation_emb)
        relation_logits = None if self.relation_head is None else self.relation_head(relations)  # (B, N, C + 1)
        relation_probs = None if relation_logits is None else torch.softmax(relation_logits, dim=-1)  # (B, N, C + 1)
        slot_weight = None if relation_probs is None else 1 - relation_probs[..., -1]  # (B, N)
        between_share = None
        if self.config.between_factor:
            # Detached: which relation a slot names is J_rel's to teach; the likelihood should not
            # move a slot from one factor to the other to escape either (docs/model.md).
            between_share = (relation_probs[..., BETWEEN] / slot_weight.clamp(min=1e-6)).detach()  # (B, N)
        if slot_weight is not None and self.config.eval_close_duplicates and not self.training:
            slot_weight = close_duplicate_slots(slot_weight, belief[:, 1:])
        particles, log_weights = self.gnn(
            relations,
            belief[:, 1:],
            batch["obj_pos"],
            batch["obj_box"],
            obj_mask,
            alpha,
            generator,
            slot_weight=slot_weight,
            subject_belief=belief[:, 0],
            obj_radius=batch.get("obj_radius"),
            bounds=batch.get("bounds"),
            between_share=between_share,
        )
        factor_logits = None
        if self.gnn.relation is not None and "factor_offsets" in batch:
            B, R, P, _ = batch["factor_offsets"].shape
            offsets = batch["factor_offsets"].reshape(B, 1, R * P, 2).expand(-1, relations.shape[1], -1, -1)
            factor_logits = self.gnn.relation.logits(offsets, relations).reshape(B, -1, R, P)  # (B, N, R, P)
        between_logits = None
        if self.gnn.between is not None and "between_points" in batch:
            between_logits = self.gnn.between.target_logits(batch["between_points"], batch["between_ends"])  # (B, P)
        return ParagonOutput(
            particles=particles,
            log_weights=log_weights,
            subject_attn=t.subject_attn,
            object_attn=t.object_attn,
            relation_attn=t.relation_attn,
            object_belief=belief[:, 1:],
            subject_belief=belief[:, 0],
            subject_logits=logits[:, 0],
            object_logits=logits[:, 1:],
            relation_logits=relation_logits,
            recovery_loss=t.recovery_loss,
            factor_logits=factor_logits,
            between_logits=between_logits,
            slot_gate=slot_weight,
        )
