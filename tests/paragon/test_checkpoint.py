"""Checkpoints made by earlier versions of the code still load and compute what they did."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from paragon.checkpoint import (
    PRETRAINED,
    PRETRAINED_PATH,
    RESUME_ONLY,
    export_weights,
    load_checkpoint,
    resolve_checkpoint,
    workspace_path,
)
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


def test_exported_weights_leave_out_the_resume_state_and_predict_the_same(tmp_path: Path) -> None:
    source = tmp_path / "full.pt"
    state = torch.load(MAIN_CHECKPOINT, weights_only=False)
    state["optimizer_state"] = {"state": {}, "param_groups": []}
    torch.save(state, source)
    exported = export_weights(source, tmp_path / "out" / "shared.pt", "shared-model")
    assert not set(RESUME_ONLY) & set(exported)
    assert exported["run_id"] == "shared-model"
    assert exported["exported_from"] == {"run_id": state["run_id"], "step": state["step"]}
    before, after = load_checkpoint(source), load_checkpoint(tmp_path / "out" / "shared.pt")
    with torch.no_grad():
        a = before.model(make_batch(before.config), generator=torch.Generator().manual_seed(0))
        b = after.model(make_batch(after.config), generator=torch.Generator().manual_seed(0))
    assert torch.equal(a.particles, b.particles) and torch.equal(a.log_weights, b.log_weights)
    assert not list((tmp_path / "out").glob("*.tmp"))


def test_exporting_what_is_not_a_checkpoint_is_refused(tmp_path: Path) -> None:
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a paragon checkpoint"):
        export_weights(tmp_path / "other.pt", tmp_path / "out.pt", "x")
    assert not (tmp_path / "out.pt").exists()


def test_pretrained_names_the_shipped_checkpoint_and_a_workspace_records_it_by_that_name(make_workspace) -> None:
    ws = make_workspace()
    path = resolve_checkpoint(ws, PRETRAINED)
    assert path == PRETRAINED_PATH and path.is_file()
    assert workspace_path(ws, path) == PRETRAINED
    assert resolve_checkpoint(ws, workspace_path(ws, path)) == path
