import math

import pytest
import torch
import torch.nn.functional as F

from paragon.losses import (
    between_bce,
    factor_bce,
    match_references,
    mixture_nll,
    paragon_loss,
    phrase_nll,
    reference_log_belief,
    reference_nll,
    relation_ce,
)
from paragon.modeling_paragon import ParagonModel
from tests.paragon.factories import make_batch, small_config


def test_loss_is_lower_on_the_target_than_far_from_it():
    target = torch.tensor([[0.3, -0.2]])
    log_w = torch.full((1, 8), -math.log(8))
    near = target[:, None] + 0.01 * torch.randn(1, 8, 2)
    far = near + 0.5
    assert mixture_nll(near, log_w, target, 0.12) < mixture_nll(far, log_w, target, 0.12)


def test_mixture_nll_matches_the_formula_and_is_stable():
    particles = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])
    log_w = torch.log(torch.tensor([[0.25, 0.75]]))
    target = torch.tensor([[0.5, 0.0]])
    s = 0.2
    expected = -math.log(0.25 * math.exp(-0.25 / (2 * s * s)) + 0.75 * math.exp(-0.25 / (2 * s * s)))
    assert torch.allclose(mixture_nll(particles, log_w, target, s), torch.tensor([expected]))
    very_far = mixture_nll(particles + 100.0, log_w, target, 0.12)  # exp underflows; logsumexp does not
    assert torch.isfinite(very_far).all() and very_far.item() > 1e5


def test_paragon_loss_parts_and_weights():
    config = small_config()
    batch = make_batch(config)
    out = ParagonModel(config)(batch, alpha=0.5)
    loss, parts = paragon_loss(out, batch, config)
    assert set(parts) == {"nll", "recovery", "loss"} and not parts["loss"].requires_grad
    assert torch.allclose(loss, parts["nll"] + config.recovery_weight * parts["recovery"])
    supervised = config.replace(subject_supervision=True, subject_weight=2.0)
    loss2, parts2 = paragon_loss(out, batch, supervised)
    expected = -torch.log_softmax(out.subject_logits, -1).gather(1, batch["subject_index"][:, None]).mean()
    assert torch.allclose(parts2["subject"], expected)
    assert torch.allclose(loss2, loss + 2.0 * expected)


def test_references_are_matched_to_distinct_slots():
    # Three slots; both references prefer slot 0, the second gets the next best free slot.
    log_belief = torch.log(torch.tensor([[[0.9, 0.5, 0.1], [0.8, 0.1, 0.6], [0.5, 0.5, 0.5]]]))
    candidates = torch.tensor([[[True, False], [False, True], [False, False]]])  # row 2: no reference
    assert match_references(log_belief, candidates).tolist() == [[0, 2, -1]]
    three_refs, two_slots = torch.ones(1, 3, 1, dtype=torch.bool), torch.log(torch.full((1, 3, 2), 0.5))
    more_refs_than_slots = match_references(two_slots, three_refs)
    assert sorted(more_refs_than_slots[0].tolist()) == [-1, 0, 1]  # two slots: one reference is left out


def test_reference_nll_reads_the_matched_slots_and_counts_ambiguous_matches():
    # Two slots over three objects (the third is padding).
    logits = torch.tensor([[[0.0, 2.0, -3e38], [4.0, 0.0, -3e38]]])
    log_b = torch.log_softmax(logits, -1)
    refs = torch.zeros(1, 3, 3, dtype=torch.bool)
    refs[0, 0, 0] = True  # reference 0: object 0
    refs[0, 1, [0, 1]] = True  # reference 1: ambiguous, object 0 or 1
    per_slot = reference_log_belief(logits, refs)
    close = torch.testing.assert_close
    close(per_slot[0, 0], log_b[0, :, 0])
    close(per_slot[0, 1], torch.logsumexp(log_b[0, :, :2], -1))
    assign = match_references(per_slot, refs)
    assert assign.tolist() == [[1, 0, -1]]  # slot 1 is sure of object 0; the ambiguous one gets slot 0
    close(reference_nll(per_slot, assign), -(per_slot[0, 0, 1] + per_slot[0, 1, 0]) / 2)
    assert reference_nll(per_slot, torch.full((1, 3), -1)) == 0


def test_relation_ce_labels_matched_slots_with_their_relation_and_others_none():
    logits = torch.randn(1, 3, 11)
    assign, relation = torch.tensor([[2, -1]]), torch.tensor([[4, 7]])
    labels = torch.tensor([10, 10, 4])  # slot 2 names relation 4; slots 0 and 1 name none
    torch.testing.assert_close(relation_ce(logits, relation, assign), F.cross_entropy(logits[0], labels))


def test_program_supervision_adds_its_terms_and_reaches_the_parser():
    config = small_config().replace(
        reference_supervision=True, reference_weight=0.5, relation_supervision=True, relation_weight=2.0
    )
    batch = make_batch(config)
    model = ParagonModel(config)
    out = model(batch, alpha=0.5)
    loss, parts = paragon_loss(out, batch, config)
    assert {"reference", "relation"} <= set(parts)
    base, _ = paragon_loss(out, batch, config.replace(reference_supervision=False, relation_supervision=False))
    assert torch.allclose(loss, base + 0.5 * parts["reference"] + 2.0 * parts["relation"])
    (loss - base).backward()  # the two supervision terms alone
    assert model.parser.slots.slots_mu.grad.abs().sum() > 0
    assert model.parser.relation_mha.q.weight.grad.abs().sum() > 0  # relation phrases learn to pair


