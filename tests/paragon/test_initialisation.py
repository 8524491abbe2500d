"""Initial weights from an explicit generator: reproducible, independent of torch's global
state, drawn like torch's own layer defaults, with the parts fine-tuning adds at zero."""

from __future__ import annotations

import torch

from paragon.initialisation import initial_model
from paragon.modeling_paragon import ParagonModel
from tests.paragon.factories import small_config

ADDED = small_config(parser_words=True, relation_adapter=8, grounding_position=True)


def weights(seed: int, config=ADDED) -> dict[str, torch.Tensor]:
    return initial_model(config, torch.Generator().manual_seed(seed)).state_dict()


def test_the_same_seed_gives_the_same_weights_and_the_global_state_is_left_alone() -> None:
    torch.manual_seed(7)
    before = torch.get_rng_state()
    a = weights(3)
    assert torch.equal(torch.get_rng_state(), before)
    torch.manual_seed(99)  # the global state does not matter either
    b = weights(3)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    c = weights(4)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_every_weight_is_drawn_and_follows_torchs_layer_defaults() -> None:
    drawn, default = weights(0), ParagonModel(ADDED).state_dict()
    assert drawn.keys() == default.keys()
    for name, value in drawn.items():
        assert torch.isfinite(value).all(), name
        assert value.shape == default[name].shape, name
        if default[name].numel() > 64:  # the same distribution: the same spread, within sampling error
            ratio = value.float().std() / default[name].float().std().clamp(min=1e-12)
            assert default[name].float().std() == 0 or 0.7 < ratio < 1.4, name
    for zero in ("parser.mpnn.words.1.weight", "relation_adapter.net.3.weight", "grounding.position.weight"):
        assert not drawn[zero].any(), zero  # parts fine-tuning adds start as the identity
    assert (drawn["parser.mpnn.pos_emb.weight"][0] == 0).all()  # the padding row
