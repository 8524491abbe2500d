import math

import pytest
import torch
import torch.nn.functional as F

from paragon import gnn as gnn_module
from paragon.configuration_paragon import ParagonConfig
from paragon.factors import BetweenFactor, RelationFactor
from paragon.gnn import ParticleGNN, soft_resample
from paragon.grounding import Grounding, close_duplicate_slots, exclude_subject
from paragon.layers import masked_softmax
from paragon.losses import mixture_nll, paragon_loss
from paragon.modeling_paragon import ParagonModel
from paragon.parsing import Parse, batch_parses
from paragon.soft_parsing import DependencyMPNN, SlotAttention, SoftParser
from paragon_data.relations import COLLISION_CLEARANCE, Frame, between_margin, pair_margin
from tests.paragon.factories import SMALL_DIMS, collate, make_batch, make_example, small_config


def padded_pair(config):
    """The same example alone (batch of 1) and padded inside a batch of 2 beside a longer one."""
    short = make_example(config, seed=1, n_tokens=5, n_objects=3)
    long = make_example(config, seed=2, n_tokens=9, n_objects=6)
    return collate([short]), collate([short, long])


def parser_inputs(batch):
    graph = batch["pos_ids"], batch["edge_index"], batch["edge_type"]
    return batch["word_emb"], batch["token_mask"], *graph, None


def close(a, b):
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


# ---- shapes ---------------------------------------------------------------------------------


def test_module_shapes(config, batch):
    B, L = batch["token_mask"].shape
    n_obj, N, K = batch["obj_mask"].shape[1], config.num_slots, config.num_particles
    x = DependencyMPNN(config)(batch["pos_ids"], batch["token_mask"], batch["edge_index"], batch["edge_type"])
    assert x.shape == (B, L, config.struct_dim)
    slots, attn = SlotAttention(config)(x, batch["token_mask"])
    assert slots.shape == (B, N, config.struct_dim) and attn.shape == (B, N, L)
    t = SoftParser(config)(*parser_inputs(batch))
    assert t.subject_attn.shape == (B, L) and t.object_attn.shape == t.relation_attn.shape == (B, N, L)
    assert t.subject_emb.shape == (B, config.word_dim) and t.relation_emb.shape == (B, N, config.word_dim)
    assert t.recovery_loss.shape == (B,)
    logits, belief = Grounding(config)(t.object_emb, batch["obj_feat"], batch["obj_mask"])
    assert logits.shape == belief.shape == (B, N, n_obj)
    particles, log_w = ParticleGNN(config)(
        t.relation_emb, belief, batch["obj_pos"], batch["obj_box"], batch["obj_mask"], alpha=0.5
    )
    assert particles.shape == (B, K, 2) and log_w.shape == (B, K)
    out = ParagonModel(config)(batch, alpha=0.5)
    assert out.particles.shape == (B, K, 2) and out.log_weights.shape == (B, K)
    assert out.object_belief.shape == (B, N, n_obj)
    assert out.subject_belief.shape == out.subject_logits.shape == (B, n_obj)
    assert out.recovery_loss.shape == (B,)


def test_distributions_are_normalised_and_particles_in_the_square(config, batch):
    out = ParagonModel(config)(batch, alpha=0.5)
    mask, obj_mask = batch["token_mask"], batch["obj_mask"]
    close(out.log_weights.exp().sum(-1), torch.ones(3))
    close(out.subject_attn.sum(-1), torch.ones(3))
    close(out.object_attn.sum(-1), torch.ones(3, config.num_slots))
    close(out.relation_attn.sum(-1), torch.ones(3, config.num_slots))
    close(out.object_belief.sum(-1), torch.ones(3, config.num_slots))
    assert (out.subject_attn[~mask] == 0).all() and (out.relation_attn.transpose(1, 2)[~mask] == 0).all()
    assert (out.object_belief.transpose(1, 2)[~obj_mask] == 0).all() and (out.subject_belief[~obj_mask] == 0).all()
    assert out.particles.abs().max() < 1


def test_token_positions_tell_apart_nouns_in_the_same_role():
    # "left of ball and behind box": both nouns are a preposition's object with the same tags.
    parse = Parse(
        text="left of ball behind box",
        tokens=("left", "of", "ball", "behind", "box"),
        offsets=(0, 5, 8, 13, 20),
        pos_ids=(1, 2, 3, 2, 3),
        heads=(0, 0, 1, 0, 3),
        dep_ids=(0, 1, 2, 1, 2),
    )
    graph = batch_parses([parse])
    inputs = (graph["pos_ids"], graph["token_mask"], graph["edge_index"], graph["edge_type"])
    torch.manual_seed(0)
    mpnn = DependencyMPNN(small_config())
    with_positions = mpnn(*inputs)[0]  # (L, S)
    assert (with_positions[2] - with_positions[4]).abs().max() > 1e-2
    # The same tree without the positions: "ball" and "box" (same tags, same role) look alike.
    plain = mpnn.pos_emb(graph["pos_ids"])
    assert torch.equal(plain[0, 2], plain[0, 4])


def test_words_the_subject_claims_are_not_the_slots_to_read(config, batch):
    torch.manual_seed(0)
    B, L = batch["token_mask"].shape
    x = DependencyMPNN(config)(batch["pos_ids"], batch["token_mask"], batch["edge_index"], batch["edge_type"])
    slots = SlotAttention(config).eval()
    claimed = torch.full((B, L), -30.0)
    claimed[:, 0] = 30.0  # the subject holds token 0 outright
    _, free = slots(x, batch["token_mask"])
    _, attn = slots(x, batch["token_mask"], claimed=claimed)
    assert (free[:, :, 0] > 1e-3).any()
    assert (attn[:, :, 0] < 1e-6).all()
    torch.testing.assert_close(attn.sum(-1), torch.ones(B, config.num_slots))
    # In the parser the claim is the subject head's logits, so the slots' reading trains that head too.
    parser = SoftParser(config.replace(subject_slot=True))
    parser(*parser_inputs(batch)).object_emb.sum().backward()
    assert parser.subject.weight.grad.abs().sum() > 0


