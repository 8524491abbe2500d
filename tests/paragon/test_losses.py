import math

import torch

from paragon.losses import mixture_nll, paragon_loss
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