def test_factor_bce_reads_the_matched_slot_at_its_references_points():
    labels = torch.tensor([[[1.0, 0.0, 1.0]]])  # (B, R, P): one reference
    right, wrong = 4 * (2 * labels - 1), -4 * (2 * labels - 1)  # (B, R, P) logits
    factor_logits = torch.stack([wrong, right], dim=1)  # (B, N = 2, R, P): slot 1 has it right
    mask = torch.ones(1, 1, dtype=torch.bool)
    assert factor_bce(factor_logits, labels, mask, torch.tensor([[1]])) < 0.05
    torch.testing.assert_close(
        factor_bce(factor_logits, labels, mask, torch.tensor([[0]])),
        F.binary_cross_entropy_with_logits(wrong[0], labels[0]),
    )
    assert factor_bce(factor_logits, labels, mask, torch.tensor([[-1]])) == 0  # unmatched
    assert factor_bce(factor_logits, labels, ~mask, torch.tensor([[1]])) == 0  # no points ("between")


def test_the_factor_term_teaches_the_relation_factor_and_the_relation_phrases():
    config = small_config().replace(relation_factor=True, relation_factor_weight=0.5, reference_supervision=True)
    batch = make_batch(config)
    model = ParagonModel(config)
    out = model(batch, alpha=0.5)
    B, N = batch["obj_mask"].shape[0], config.num_slots
    assert out.factor_logits.shape == (B, N, 1, batch["factor_offsets"].shape[2])
    loss, parts = paragon_loss(out, batch, config)
    base, _ = paragon_loss(out, batch, config.replace(relation_factor_weight=0.0))
    assert "factor" in parts and torch.allclose(loss, base + 0.5 * parts["factor"])
    (loss - base).backward()
    assert model.gnn.relation.offset.weight.grad.abs().sum() > 0
    assert model.parser.relation_mha.q.weight.grad.abs().sum() > 0  # the slot's relation phrase is what it reads


def test_between_bce_reads_only_the_examples_with_a_between_clause():
    labels = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # (B, P)
    logits = torch.tensor([[-4.0, 4.0], [4.0, -4.0]])  # example 0 wrong, example 1 right
    assert between_bce(logits, labels, torch.tensor([False, True])) < 0.05
    assert between_bce(logits, labels, torch.tensor([True, False])) > 3.9
    assert between_bce(logits, labels, torch.tensor([False, False])) == 0


def test_the_between_term_teaches_the_between_factor():
    config = small_config(relation_supervision=True, relation_factor=True, relation_factor_weight=0.5)
    batch = make_batch(config)
    model = ParagonModel(config.replace(between_factor=True))
    out = model(batch, alpha=0.5)
    assert out.between_logits.shape == batch["between_labels"].shape
    loss, parts = paragon_loss(out, batch, config.replace(between_factor=True))
    base, _ = paragon_loss(out, batch, config.replace(relation_factor_weight=0.0))
    assert torch.allclose(loss, base + 0.5 * (parts["factor"] + parts["between"]))
    (loss - base).backward()
    assert model.gnn.between.net[0].weight.grad.abs().sum() > 0


def test_phrase_nll_is_the_attention_a_matched_slot_leaves_off_its_words():
    attn = torch.tensor([[[0.8, 0.1, 0.1], [0.2, 0.3, 0.5]]])  # (1, N=2, L=3)
    words = torch.tensor([[[False, True, True], [True, False, False], [False, False, False]]])  # (1, R=3, L)
    assign = torch.tensor([[1, 0, -1]])  # reference 0 in slot 1, reference 1 in slot 0, 2 unmatched
    expected = -(math.log(0.8 + 1e-6) + math.log(0.8 + 1e-6)) / 2
    assert torch.isclose(phrase_nll(attn, words, assign), torch.tensor(expected))
    assert phrase_nll(attn, words, torch.tensor([[0, 1, -1]])) > phrase_nll(attn, words, assign)  # wrong slots pay
    nothing_found = torch.zeros_like(words)
    assert phrase_nll(attn, nothing_found, assign) == 0


@pytest.mark.parametrize(
    "weight, part, reached",
    [
        ("phrase_weight", "phrase", ["slots.slots_mu", "relation_mha.q.weight"]),  # object and relation attention
    ],
)
def test_phrase_terms_reach_the_parser_with_soft_parsing_only(weight, part, reached):
    config = small_config(reference_supervision=True, **{weight: 3.0})
    batch = make_batch(config)
    model = ParagonModel(config)
    out = model(batch, alpha=0.5)
    loss, parts = paragon_loss(out, batch, config)
    base, _ = paragon_loss(out, batch, config.replace(**{weight: 0.0}))
    assert parts[part] > 0 and torch.allclose(loss, base + 3.0 * parts[part])
    (loss - base).backward()  # the term alone
    grads = dict(model.parser.named_parameters())
    assert all(grads[name].grad.abs().sum() > 0 for name in reached)
    ablation = config.replace(soft_parsing=False)
    assert part not in paragon_loss(ParagonModel(ablation)(batch, alpha=0.5), batch, ablation)[1]