# ---- masks: padding never leaks ---------------------------------------------------------------


@pytest.mark.parametrize("words, subject_slot", [(False, False), (True, False), (False, True)])
def test_padding_does_not_change_the_parser(words, subject_slot):
    config = small_config(parser_words=words, subject_slot=subject_slot)
    one, two = padded_pair(config)
    parser = SoftParser(config).eval()
    if words:  # a trained word projection (it starts at zero)
        torch.nn.init.normal_(parser.mpnn.words[1].weight)
        torch.nn.init.normal_(parser.mpnn.words[1].bias)
    a, b = parser(*parser_inputs(one)), parser(*parser_inputs(two))
    n = one["token_mask"].shape[1]
    close(a.subject_attn, b.subject_attn[:1, :n])
    close(a.object_attn, b.object_attn[:1, :, :n])
    close(a.relation_attn, b.relation_attn[:1, :, :n])
    for field in ("subject_emb", "object_emb", "relation_emb", "recovery_loss"):
        close(getattr(a, field), getattr(b, field)[:1])
    assert (b.object_attn[0, :, n:] == 0).all()


def test_a_slot_never_grounds_the_object_the_subject_grounds():
    obj_mask = torch.tensor([[True, True, True, False]])
    logits = torch.tensor([[[9.0, 0.0, 0.0, 0.0], [5.0, 1.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0]]])  # subject, 2 slots
    belief = masked_softmax(logits, obj_mask[:, None, :])
    new_logits, new_belief = exclude_subject(logits, belief, obj_mask)
    torch.testing.assert_close(new_belief[:, 0], belief[:, 0])  # the subject's own belief is untouched
    assert belief[0, 1].argmax() == 0 and new_belief[0, 1].argmax() == 1  # slot 1 no longer picks the target
    assert new_belief[0, 1, 0] < 0.02 * belief[0, 1, 0] and (new_belief[0, :, 3] == 0).all()  # padding stays 0
    torch.testing.assert_close(new_belief.sum(-1), torch.ones(1, 3))
    assert new_belief[0, 2].argmax() == 2  # a slot that never looked at the target keeps its pick
    torch.testing.assert_close(new_logits.log_softmax(-1)[:, 1:, :3], new_belief[:, 1:, :3].log())


def eval_outputs_with_rule(config, batch, **rule):
    """Eval-mode outputs of a model and of its copy with an inference rule on, once it is checked
    that in training mode the rule changes nothing."""
    torch.manual_seed(0)
    base = ParagonModel(config)
    ruled = ParagonModel(config.replace(**rule))
    ruled.load_state_dict(base.state_dict())
    seeded = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    a, b = base.train()(batch, generator=seeded()), ruled.train()(batch, generator=seeded())
    close(a.object_belief, b.object_belief)
    close(a.log_weights, b.log_weights)
    return base.eval()(batch, generator=seeded()), ruled.eval()(batch, generator=seeded())


def test_the_subject_exclusion_acts_in_eval_mode_only(config, batch):
    a, b = eval_outputs_with_rule(config, batch, eval_exclude_subject=True)
    moved = a.subject_belief.argmax(-1)  # (B,)
    rows = torch.arange(len(moved))
    assert (b.object_belief[rows, :, moved] < a.object_belief[rows, :, moved]).all()
    close(a.subject_belief, b.subject_belief)


def test_a_slot_on_a_surer_slots_object_closes_its_gate():
    gate = torch.tensor([[0.8, 0.9, 0.7]])
    belief = torch.tensor([[[0.95, 0.05, 0.0], [0.9, 0.1, 0.0], [0.0, 0.1, 0.9]]])  # slots 0 and 1 on object 0
    closed = close_duplicate_slots(gate, belief)
    assert closed[0, 1] == gate[0, 1]  # the surest slot keeps its gate
    assert closed[0, 0] < 0.2 * gate[0, 0]  # slot 0 reads slot 1's reference again
    assert closed[0, 2] > 0.95 * gate[0, 2]  # a slot on another object stays open
    tied = close_duplicate_slots(torch.tensor([[0.9, 0.9]]), belief[:, :2])
    assert tied[0, 0] == 0.9 and tied[0, 1] < 0.2  # of equal gates the first is the surer


def test_closing_duplicate_slots_acts_in_eval_mode_only(batch):
    a, b = eval_outputs_with_rule(small_config(relation_supervision=True), batch, eval_close_duplicates=True)
    close(a.object_belief, b.object_belief)  # beliefs are read, not changed
    assert (b.slot_gate <= a.slot_gate).all() and (b.slot_gate < 0.9 * a.slot_gate).any()
    assert not torch.allclose(a.particles, b.particles)  # the closed gates change what the GNN does


def test_the_free_space_factor_switches_off_in_eval_mode_only(config, batch):
    # eval_free_space=False: in eval mode the weights are those of the same model without the
    # factor; in training the factor still acts.
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    free = ParagonModel(config.replace(free_space=True))
    off, plain = ParagonModel(config.replace(free_space=True, eval_free_space=False)), ParagonModel(config)
    off.load_state_dict(free.state_dict())
    plain.load_state_dict(free.state_dict())
    assert torch.equal(off.train()(batch, generator=g()).log_weights, free.train()(batch, generator=g()).log_weights)
    a, b, c = (m.eval()(batch, generator=g()) for m in (free, off, plain))
    assert torch.equal(b.particles, a.particles) and torch.equal(b.log_weights, c.log_weights)
    assert not torch.allclose(a.log_weights, b.log_weights)


