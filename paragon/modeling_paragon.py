"""The ParaGon model: soft parsing -> grounding -> the particle GNN, trained end to end.

The parts live in their modules, read in this order: ``paragon.soft_parsing`` (the instruction
into soft triplets), ``paragon.grounding`` (phrases onto objects), ``paragon.factors`` and
``paragon.gnn`` (the placement's particles), with ``paragon.layers`` the blocks they share. This
module holds the model that composes them (with the paper's ablations) and its output. Batches
follow docs/model-interface.md.

Notation: B batch, L tokens, N slots (triplets / context nodes), O objects, K particles,
Dw word dim, Dv visual dim.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from paragon.configuration_paragon import ParagonConfig
from paragon.encoders import CropCNN
from paragon.factors import BETWEEN
from paragon.gnn import ParticleGNN
from paragon.grounding import Grounding, close_duplicate_slots, exclude_subject
from paragon.soft_parsing import (
    RelationAdapter,
    SoftParser,
    Triplets,
    sentence_triplets,
)
from paragon_data.model_interface import RELATIONS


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


@dataclass
class Encoding:
    """What :meth:`ParagonModel.encode` gives the particle GNN: the parser's triplets, grounding
    logits and beliefs (B, 1 + N, O) (subject first), the slots' relation embeddings (B, N, Dw),
    relation logits (B, N, C + 1), gates (B, N) and ``between`` shares (B, N) (None when off)."""

    triplets: Triplets
    logits: Tensor
    belief: Tensor
    relations: Tensor
    relation_logits: Tensor | None
    slot_weight: Tensor | None
    between_share: Tensor | None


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

    def encode(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Encoding:
        """Everything before the particle GNN: parsing, grounding, the slots' relations and gates.

        In eval mode it draws nothing from ``generator``, so evaluation computes it once per batch
        and passes it to every seeded repeat (``forward(..., encoding=...)``)."""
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
        return Encoding(t, logits, belief, relations, relation_logits, slot_weight, between_share)

    def forward(
        self,
        batch: dict[str, Tensor],
        alpha: float | None = None,
        generator: torch.Generator | None = None,
        encoding: Encoding | None = None,
    ) -> ParagonOutput:
        """``encoding``: this batch's :meth:`encode` in eval mode, reused across seeds."""
        alpha = self.config.alpha(self.training) if alpha is None else alpha
        e = self.encode(batch, generator) if encoding is None else encoding
        t, logits, belief, relations, slot_weight = e.triplets, e.logits, e.belief, e.relations, e.slot_weight
        particles, log_weights = self.gnn(
            relations,
            belief[:, 1:],
            batch["obj_pos"],
            batch["obj_box"],
            batch["obj_mask"],
            alpha,
            generator,
            slot_weight=slot_weight,
            subject_belief=belief[:, 0],
            obj_radius=batch.get("obj_radius"),
            bounds=batch.get("bounds"),
            between_share=e.between_share,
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
            relation_logits=e.relation_logits,
            recovery_loss=t.recovery_loss,
            factor_logits=factor_logits,
            between_logits=between_logits,
            slot_gate=slot_weight,
        )
