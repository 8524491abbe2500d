"""Recipes, batched training, checkpoints, the training log and resumption."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from finetune import recipes
from paragon.averaging import WeightAverage
from paragon.checkpoint import load_checkpoint, resolve_checkpoint
from paragon.recipe import Recipe, TrainConfig, load_recipe, recipe_path
from paragon.training import batch_indices, step_examples, train
from paragon_data.workspace import Workspace
from tests.paragon.workspaces import copy_workspace, generated_source, tiny_recipe


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    base = tmp_path_factory.getbasetemp()
    return copy_workspace(generated_source(base), tmp_path_factory.mktemp("training") / "ws")


def test_shipped_recipes_load_by_name_and_path() -> None:
    names = sorted(p.name for p in recipes().iterdir() if p.name.endswith(".toml"))
    assert {"pretrain.toml", "pretrain_gpu.toml", "paper.toml"} <= set(names)
    cpu = load_recipe("pretrain")
    config = cpu.model_config()
    assert (config.num_particles, config.gnn_iters, config.particle_dim) == (16, 4, 64)
    assert config.subject_supervision and config.reference_supervision and config.relation_supervision
    assert cpu.train.device == "cpu" and cpu.data.split == "train" and cpu.data.source == "template"
    gpu = load_recipe("pretrain_gpu.toml")
    assert (gpu.model_config().num_particles, gpu.model_config().gnn_iters, gpu.train.device) == (100, 16, "cuda")
    assert load_recipe(str(recipe_path("pretrain"))) == cpu
    changed = load_recipe("pretrain", ["train.lr=0.01", "model.num_particles=4", "data.limit=10"])
    assert changed.train.lr == 0.01 and changed.model_config().num_particles == 4 and changed.data.limit == 10
    assert cpu.with_overrides(max_steps=7, device="cuda").train.max_steps == 7
    with pytest.raises(ValueError, match="no recipe"):
        load_recipe("nonexistent")
    with pytest.raises(ValueError, match="unknown key"):
        load_recipe("pretrain", ["train.learning_rate=1"])
    with pytest.raises(ValueError, match="num_particles"):
        load_recipe("pretrain", ["model.num_particles=0"])


def test_recipe_identity_ignores_bookkeeping_only() -> None:
    recipe = Recipe(name="r")
    selection = recipe.data.selection()
    same = recipe.with_overrides(max_steps=5, device="cuda", log_every=3)
    assert recipe.identity(None, selection) == same.identity(None, selection)
    assert recipe.identity(None, selection) != recipe.with_overrides(lr=0.5).identity(None, selection)
    assert recipe.identity(None, selection) != recipe.identity("checkpoints/x/best.pt", selection)


def test_schedule_and_batch_order_are_deterministic() -> None:
    cfg = TrainConfig(max_steps=100, lr=1.0, warmup_steps=10, schedule="cosine", min_lr_ratio=0.1)
    assert cfg.lr_at(0) == pytest.approx(0.1) and cfg.lr_at(9) == pytest.approx(1.0)
    assert cfg.lr_at(100) == pytest.approx(0.1) and cfg.lr_at(50) < cfg.lr_at(20)
    steps = [batch_indices(10, 4, s, seed=3) for s in range(5)]
    assert np.array_equal(steps[2], batch_indices(10, 4, 2, seed=3))
    first_epoch = np.concatenate(steps)[:10]
    assert sorted(first_epoch.tolist()) == list(range(10))  # an epoch visits every example once


def test_rehearsal_mixes_a_fixed_share_of_structured_examples_into_every_batch() -> None:
    human, structured = [f"h{i}" for i in range(10)], [f"s{i}" for i in range(50)]
    cfg = TrainConfig(batch_size=8)
    batches = [step_examples(human, structured, 0.25, cfg, s) for s in range(5)]
    assert all(len(b) == 8 and sum(x.startswith("s") for x in b) == 2 for b in batches)
    assert batches[3] == step_examples(human, structured, 0.25, cfg, 3)  # a resumed run draws the same
    first_epoch = [x for b in batches[:2] for x in b if x.startswith("h")][:10]
    assert sorted(first_epoch) == sorted(human)  # the human examples still go round epoch by epoch
    assert step_examples(human, [], 0.25, cfg, 0) == step_examples(human, structured, 0.0, cfg, 0)
    assert all(x.startswith("h") for x in step_examples(human, structured, 0.0, cfg, 0))
    with pytest.raises(ValueError, match="data.rehearsal"):
        Recipe.from_dict({"name": "r", "data": {"rehearsal": 1.0}})


def test_three_steps_checkpoint_log_and_resume(ws: Workspace, clip: Path) -> None:
    recipe = tiny_recipe(clip, name="tiny3")
    result = train(ws, recipe, progress=False)
    assert (result.start_step, result.step) == (0, 3)
    ckpt = torch.load(result.checkpoint, weights_only=False)
    assert ckpt["step"] == 3 and ckpt["run_id"] == result.run_id
    assert ckpt["recipe"] == recipe.to_dict() and ckpt["recipe"]["train"]["max_steps"] == 3
    assert ckpt["model_config"]["num_particles"] == 8 and "clip-text" in ckpt["encoder_id"]
    assert ckpt["data_selection"]["split"] == "train" and ckpt["data_selection"]["source"] == "template"
    assert {"model_state", "optimizer_state"} <= set(ckpt) and "rng" not in ckpt  # nothing draws from global state
    with ws.connect(read_only=True) as con:
        steps = [
            r[0]
            for r in con.execute(
                "SELECT step FROM training_log WHERE run_id = ? ORDER BY step", [result.run_id]
            ).fetchall()
        ]
        run = con.execute(
            "SELECT kind, status, last_step, recipe->>'$.name' FROM training_runs WHERE run_id = ?", [result.run_id]
        ).fetchone()
        saved = con.execute("SELECT step FROM checkpoints WHERE run_id = ? ORDER BY step", [result.run_id]).fetchall()
        parts = con.execute(
            "SELECT parts->>'$.nll', lr, samples_per_s FROM training_log WHERE run_id = ?", [result.run_id]
        ).fetchone()
    assert steps == [1, 2, 3] and run == ("train", "finished", 3, "tiny3") and saved == [(2,), (3,)]
    assert float(parts[0]) > 0 and parts[1] > 0 and parts[2] > 0

    with pytest.raises(ValueError, match="--resume"):
        train(ws, recipe, progress=False)
    resumed = train(ws, recipe.with_overrides(max_steps=5), resume=True, progress=False)
    assert resumed.run_id == result.run_id and (resumed.start_step, resumed.step) == (3, 5)
    with ws.connect(read_only=True) as con:
        steps = [
            r[0]
            for r in con.execute(
                "SELECT step FROM training_log WHERE run_id = ? ORDER BY step", [result.run_id]
            ).fetchall()
        ]
    assert steps == [1, 2, 3, 4, 5]
    assert resolve_checkpoint(ws, result.run_id).name == "step-00000005.pt"
    assert load_checkpoint(resolve_checkpoint(ws, f"{result.run_id}/last")).step == 5


class Interrupt(Exception):
    pass


@pytest.mark.parametrize("ema", [0.0, 0.5])
def test_an_interrupted_run_resumes_to_the_same_weights(ws: Workspace, clip: Path, ema: float) -> None:
    recipe = tiny_recipe(clip, name=f"tinycrash{ema}", max_steps=5, checkpoint_every=3, warmup_steps=2, ema=ema)

    def crash(step: int, parts: dict[str, float]) -> None:
        if step == 4:  # after the step-3 checkpoint, before step 4's
            raise Interrupt

    with pytest.raises(Interrupt):
        train(ws, recipe, progress=False, on_log=crash)
    resumed = train(ws, recipe, resume=True, progress=False)
    assert (resumed.start_step, resumed.step) == (3, 5)
    straight = train(ws, recipe, run_name=f"tinycrash{ema}-straight", progress=False)
    for state in ("model_state", "train_state") if ema else ("model_state",):
        a = torch.load(resumed.checkpoint, weights_only=False)[state]
        b = torch.load(straight.checkpoint, weights_only=False)[state]
        assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a), state


def test_the_weight_average_follows_its_decay_and_leaves_frozen_weights_out() -> None:
    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 1))
    model[1].requires_grad_(False)
    average = WeightAverage(model, decay=0.5)
    assert set(average.average) == {"0.weight", "0.bias"}
    start = model[0].weight.detach().clone()
    with torch.no_grad():
        model[0].weight.add_(1.0)
    average.update(step=0)  # ramp: decay min(0.5, 1/10) = 0.1, so 90% of the new weights
    assert torch.allclose(average.average["0.weight"], start + 0.9)
    average.update(step=100)  # decay 0.5 from here on
    assert torch.allclose(average.average["0.weight"], start + 0.95)
    with average.swapped():
        assert torch.allclose(model[0].weight, start + 0.95)
    assert torch.allclose(model[0].weight, start + 1.0)
    state = average.state_dict(model)
    assert torch.allclose(state["0.weight"], start + 0.95) and torch.equal(state["1.weight"], model[1].weight)


def test_a_run_with_a_weight_average_saves_it_beside_the_unchanged_trained_weights(ws: Workspace, clip: Path) -> None:
    recipe = tiny_recipe(clip, name="tinyema", max_steps=4, ema=0.5)
    state = torch.load(train(ws, recipe, progress=False).checkpoint, weights_only=False)
    average, trained = state["model_state"], state["train_state"]
    assert average.keys() == trained.keys()
    assert any(not torch.equal(average[k], trained[k]) for k in average)
    plain = torch.load(train(ws, tiny_recipe(clip, name="tinyema0", max_steps=4)).checkpoint, weights_only=False)
    assert all(torch.allclose(plain["model_state"][k], trained[k], atol=1e-6) for k in trained)
    with pytest.raises(ValueError, match="train.ema"):
        TrainConfig(ema=1.0)


def test_a_time_budget_stops_with_a_checkpoint_and_resume_continues(ws: Workspace, clip: Path) -> None:
    recipe = tiny_recipe(clip, name="tinytime", max_steps=4, checkpoint_every=10)
    limited = recipe.with_overrides(max_minutes=1e-6)  # spent by the first step
    first = train(ws, limited, progress=False)
    assert first.out_of_time and first.step == 1 and first.checkpoint.name == "step-00000001.pt"
    with ws.connect(read_only=True) as con:
        status = con.execute("SELECT status FROM training_runs WHERE run_id = ?", [first.run_id]).fetchone()[0]
    assert status == "time_limit"
    rest = train(ws, recipe, resume=True, progress=False)  # the budget is not part of the run's identity
    assert rest.run_id == first.run_id and (rest.start_step, rest.step) == (1, 4) and not rest.out_of_time


def test_validation_keeps_the_best_checkpoint_and_can_stop_early(ws: Workspace, clip: Path) -> None:
    recipe = tiny_recipe(clip, name="tinyval", max_steps=6, eval_every=1, patience=1, checkpoint_every=10)
    recipe = Recipe(name=recipe.name, data=type(recipe.data)(val_fraction=0.3), train=recipe.train, model=recipe.model)
    result = train(ws, recipe, progress=False)
    assert (result.run_dir / "best.pt").is_file() and result.best_val is not None
    with ws.connect(read_only=True) as con:
        val = con.execute(
            "SELECT count(*) FROM training_log WHERE run_id = ? AND phase = 'val'", [result.run_id]
        ).fetchone()[0]
        status = con.execute("SELECT status FROM training_runs WHERE run_id = ?", [result.run_id]).fetchone()[0]
    assert val == result.step and status == ("stopped_early" if result.stopped_early else "finished")
    assert resolve_checkpoint(ws, result.run_id).name == "best.pt"


def test_the_shipped_recipe_validates_on_the_structured_val_split(ws: Workspace, clip: Path) -> None:
    shipped = load_recipe("pretrain").data
    assert (shipped.split, shipped.val_split, shipped.val_fraction) == ("train", "val", 0.0)
    tiny = tiny_recipe(clip, name="tinyvalsplit", max_steps=2, eval_every=1, checkpoint_every=10)
    result = train(ws, Recipe(name=tiny.name, data=shipped, train=tiny.train, model=tiny.model), progress=False)
    with ws.connect(read_only=True) as con:
        val = con.execute(
            "SELECT count(*) FROM training_log WHERE run_id = ? AND phase = 'val'", [result.run_id]
        ).fetchone()[0]
    assert val == 2 and result.best_val is not None


def test_fine_tuning_starts_from_a_parent_and_records_it(ws: Workspace, clip: Path) -> None:
    parent = train(ws, tiny_recipe(clip, name="tinyparent", max_steps=2), progress=False)
    child = train(ws, tiny_recipe(clip, name="tinychild", max_steps=1), parent=parent.checkpoint, progress=False)
    with ws.connect(read_only=True) as con:
        kind, parent_ckpt = con.execute(
            "SELECT kind, parent_checkpoint FROM training_runs WHERE run_id = ?", [child.run_id]
        ).fetchone()
    assert kind == "finetune" and parent_ckpt == ws.relative(parent.checkpoint)
    assert torch.load(child.checkpoint, weights_only=False)["parent_checkpoint"] == parent_ckpt


def test_training_leaves_torchs_global_random_state_as_it_was(ws: Workspace, clip: Path) -> None:
    torch.manual_seed(1234)
    before = torch.get_rng_state()
    train(ws, tiny_recipe(clip, name="noglobal", max_steps=1), progress=False)
    assert torch.equal(torch.get_rng_state(), before)


def test_train_from_the_shipped_checkpoint_through_the_cli(ws: Workspace) -> None:
    """``train --from pretrained`` starts from the shipped weights (a step of a vanishing
    learning rate leaves them as they were) and records the parent by name."""
    from typer.testing import CliRunner

    from paragon_data.cli import app

    args = ["train", "-w", str(ws.root), "--from", "pretrained", "--max-steps", "1", "--batch-size", "4"]
    args += ["--set", "train.lr=1e-12", "--set", "train.warmup_steps=0", "--run-name", "from-shipped", "--no-progress"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    with ws.connect(read_only=True) as con:
        parent = con.execute("SELECT parent_checkpoint FROM training_runs WHERE run_id = 'from-shipped'").fetchone()
    assert parent == ("pretrained",)
    shipped = load_checkpoint(resolve_checkpoint(ws, "pretrained")).model.state_dict()
    trained = load_checkpoint(resolve_checkpoint(ws, "from-shipped/last")).model.state_dict()
    assert shipped.keys() == trained.keys()
    assert all(torch.allclose(shipped[k].float(), trained[k].float(), atol=1e-9) for k in shipped)