@pytest.mark.parametrize("anchored", [False, True])
def test_padding_does_not_change_grounding_or_particles(anchored):
    config = small_config(particles=False, anchored_decoder=anchored)  # K = 1: deterministic
    one, two = padded_pair(config)
    n_obj = one["obj_mask"].shape[1]
    grounding, gnn = Grounding(config), ParticleGNN(config)
    rel = torch.randn(2, config.num_slots, config.word_dim)
    phrases = torch.randn(2, config.num_slots, config.word_dim)
    la, ba = grounding(phrases[:1], one["obj_feat"], one["obj_mask"])
    lb, bb = grounding(phrases, two["obj_feat"], two["obj_mask"])
    close(ba, bb[:1, :, :n_obj])
    close(la, lb[:1, :, :n_obj])
    assert (bb[0, :, n_obj:] == 0).all()
    pa, wa = gnn(rel[:1], ba, one["obj_pos"], one["obj_box"], one["obj_mask"], 1.0)
    two["obj_pos"][0, n_obj:] = 50.0  # padded objects' positions must not matter
    pb, wb = gnn(rel, bb, two["obj_pos"], two["obj_box"], two["obj_mask"], 1.0)
    close(pa, pb[:1])
    close(wa, wb[:1])


def test_padded_objects_are_never_observed_by_particles(config):
    # Sampled observations: padded objects have zero proposal mass, whatever their belief says.
    example = make_example(config, seed=4, n_tokens=6, n_objects=3)
    one = collate([example])
    padded = collate([example, make_example(config, seed=5, n_tokens=6, n_objects=7)])
    padded = {k: v[:1] if k not in ("edge_index", "edge_type") else v for k, v in padded.items()}
    padded["obj_pos"][0, 3:] = 50.0
    gnn = ParticleGNN(config).eval()
    rel = torch.randn(1, config.num_slots, config.word_dim)
    belief = torch.softmax(torch.randn(1, config.num_slots, 7), dim=-1)
    h0 = 0.2 * torch.randn(1, config.num_slots + 1, config.num_particles, config.particle_dim)
    masked = belief[..., :3] / belief[..., :3].sum(-1, keepdim=True)
    pa, wa = gnn(
        rel, masked, one["obj_pos"], one["obj_box"], one["obj_mask"], 0.5, torch.Generator().manual_seed(0), h0
    )
    padded_belief = torch.cat([masked, torch.zeros(1, config.num_slots, 4)], dim=-1)
    args = (padded["obj_pos"], padded["obj_box"], padded["obj_mask"])
    pb, wb = gnn(rel, padded_belief, *args, 0.5, torch.Generator().manual_seed(0), h0)
    close(pa, pb)
    close(wa, wb)


@pytest.mark.parametrize("vision_encoder, rules", [("crop_cnn", False), ("clip", False), ("crop_cnn", True)])
def test_padding_does_not_change_the_model(vision_encoder, rules):
    # K = 1 makes the whole forward deterministic in eval mode, so every output is comparable.
    # rules: the inference rules on slots (the moved object left out, duplicate slots closed).
    config = small_config(
        vision_encoder=vision_encoder,
        particles=False,
        relation_supervision=rules,
        eval_exclude_subject=rules,
        eval_close_duplicates=rules,
        relation_factor=rules,
        between_factor=rules,
    )
    one, two = padded_pair(config)
    two["obj_crops"][0, 3:] = torch.rand_like(two["obj_crops"][0, 3:])  # garbage in padded crops
    two["obj_feat"][0, 3:] = 1e3
    model = ParagonModel(config).eval()
    a, b = model(one), model(two)
    L, n_obj = one["token_mask"].shape[1], one["obj_mask"].shape[1]
    close(a.particles, b.particles[:1])
    close(a.log_weights, b.log_weights[:1])
    close(a.subject_attn, b.subject_attn[:1, :L])
    close(a.relation_attn, b.relation_attn[:1, :, :L])
    close(a.object_belief, b.object_belief[:1, :, :n_obj])
    close(a.subject_belief, b.subject_belief[:1, :n_obj])
    close(a.recovery_loss, b.recovery_loss[:1])


@pytest.mark.parametrize("recipe", [False, True])
def test_an_empty_instruction_reads_no_words_and_changes_no_other_example(recipe):
    # recipe: the shipped recipes' switches on the parser, the slots and the particles.
    switches = ("subject_slot", "relation_supervision", "eval_exclude_subject")
    switches += ("eval_close_duplicates", "relation_factor", "between_factor", "free_space", "anchored_decoder")
    config = small_config(particles=False, **{name: recipe for name in switches})
    examples = [make_example(config, seed=s, n_tokens=n) for s, n in ((1, 5), (2, 6), (3, 7))]
    empty = make_example(config, seed=2, n_tokens=0)
    model = ParagonModel(config).eval()
    full, holed = collate(examples), collate([examples[0], empty, examples[2]])
    a, b = model(full), model(holed)
    for name in ("particles", "log_weights", "subject_belief", "object_belief", "recovery_loss"):
        close(getattr(a, name)[[0, 2]], getattr(b, name)[[0, 2]])
        assert torch.isfinite(getattr(b, name)[1]).all(), name
    assert not b.subject_attn[1].any() and not b.object_attn[1].any() and not b.relation_attn[1].any()
    loss, _ = paragon_loss(model.train()(holed), holed, config)
    assert torch.isfinite(loss)


