"""The shipped model's behaviour, pinned: a tiny copy of the shipped recipe trained with a fixed
seed gives the same losses, weights and evaluation figures as when these numbers were recorded.

A refactoring of the model or the training code must keep them (a change that is meant to alter
them re-records them and says why in its commit). The figures hold for the CPU torch build of
the project's set-up (ops are deterministic on one thread); weights are compared through their
per-tensor sums, to a relative 1e-5.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from paragon.checkpoint import load_checkpoint
from paragon.data import DataSelection
from paragon.evaluation import evaluate
from paragon.recipe import DataRecipe, Recipe, TrainConfig, load_recipe
from paragon.training import train
from paragon_data.workspace import Workspace
from tests.paragon.workspaces import copy_workspace, generated_source, tiny_sizes

# Recorded on main before the restructuring of issue #31 (tiny shipped recipe, seed 5, 4 steps):
# losses 53.3196, 40.5846, 53.1757, 32.3362; |w| sum 6146.4015; success 0.21707 overall. Every
# step of the restructuring reproduced them with bit-identical weights until the initial weights
# came from an explicit generator (paragon.initialisation) instead of torch's global state: the
# same distributions drawn from another stream, so these figures were recorded again then.
LOSSES = [51.749507904052734, 35.96475601196289, 40.20683288574219, 39.26577377319336]
SUCCESS = {"overall:all": 0.20566986197965237, "category:comp": 0.1418227735691654,
           "category:comp*": 0.3534892396392184, "category:single": 0.1496883358135997}  # fmt: skip
WEIGHT_SUM = 6146.718866614479  # the sum of |w| over every weight tensor


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    base = tmp_path_factory.getbasetemp()
    return copy_workspace(generated_source(base), tmp_path_factory.mktemp("behaviour") / "ws")


def pinned_recipe(clip: Path) -> Recipe:
    """The shipped recipe's model at the unit tests' sizes, four steps of four examples."""
    model = {**load_recipe("pretrain").model_config().to_dict(), **tiny_sizes(clip), "eval_particles": 16}
    train = TrainConfig(
        max_steps=4, batch_size=4, log_every=1, checkpoint_every=4, warmup_steps=0, keep_checkpoints=0, seed=5
    )
    return Recipe(name="pinned", data=DataRecipe(), train=train, model=model)


@pytest.mark.slow
def test_the_same_seed_and_recipe_give_the_recorded_losses_weights_and_figures(ws: Workspace, clip: Path) -> None:
    result = train(ws, pinned_recipe(clip), progress=False)
    with ws.connect(read_only=True) as con:
        losses = [r[0] for r in con.execute(
            "SELECT loss FROM training_log WHERE run_id = ? ORDER BY step", [result.run_id]
        ).fetchall()]  # fmt: skip
    weights = load_checkpoint(result.checkpoint).model.state_dict()
    weight_sum = sum(float(v.double().abs().sum()) for v in weights.values() if v.is_floating_point())
    figures = evaluate(ws, result.checkpoint, DataSelection(split="test"), repeats=2, seed=1, store=False)
    success = {f"{m.group_kind}:{m.group_name}": m.success for m in figures.metrics}
    assert losses == pytest.approx(LOSSES, rel=1e-5)
    assert weight_sum == pytest.approx(WEIGHT_SUM, rel=1e-5)
    assert {k: success[k] for k in SUCCESS} == pytest.approx(SUCCESS, abs=1e-6)
