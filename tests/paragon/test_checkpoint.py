"""Checkpoints made by earlier versions of the code still load and compute what they did."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from paragon.checkpoint import load_checkpoint
from tests.paragon.factories import make_batch

# A tiny copy of the shipped recipe trained four steps by the code before the restructuring of
# issue #31 (its optimiser state left out to keep the file small).
MAIN_CHECKPOINT = Path(__file__).parents[1] / "fixtures" / "checkpoints" / "main-shipped-tiny.pt"


def test_a_checkpoint_of_the_code_before_the_restructuring_loads_and_predicts_as_it_did() -> None:
    checkpoint = load_checkpoint(MAIN_CHECKPOINT)
    with torch.no_grad():
        out = checkpoint.model(make_batch(checkpoint.config), generator=torch.Generator().manual_seed(0))
    assert float(out.particles.double().sum()) == pytest.approx(-4.06384759163484, rel=1e-5)
    mean = (out.log_weights.double().exp() * out.particles.double().sum(-1)).sum()
    assert float(mean) == pytest.approx(-0.19971041529830302, rel=1e-5)


def test_a_checkpoint_trained_with_a_removed_switch_is_refused_naming_it(tmp_path: Path) -> None:
    state = torch.load(MAIN_CHECKPOINT, weights_only=False)
    state["model_config"]["relation_binding"] = True
    torch.save(state, tmp_path / "bound.pt")
    with pytest.raises(ValueError, match="relation_binding=True was removed"):
        load_checkpoint(tmp_path / "bound.pt")