# ---- determinism ---------------------------------------------------------------------------------


def test_determinism_under_a_seed(config, batch):
    def run(seed):
        torch.manual_seed(0)
        model = ParagonModel(config).train()
        torch.manual_seed(seed)
        return model(batch)

    a, b, c = run(1), run(1), run(2)
    assert torch.equal(a.particles, b.particles) and torch.equal(a.log_weights, b.log_weights)
    assert not torch.equal(a.particles, c.particles)
    torch.manual_seed(0)
    model = ParagonModel(config)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(model(batch, generator=g1).particles, model(batch, generator=g2).particles)


# ---- soft resampling and gradients ---------------------------------------------------------


def test_a_gated_slot_never_reaches_the_target(config, batch):
    gnn = ParticleGNN(config).eval()
    B, N = batch["obj_mask"].shape[0], config.num_slots
    h0 = 0.2 * torch.randn(B, N + 1, config.num_particles, config.particle_dim)
    belief = torch.softmax(torch.randn(B, N, batch["obj_mask"].shape[1]), dim=-1)
    gate = torch.tensor([1.0, 0.0, 1.0, 0.0])[:N].expand(B, N)
    args = (batch["obj_pos"], batch["obj_box"], batch["obj_mask"])

    def run(rel):
        g = torch.Generator().manual_seed(0)
        return gnn(rel, belief, *args, alpha=0.5, generator=g, h0=h0, slot_weight=gate)

    rel = torch.randn(B, N, config.word_dim)
    changed_gated, changed_open = rel.clone(), rel.clone()
    changed_gated[:, 1] = torch.randn(B, config.word_dim)
    changed_open[:, 0] = torch.randn(B, config.word_dim)
    for a, b in zip(run(rel), run(changed_gated)):
        close(a, b)  # slot 1 is gated: its relation changes nothing
    assert not torch.allclose(run(rel)[0], run(changed_open)[0])


SHIPPED_SMALL = ParagonConfig(**SMALL_DIMS)  # the shipped model's switches (the defaults), small


@pytest.mark.parametrize(
    "config",
    [
        SHIPPED_SMALL.replace(eval_particles=8),  # K a multiple of 4: the factors run on blocks too
        SHIPPED_SMALL.replace(eval_particles=10),
        SHIPPED_SMALL.replace(eval_particles=8, alpha_eval=0.5),
        SHIPPED_SMALL.replace(eval_particles=8, num_slots=1),  # V = 2: the fewest rows
        small_config(),  # the paper's switches
        small_config(resampling=False),
        small_config(particles=False),  # K = 1
    ],
    ids=["shipped", "shipped-k10", "shipped-soft", "one-slot", "paper", "no-resampling", "no-particles"],
)
def test_evaluation_without_autograd_gives_the_differentiable_path_to_the_last_bit(config, monkeypatch):
    """Without autograd the GNN computes each distinct resampled particle once, on blocks of
    rows, with in-place steps, and the factors' networks on blocks of examples
    (``ParticleGNN.iterate_blocked``): the particles and weights are those of the differentiable
    path to the last bit, with blocks of a few rows and with the whole batch in one block."""
    torch.manual_seed(0)
    model = ParagonModel(config).eval()
    for batch in (make_batch(config, batch_size=5), make_batch(config, batch_size=1)):

        def run(batch=batch):
            return model(batch, alpha=config.alpha(False), generator=torch.Generator().manual_seed(3))

        with torch.enable_grad():
            expected = run()
        for rows in (16, 4096):
            monkeypatch.setattr(gnn_module, "BLOCK_ROWS", rows)
            with torch.inference_mode():
                got = run()
            assert torch.equal(got.particles, expected.particles)
            assert torch.equal(got.log_weights, expected.log_weights)


def test_the_anchored_decoder_offsets_particles_from_the_observed_references(config, batch):
    gnn = ParticleGNN(config.replace(anchored_decoder=True)).eval()
    torch.nn.init.zeros_(gnn.decoder.weight)  # no offset: every particle sits on its anchor
    torch.nn.init.zeros_(gnn.decoder.bias)
    B, N, n_obj = batch["obj_mask"].shape[0], config.num_slots, batch["obj_mask"].shape[1]
    belief = torch.zeros(B, N, n_obj)
    belief[:, :, 0], belief[:, 1, 0], belief[:, 1, 1] = 1.0, 0.0, 1.0  # slot 1 sees object 1, the others object 0
    gate = torch.zeros(B, N)
    gate[:, :2] = 1.0  # slots 0 and 1 are references
    rel = torch.randn(B, N, config.word_dim)
    pos = batch["obj_pos"].clamp(-0.9, 0.9)
    particles, _ = gnn(rel, belief, pos, batch["obj_box"], batch["obj_mask"], alpha=1.0, slot_weight=gate)
    expected = (pos[:, 0] + pos[:, 1]) / 2  # the mean of the two references, for every particle
    close(particles, expected[:, None].expand_as(particles))


def test_the_free_space_factor_weighs_down_placements_on_objects_and_off_the_table(config):
    gnn = ParticleGNN(config.replace(free_space=True))
    obj_pos = torch.tensor([[[0.0, 0.0], [0.5, 0.5]]])  # (1, 2, 2): object 0 is the one moved
    radius, mask, subject = torch.tensor([[0.03, 0.04]]), torch.ones(1, 2), torch.tensor([[1.0, 0.0]])
    bounds = torch.tensor([[-0.3, 0.3, -0.2, 0.2]])
    x = torch.tensor([[[0.0, 0.0], [0.5, 0.5], [-0.5, 0.5], [0.999, 0.0]]])  # own spot, on object 1, free, off
    phi = gnn.free_space(x, obj_pos, radius, mask, subject, bounds)[0]
    assert phi[0] > -0.01 and phi[2] > -0.01  # the moved object leaves its own spot free
    assert phi[1] < -5 and phi[3] < -5


