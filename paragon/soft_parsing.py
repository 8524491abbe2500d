"""Soft parsing (paper, "Soft Parsing"): an instruction's dependency tree into N soft triplets.

Reads top to bottom: the dependency MPNN (structural features of the tokens), slot attention
(the object phrases), multi-head attention weights (the relation phrases), the sentence-recovery
decoder (the paper's auxiliary task), the parser that composes them, the relation adapter that
fine-tuning adds, and the no-soft-parsing ablation's sentence embedding.

Notation: B batch, L tokens, E dependency edges, N slots, Dw word dim, S structural dim.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from paragon.configuration_paragon import ParagonConfig
from paragon.layers import masked_softmax, mlp, sinusoidal_positions, zero_linear
from paragon.parsing import NUM_EDGE_TYPES, POS_TAGS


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
            nn.Sequential(nn.LayerNorm(config.word_dim), nn.Linear(config.word_dim, dim))
            if config.parser_words
            else None
        )
        self.reset_parameters()

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """The word projection, when there is one, starts at zero: the word-blind parser
        (``generator`` is unused)."""
        if self.words is not None:
            zero_linear(self.words[1])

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

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """The slots' initial means and their spread (from ``generator`` when given)."""
        nn.init.xavier_uniform_(self.slots_mu, generator=generator)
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

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """The identity: the last layer at zero (``generator`` is unused)."""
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
