r"""The training objective (paper, "End-to-end Training").

.. math::
    \mathcal{J} = \underbrace{-\log \sum_k w^*_k \exp\big(-\|x^*_k - \bar x\|^2 / 2\sigma^2\big)}_{\text{nll}}
        + \lambda\,\mathcal{J}_s \;[+\; \mu\,\mathrm{CE}(b_\text{subj}, m_\text{subj})]
        \;[+\; \nu\,\mathcal{J}_\text{ref} + \rho\,\mathcal{J}_\text{rel}
        + \eta\,\mathcal{J}_\text{phrase} + \zeta\,(\mathcal{J}_\text{factor} + \mathcal{J}_\text{between})]

averaged over the batch, with sigma = 0.12 in normalised coordinates (0.06 of the workspace
size). The Gaussian's normalising constant is left out: it does not depend on the parameters.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from paragon.configuration_paragon import ParagonConfig
from paragon.layers import masked_logits
from paragon.modeling_paragon import ParagonOutput


def mixture_nll(particles: Tensor, log_weights: Tensor, target: Tensor, sigma: float) -> Tensor:
    """Per-example NLL of the target under the particles' isotropic Gaussian mixture, via logsumexp.

    Shapes:
        particles (B, K, 2), log_weights (B, K) log-normalised, target (B, 2) -> (B,).
    """
    sq_dist = (particles - target[:, None, :]).pow(2).sum(dim=-1)  # (B, K)
    return -torch.logsumexp(log_weights - sq_dist / (2 * sigma**2), dim=-1)


def match_references(log_belief: Tensor, ref_candidates: Tensor) -> Tensor:
    """Assign each reference of the program to its own object slot, greedily by belief.

    Slots are unordered, so supervision needs a matching (as in DETR's set loss); each round
    takes the (reference, slot) pair with the highest belief among those still free. Distinct
    slots keep two references from collapsing onto one slot, which the soft parser otherwise
    does (docs/model.md, "Program supervision").

    Shapes:
        log_belief (B, R, N): log of slot n's belief mass on reference r's candidates,
        ref_candidates (B, R, O) -> (B, R) long slot index, -1 where unmatched (no reference,
        or more references than slots).
    """
    B, R, N = log_belief.shape
    cost = (-log_belief.detach()).masked_fill(~ref_candidates.any(dim=-1)[..., None], math.inf)
    assign = torch.full((B, R), -1, dtype=torch.long, device=log_belief.device)
    rows = torch.arange(B, device=log_belief.device)
    for _ in range(min(R, N)):
        value, flat = cost.reshape(B, R * N).min(dim=-1)  # (B,)
        ok = torch.isfinite(value)
        r, n = flat // N, flat % N
        assign[rows[ok], r[ok]] = n[ok]
        cost[rows[ok], r[ok], :] = math.inf
        cost[rows[ok], :, n[ok]] = math.inf
    return assign


def reference_log_belief(object_logits: Tensor, ref_candidates: Tensor) -> Tensor:
    """(B, R, N): log of each slot's belief mass on each reference's candidate objects (an
    ambiguous reference is right on any object its expression matches)."""
    log_belief = torch.log_softmax(object_logits, dim=-1)  # (B, N, O)
    hits = masked_logits(log_belief[:, None], ref_candidates[:, :, None])  # (B, R, N, O)
    return torch.logsumexp(hits, dim=-1)


def reference_nll(log_belief: Tensor, assign: Tensor) -> Tensor:
    r"""Grounding supervision for the object phrases:
    :math:`\mathcal{J}_\text{ref} = -\frac{1}{|r|}\sum_r \log \sum_{m \in C_r} b^{\pi(r)}_m`
    over the matched references, with :math:`\pi` from :func:`match_references`.

    Shapes:
        log_belief (B, R, N), assign (B, R) -> () (0 when nothing is matched).
    """
    matched = assign >= 0  # (B, R)
    picked = log_belief.gather(-1, assign.clamp(min=0)[..., None]).squeeze(-1)  # (B, R)
    return -(picked * matched).sum() / matched.sum().clamp(min=1)


def relation_ce(relation_logits: Tensor, ref_relation: Tensor, assign: Tensor) -> Tensor:
    """Relation supervision: a matched slot's relation phrase names its reference's relation,
    an unmatched slot's names none (the last class), cross-entropy over every slot.

    Shapes:
        relation_logits (B, N, C + 1), ref_relation (B, R) long, assign (B, R) -> ().
    """
    B, N, classes = relation_logits.shape
    labels = torch.full((B, N), classes - 1, dtype=torch.long, device=relation_logits.device)
    b, r = torch.nonzero(assign >= 0, as_tuple=True)
    labels[b, assign[b, r]] = ref_relation[b, r]
    return F.cross_entropy(relation_logits.reshape(B * N, classes), labels.reshape(-1))


def phrase_nll(attn: Tensor, words: Tensor, assign: Tensor) -> Tensor:
    r"""How little of a matched slot's attention falls on its reference's words:
    :math:`-\frac{1}{|r|}\sum_r \log\big(\sum_{l \in W_r} a^{\pi(r)}_l + \epsilon\big)` over the
    matched references whose words were found (``paragon.phrases``). With the object attention
    and ``ref_words`` the slot reads its reference's description, with the relation attention
    and ``rel_words`` that reference's relation words: "left" for "the bowl" and "behind" for
    "the plate" of "left of the bowl and behind the plate", which no slot learnt to keep apart
    from the placement loss (docs/model.md, "Phrase supervision").

    Shapes:
        attn (B, N, L), words (B, R, L) bool, assign (B, R) -> () (0 when nothing is matched).
    """
    L = attn.shape[-1]
    picked = attn.gather(1, assign.clamp(min=0)[..., None].expand(-1, -1, L))  # (B, R, L)
    mass = (picked * words).sum(dim=-1)  # (B, R)
    counted = (assign >= 0) & words.any(dim=-1)  # (B, R)
    return -(torch.log(mass + 1e-6) * counted).sum() / counted.sum().clamp(min=1)


def phrase_loss(output: ParagonOutput, batch: dict[str, Tensor], assign: Tensor) -> Tensor:
    r""":math:`\mathcal{J}_\text{phrase}`: each matched slot's object attention reads its
    reference's words and its relation attention the reference's relation words (:func:`phrase_nll`)."""
    return phrase_nll(output.object_attn, batch["ref_words"], assign) + phrase_nll(
        output.relation_attn, batch["rel_words"], assign
    )


def factor_bce(factor_logits: Tensor, labels: Tensor, mask: Tensor, assign: Tensor) -> Tensor:
    r""":math:`\mathcal{J}_\text{factor}`: the relation factor of each matched slot, at its
    reference's sampled points, against whether the reference's relation holds there (binary
    cross-entropy; ``paragon.batches.factor_targets``). It teaches the factor the relations'
    geometry directly instead of through the particle weights alone (docs/model.md, "Relation
    factor").

    Shapes:
        factor_logits (B, N, R, P), labels (B, R, P), mask (B, R) bool, assign (B, R) -> ()
        (0 when nothing is matched).
    """
    b, r = torch.nonzero((assign >= 0) & mask, as_tuple=True)
    if len(b) == 0:
        return factor_logits.sum() * 0.0
    logits = factor_logits[b, assign[b, r], r]  # (M, P)
    return F.binary_cross_entropy_with_logits(logits, labels[b, r])


def between_bce(between_logits: Tensor, labels: Tensor, mask: Tensor) -> Tensor:
    r""":math:`\mathcal{J}_\text{between}`: the between factor at each "between" clause's sampled
    points, against whether the point lies between the clause's two objects (binary
    cross-entropy; ``paragon.batches.between_targets``). The factor reads geometry only, so no slot
    matching is needed; the relation head decides which slots it joins (docs/model.md, "Between
    factor").

    Shapes:
        between_logits (B, P), labels (B, P), mask (B,) bool -> () (0 when no example has one).
    """
    if not mask.any():
        return between_logits.sum() * 0.0
    return F.binary_cross_entropy_with_logits(between_logits[mask], labels[mask])


def paragon_loss(
    output: ParagonOutput, batch: dict[str, Tensor], config: ParagonConfig
) -> tuple[Tensor, dict[str, Tensor]]:
    """The scalar loss to back-propagate and its detached parts (``nll``, ``recovery``, and
    ``subject`` / ``reference`` / ``relation`` / ``phrase`` / ``factor`` with
    ``config.subject_supervision`` / ``reference_supervision`` / ``relation_supervision`` /
    ``phrase_weight`` (with soft parsing) /
    ``relation_factor_weight``, and ``between`` with it and ``between_factor``; ``loss`` is the total)."""
    nll = mixture_nll(output.particles, output.log_weights, batch["target_pos"], config.sigma).mean()
    recovery = output.recovery_loss.mean()
    loss = nll + config.recovery_weight * recovery
    parts = {"nll": nll, "recovery": recovery}
    if config.subject_supervision:
        subject = F.cross_entropy(output.subject_logits, batch["subject_index"])
        loss = loss + config.subject_weight * subject
        parts["subject"] = subject
    phrase_term = config.phrase_weight > 0 and config.soft_parsing
    factor_term = config.relation_factor_weight > 0 and output.factor_logits is not None
    if config.reference_supervision or config.relation_supervision or phrase_term or factor_term:
        log_belief = reference_log_belief(output.object_logits, batch["ref_candidates"])
        assign = match_references(log_belief, batch["ref_candidates"])
    if config.reference_supervision:
        reference = reference_nll(log_belief, assign)
        loss = loss + config.reference_weight * reference
        parts["reference"] = reference
    if config.relation_supervision:
        relation = relation_ce(output.relation_logits, batch["ref_relation"], assign)
        loss = loss + config.relation_weight * relation
        parts["relation"] = relation
    if phrase_term:
        phrase = phrase_loss(output, batch, assign)
        loss = loss + config.phrase_weight * phrase
        parts["phrase"] = phrase
    if factor_term:
        factor = factor_bce(output.factor_logits, batch["factor_labels"], batch["factor_mask"], assign)
        loss = loss + config.relation_factor_weight * factor
        parts["factor"] = factor
    if config.relation_factor_weight > 0 and output.between_logits is not None:
        between = between_bce(output.between_logits, batch["between_labels"], batch["between_mask"])
        loss = loss + config.relation_factor_weight * between
        parts["between"] = between
    parts["loss"] = loss
    return loss, {name: value.detach() for name, value in parts.items()}