def test_the_free_space_factor_ignores_padded_objects(config):
    one, two = padded_pair(config)
    n_obj = one["obj_mask"].shape[1]
    two["obj_pos"][0, n_obj:], two["obj_radius"][0, n_obj:] = 0.0, 5.0  # a huge object where padding is
    gnn = ParticleGNN(config.replace(free_space=True))
    x = torch.rand(1, 8, 2) * 2 - 1
    subject = torch.zeros(2, two["obj_mask"].shape[1])
    subject[:, 0] = 1.0

    def phi(b, n):
        return gnn.free_space(x.expand(n, -1, -1), b["obj_pos"], b["obj_radius"], b["obj_mask"].float(),
                              subject[:n, : b["obj_mask"].shape[1]], b["bounds"])  # fmt: skip

    close(phi(one, 1), phi(two, 2)[:1])


def test_the_free_space_factor_only_reweighs(config, batch):
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    torch.manual_seed(0)
    plain = ParagonModel(config).eval()
    free = ParagonModel(config.replace(free_space=True)).eval()
    free.load_state_dict(plain.state_dict())
    a, b = plain(batch, generator=g()), free(batch, generator=g())
    close(a.particles, b.particles)
    assert not torch.allclose(a.log_weights, b.log_weights)
    close(b.log_weights.exp().sum(dim=-1), torch.ones(b.log_weights.shape[0]))
    particles = b.particles.detach().requires_grad_()
    phi = free.gnn.free_space(
        particles,
        batch["obj_pos"],
        batch["obj_radius"],
        batch["obj_mask"].float(),
        b.subject_belief.detach(),
        batch["bounds"],
    )
    assert not phi.requires_grad  # no gradient moves a particle to silence it
    without = {k: v for k, v in batch.items() if k != "obj_radius"}
    with pytest.raises(ValueError, match="obj_radius"):
        free(without)


def test_the_free_space_factor_has_sharper_edges_in_eval_mode_when_asked(config):
    gnn = ParticleGNN(config.replace(free_space=True, free_space_eval_temperature=0.0005))
    obj_pos = torch.tensor([[[0.0, 0.0], [0.0, 0.5]]])  # (1, 2, 2): object 0 is the one moved
    radius, mask, subject = torch.tensor([[0.02, 0.02]]), torch.ones(1, 2), torch.tensor([[1.0, 0.0]])
    bounds = torch.tensor([[-0.3, 0.3, -0.2, 0.2]])
    edge = (0.04 + COLLISION_CLEARANCE) / 0.2  # normalised y where the moved object would touch object 1
    x = torch.tensor([[[0.0, 0.5 - edge + 0.005], [0.0, 0.5 - edge - 0.05]]])  # 1 mm too close, well clear
    soft = gnn.train().free_space(x, obj_pos, radius, mask, subject, bounds)[0]
    sharp = gnn.eval().free_space(x, obj_pos, radius, mask, subject, bounds)[0]
    assert sharp[0] < soft[0] < -0.5 and sharp[0] < -2
    assert sharp[1] > -1e-3 and soft[1] > -0.2


def test_free_space_sampling_moves_the_weight_off_objects_beside_the_particles(config):
    gnn = ParticleGNN(config.replace(free_space=True, free_space_sampling=0.2))
    obj_pos = torch.tensor([[[0.0, 0.0], [0.5, 0.5]]])  # (1, 2, 2): object 0 is the one moved
    radius, mask, subject = torch.tensor([[0.01, 0.01]]), torch.ones(1, 2), torch.tensor([[1.0, 0.0]])
    bounds = torch.tensor([[-0.3, 0.3, -0.2, 0.2]])

    def phi(x, seen=None):
        return gnn.free_space(x, obj_pos, radius, mask, subject, bounds)

    particles = torch.tensor([[[0.5, 0.5], [-0.5, -0.5]]]).repeat(1, 32, 1)  # (1, 64, 2): on object 1, free
    log_w = torch.log(torch.tensor([[0.9, 0.1]]).repeat(1, 32) / 32)
    seen = torch.zeros(1, 1, 64, 2)  # (B, N, K, 2): the one reference each particle observes
    assert phi(particles[:, :1])[0, 0] < -5
    x, new_log_w = gnn.sample_free_space(particles, log_w, seen, phi, torch.Generator().manual_seed(0))
    assert x.shape == particles.shape and new_log_w.shape == log_w.shape
    close(new_log_w.exp().sum(dim=-1), torch.ones(1))
    w, on_object = new_log_w.exp()[0], phi(x)[0] < -3
    assert on_object.any() and w[on_object].sum() < 0.01  # draws on the object weigh nothing
    near_first = (x[0] - particles[0, 0]).norm(dim=-1) < 0.8
    assert w[near_first].sum() > 0.5  # the weight stays with the heavy particle, beside the object


def test_free_space_sampling_acts_in_eval_mode_only_and_is_seeded(config, batch):
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    torch.manual_seed(0)
    free = ParagonModel(config.replace(free_space=True))
    sampled = ParagonModel(config.replace(free_space=True, free_space_sampling=0.05))
    sampled.load_state_dict(free.state_dict())
    close(free(batch, generator=g()).particles, sampled(batch, generator=g()).particles)  # training mode
    a, b = free.eval()(batch, generator=g()), sampled.eval()(batch, generator=g())
    assert a.particles.shape == b.particles.shape and not torch.allclose(a.particles, b.particles)
    close(b.log_weights.exp().sum(dim=-1), torch.ones(b.log_weights.shape[0]))
    close(b.particles, sampled(batch, generator=g()).particles)


# ---- relation factor ------------------------------------------------------------------------


def test_the_relation_factor_is_a_gated_log_indicator_that_only_reweighs():
    factor = RelationFactor(word_dim=6, dim=16)
    x = torch.randn(2, 5, 2, requires_grad=True)  # (B, K, 2)
    seen, rel = torch.randn(2, 3, 5, 2), torch.randn(2, 3, 6)  # (B, N, K, 2), (B, N, Dw)
    out = factor(x, seen, rel, torch.tensor([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]))
    assert out.shape == (2, 5) and (out <= 0).all() and (out[1] == 0).all()  # no slot: no factor
    close(out[0], factor(x, seen[:, :2], rel[:, :2], torch.ones(2, 2))[0])  # a gated slot adds nothing
    out.sum().backward()
    assert x.grad is None  # the placements are detached: the factor reweighs, it does not move them
    assert factor.offset.weight.grad.abs().sum() > 0


def test_the_relation_factor_learns_a_relations_shape_from_the_relation_module():
    """Trained on points labelled by ``pair_margin``, the factor tells "left of" from the rest
    on points it never saw (the geometry ``paragon.batches.factor_targets`` teaches)."""
    torch.manual_seed(0)
    frame, half = Frame(right=(1.0, 0.0), away=(0.0, 1.0)), 0.35  # metres per normalised unit

    def points(n):
        offsets = (torch.rand(n, 2) * 2 - 1) * 0.55  # metres around a reference at the origin
        labels = pair_margin("left", offsets.double().numpy(), (0.0, 0.0), 0.03, 0.03, frame) > 0
        return (offsets / half)[None, None], torch.as_tensor(labels, dtype=torch.float32)[None, None]

    factor, rel = RelationFactor(word_dim=4, dim=32), torch.ones(1, 1, 4)
    optimiser = torch.optim.Adam(factor.parameters(), lr=1e-2)
    for _ in range(300):
        offsets, labels = points(128)
        loss = F.binary_cross_entropy_with_logits(factor.logits(offsets, rel), labels)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    offsets, labels = points(1000)
    said = factor.logits(offsets, rel) > 0
    holds = labels.bool()
    assert holds.any() and (said[holds].float().mean() > 0.85) and ((~said[~holds]).float().mean() > 0.95)


def test_the_between_factor_learns_between_from_the_relation_module_and_is_symmetric():
    """Trained on points labelled by ``between_margin`` around random pairs of objects, the
    factor tells "between" from the rest on pairs and points it never saw, either way round."""
    torch.manual_seed(0)
    half = 0.35  # metres per normalised unit

    def points(n):
        a, b = (torch.rand(n, 2) * 2 - 1) * 0.3, (torch.rand(n, 2) * 2 - 1) * 0.3  # metres
        x = (a + b) / 2 + (torch.rand(n, 2) - 0.5) * (b - a).norm(dim=-1, keepdim=True)  # around the midpoint
        x64, a64, b64 = (t.double().numpy() for t in (x, a, b))
        labels = [between_margin(x64[i : i + 1], a64[i], b64[i])[0] > 0 for i in range(n)]
        return x / half, a / half, b / half, torch.tensor(labels, dtype=torch.float32)

    factor = BetweenFactor(dim=32)
    optimiser = torch.optim.Adam(factor.parameters(), lr=1e-2)
    for _ in range(400):
        x, a, b, labels = points(256)
        loss = F.binary_cross_entropy_with_logits(factor.logits(x, a, b), labels)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    x, a, b, labels = points(2000)
    said, holds = factor.logits(x, a, b) > 0, labels.bool()
    assert holds.float().mean() > 0.1 and said[holds].float().mean() > 0.85 and (~said[~holds]).float().mean() > 0.9
    close(BetweenFactor.features(x, a, b), BetweenFactor.features(x, b, a))


def test_the_between_factor_joins_only_pairs_of_slots_that_both_name_between():
    factor = BetweenFactor(dim=8)
    B, N, K = 2, 3, 5
    x, seen = torch.rand(B, K, 2) - 0.5, torch.rand(B, N, K, 2) - 0.5
    moved = seen.clone()
    moved[:, 2] = torch.rand(B, K, 2) - 0.5
    one_end = torch.tensor([1.0, 1.0, 0.0]).expand(B, N)  # slots 0 and 1 say "between", slot 2 not
    close(factor(x, seen, one_end), factor(x, moved, one_end))  # slot 2's object changes nothing
    assert not torch.allclose(factor(x, seen, one_end.flip(-1)), factor(x, moved, one_end.flip(-1)))
    close(factor(x, seen, torch.tensor([1.0, 0.0, 0.0]).expand(B, N)), torch.zeros(B, K))  # one end alone: no pair


def test_the_relation_factor_reweighs_by_the_objects_each_particle_observes(config):
    """With one object every context particle observes it; the weights are the plain GNN's
    times the factor at (placement - object), and the draws of free-space sampling are weighed
    against the references their own particle observed."""
    B, N, K = 1, 2, config.num_particles
    rel, belief = torch.randn(B, N, config.word_dim), torch.ones(B, N, 1)
    pos, box, mask = (
        torch.tensor([[[0.2, -0.1]]]),
        torch.tensor([[[0.4, 0.4, 0.6, 0.6]]]),
        torch.ones(B, 1, dtype=torch.bool),
    )
    plain = ParticleGNN(config.replace(resampling=False))
    with_factor = ParticleGNN(config.replace(resampling=False, relation_factor=True))
    with_factor.load_state_dict(plain.state_dict(), strict=False)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    x, log_w = plain(rel, belief, pos, box, mask, alpha=0.5, generator=g())
    x2, log_w2 = with_factor(rel, belief, pos, box, mask, alpha=0.5, generator=g())
    close(x, x2)
    seen = pos[:, None].expand(B, N, K, 2)
    close(log_w2, torch.log_softmax(log_w + with_factor.relation(x, seen, rel, torch.ones(B, N)), dim=-1))
    picks = []
    phi = lambda x, seen: picks.append(seen) or x.new_zeros(x.shape[:2])  # noqa: E731
    seen = torch.randn(B, N, K, 2)
    with_factor.eval().sample_free_space(x, log_w, seen, phi, torch.Generator().manual_seed(0))
    observed = picks[0]
    assert observed.shape == (B, N, K, 2)
    assert all(any(torch.equal(observed[0, :, j], seen[0, :, k]) for k in range(K)) for j in range(K))


def test_eval_particles_sets_k_in_eval_mode_only(config, batch):
    model = ParagonModel(config.replace(eval_particles=24))
    assert model(batch).particles.shape[1] == config.num_particles  # training mode
    out = model.eval()(batch)
    assert out.particles.shape[1] == 24 and out.log_weights.shape[1] == 24
    close(out.log_weights.exp().sum(dim=-1), torch.ones(out.log_weights.shape[0]))
    assert ParagonModel(config.replace(eval_particles=24, particles=False)).eval()(batch).particles.shape[1] == 1


def test_soft_resampling_weights_and_gradients():
    log_w = torch.log_softmax(torch.randn(4, 16), dim=-1).requires_grad_()
    g = torch.Generator().manual_seed(0)
    ancestors, new = soft_resample(log_w, 0.5, g)
    assert ancestors.shape == (4, 16) and ancestors.dtype == torch.long
    w, q = log_w.exp(), 0.5 * log_w.exp() + 0.5 / 16
    expected = torch.log_softmax((w / q).log().gather(1, ancestors), dim=-1)
    close(new, expected)
    (new * torch.randn(4, 16)).sum().backward()
    assert log_w.grad.abs().sum() > 0  # alpha < 1: the new weights depend on the old ones
    _, hard = soft_resample(log_w, 1.0, g)
    close(hard, torch.full((4, 16), -math.log(16)))  # alpha = 1: plain resampling, uniform weights


def test_gradients_flow_through_soft_resampling(config, batch):
    gnn = ParticleGNN(config)
    B, V, K, D = 3, config.num_slots + 1, config.num_particles, config.particle_dim
    n_obj = batch["obj_mask"].shape[1]
    args = (batch["obj_pos"], batch["obj_box"], batch["obj_mask"])

    def grads(alpha, weights_only):
        rel = torch.randn(B, config.num_slots, config.word_dim, requires_grad=True)
        h0 = (0.2 * torch.randn(B, V, K, D)).requires_grad_()
        belief = torch.softmax(torch.randn(B, config.num_slots, n_obj), dim=-1).requires_grad_()
        particles, log_w = gnn(rel, belief, *args, alpha=alpha, generator=torch.Generator().manual_seed(0), h0=h0)
        loss = (
            (log_w * torch.arange(K)).sum()
            if weights_only
            else mixture_nll(particles, log_w, batch["target_pos"], 0.12).sum()
        )
        loss.backward()
        return rel.grad.abs().sum(), h0.grad.abs().sum(), belief.grad.abs().sum()

    rel_grad, h_grad, belief_grad = grads(0.5, weights_only=False)
    assert rel_grad > 0 and h_grad > 0 and belief_grad > 0
    rel_grad, _, belief_grad = grads(0.5, weights_only=True)
    assert rel_grad > 0 and belief_grad > 0  # through w / q and the observations' importance weights
    rel_grad, _, belief_grad = grads(1.0, weights_only=True)
    assert rel_grad == 0 and belief_grad == 0  # hard resampling: the final weights carry no gradient


# ---- ablations -----------------------------------------------------------------------------------


def test_no_particles_is_one_deterministic_particle(config, batch):
    model = ParagonModel(config.replace(particles=False)).eval()
    torch.manual_seed(0)
    a = model(batch, alpha=0.5)
    torch.manual_seed(1)
    b = model(batch, alpha=0.5)
    assert a.particles.shape == (3, 1, 2) and (a.log_weights == 0).all()
    assert torch.equal(a.particles, b.particles)  # zero init, nothing to resample
    particles = ParagonModel(config).eval()
    torch.manual_seed(0)
    c = particles(batch)
    torch.manual_seed(1)
    assert not torch.equal(c.particles, particles(batch).particles)


def test_resampling_switch(config, batch, monkeypatch):
    import paragon.gnn as gnn

    calls = []

    def counting(*args):
        calls.append(1)
        return soft_resample(*args)

    monkeypatch.setattr(gnn, "soft_resample", counting)
    torch.manual_seed(0)
    with_resampling = ParagonModel(config).eval()
    torch.manual_seed(0)
    without = ParagonModel(config.replace(resampling=False)).eval()
    a = with_resampling(batch)
    assert len(calls) == config.gnn_iters
    close(a.log_weights, torch.full_like(a.log_weights, -math.log(config.num_particles)))  # alpha_eval = 1
    b = without(batch)
    assert len(calls) == config.gnn_iters
    assert b.log_weights.std(dim=-1).min() > 0


def test_no_soft_parsing_uses_one_sentence_embedding(config, batch):
    model = ParagonModel(config.replace(soft_parsing=False))
    assert model.parser is None
    out = model(batch, alpha=0.5)
    mask = batch["token_mask"]
    uniform = mask / mask.sum(-1, keepdim=True)
    close(out.subject_attn, uniform)
    close(out.relation_attn, uniform[:, None].expand_as(out.relation_attn))
    assert (out.recovery_loss == 0).all()
    close(out.object_belief, out.subject_belief[:, None].expand_as(out.object_belief))  # same phrase
    full = sum(p.numel() for p in ParagonModel(config).parameters())
    assert sum(p.numel() for p in model.parameters()) < full


def test_alpha_defaults_follow_the_mode(config, batch, monkeypatch):
    seen = []
    original = ParticleGNN.forward

    def spy(self, *args, **kwargs):
        seen.append(args[5])
        return original(self, *args, **kwargs)

    monkeypatch.setattr(ParticleGNN, "forward", spy)
    model = ParagonModel(config)
    model.train()(batch)
    model.eval()(batch)
    model(batch, alpha=0.3)
    assert seen == [0.5, 1.0, 0.3]


def test_a_few_steps_fit_a_batch(config):
    torch.manual_seed(0)
    config = config.replace(subject_supervision=True)
    batch = make_batch(config, batch_size=4, seed=3)
    model = ParagonModel(config)
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        loss, parts = paragon_loss(model(batch), batch, config)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(parts["loss"].item())
    assert set(parts) == {"nll", "recovery", "subject", "loss"}
    assert sum(losses[-5:]) < 0.5 * sum(losses[:5])


# ---- parts a fine-tuning run adds -----------------------------------------------------------


def test_added_relation_adapter_and_grounding_position_keep_the_parents_function(config, batch):
    from paragon.checkpoint import load_parent

    torch.manual_seed(0)
    parent = ParagonModel(config).eval()
    child = ParagonModel(config.replace(relation_adapter=8, grounding_position=True, parser_words=True)).eval()
    load_parent(child, parent.state_dict(), "parent.pt")
    a = parent(batch, generator=torch.Generator().manual_seed(3))
    b = child(batch, generator=torch.Generator().manual_seed(3))
    close(a.particles, b.particles)
    close(a.log_weights, b.log_weights)
    close(a.object_belief, b.object_belief)


def test_the_added_parts_learn(config, batch):
    torch.manual_seed(0)
    model = ParagonModel(config.replace(relation_adapter=8, grounding_position=True, parser_words=True)).train()
    loss, _ = paragon_loss(model(batch, generator=torch.Generator().manual_seed(1)), batch, model.config)
    loss.backward()
    assert model.relation_adapter.net[-1].weight.grad.abs().sum() > 0
    assert model.grounding.position.weight.grad.abs().sum() > 0
    assert model.parser.mpnn.words[1].weight.grad.abs().sum() > 0


def test_grounding_position_prefers_one_direction_among_matching_objects(config):
    grounding = Grounding(config.replace(grounding_position=True))
    phrase = torch.randn(1, 1, config.word_dim)
    obj_feat = torch.randn(1, 1, config.visual_dim).expand(1, 3, -1)  # three identical-looking objects
    geom = torch.zeros(1, 3, 6)
    geom[0, :, 0] = torch.tensor([-0.5, 0.0, 0.5])  # left to right
    mask = torch.ones(1, 3, dtype=torch.bool)
    _, belief = grounding(phrase, obj_feat, mask, geom)
    close(belief, torch.full_like(belief, 1 / 3))  # added as zero: no preference yet
    with torch.no_grad():
        t = torch.nn.functional.normalize(grounding.text(phrase), dim=-1)[0, 0]  # (G,)
        grounding.position.weight[:, 0] = -5.0 * t  # this phrase now means "the one on the left"
    _, belief = grounding(phrase, obj_feat, mask, geom)
    assert belief[0, 0].argmax() == 0 and belief[0, 0, 0] > 0.9
    with pytest.raises(ValueError, match="obj_geom"):
        grounding(phrase, obj_feat, mask)


def test_a_parent_that_does_not_fit_is_a_clear_error(config):
    from paragon.checkpoint import load_parent

    parent = ParagonModel(config.replace(relation_adapter=8)).state_dict()
    with pytest.raises(ValueError, match="adds or removes a part.*unexpected.*relation_adapter"):
        load_parent(ParagonModel(config), parent, "parent.pt")
    with pytest.raises(ValueError, match="changes its shape"):
        load_parent(ParagonModel(config.replace(relation_adapter=16)), parent, "parent.pt")
    child = ParagonModel(config.replace(relation_adapter=8))
    del parent["grounding.text.1.weight"]
    with pytest.raises(ValueError, match="missing.*grounding.text.1.weight"):
        load_parent(child, parent, "parent.pt")


def test_masked_softmax_of_an_empty_row_is_zero():
    out = masked_softmax(torch.randn(2, 3), torch.tensor([[True, False, True], [False, False, False]]))
    close(out[0].sum(), torch.tensor(1.0))
    assert (out[1] == 0).all() and out[0, 1] == 0


def test_the_gnn_loops_over_the_factors_that_are_on_in_a_fixed_order(config):
    from paragon.factors import BetweenFactor, FreeSpaceFactor, RelationFactor, TargetFactor

    shipped = config.replace(free_space=True, relation_factor=True, relation_supervision=True, between_factor=True)
    gnn = ParticleGNN(shipped)
    assert [type(f) for f in gnn.train().factors()] == [FreeSpaceFactor, RelationFactor, BetweenFactor]
    assert all(isinstance(f, TargetFactor) for f in gnn.factors())
    assert [type(f) for f in ParticleGNN(shipped.replace(eval_free_space=False)).eval().factors()] == [
        RelationFactor,
        BetweenFactor,
    ]
    assert ParticleGNN(config).factors() == []
