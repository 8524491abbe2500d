"""Fine-tuning on collected instructions: lineage, data selection, clear errors, safe re-runs, the human test."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from paragon.checkpoint import resolve_checkpoint
from paragon.data import DataSelection, count_instructions
from paragon.evaluation import evaluate
from paragon.finetune import finetune, lineage
from paragon.recipe import load_recipe
from paragon_data.cli import app
from paragon_data.workspace import Workspace
from tests.paragon.workspaces import copy_workspace, generated_source, tiny_clip_dir, tiny_recipe
from tests.paragon_data.demo_workspace import copy_demo, demo_run


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    return copy_demo(tmp_path_factory.getbasetemp(), tmp_path_factory.mktemp("finetune") / "ws")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    result, _ = demo_run(tmp_path_factory.getbasetemp())
    return result.pretrain_run, result.finetune_run


def test_shipped_human_recipe_reads_the_human_split_with_early_stopping() -> None:
    recipe = load_recipe("human")
    assert (recipe.data.source, recipe.data.split, recipe.data.val_split) == ("human", "train", "val")
    assert recipe.train.eval_every > 0 and recipe.train.patience > 0
    assert recipe.train.freeze == ("gnn", "crop_cnn"), "fine-tuning adapts how instructions are read"
    assert recipe.model == {
        "parser_words": True,
        "relation_adapter": 128,
        "grounding_position": True,
    }
    assert load_recipe("finetune/human.toml") == recipe


def test_finetune_records_parent_kind_recipe_and_data(ws: Workspace, runs: tuple[str, str]) -> None:
    pretrain, finetuned = runs
    with ws.connect(read_only=True) as con:
        kind, parent, selection, recipe, n, status = con.execute(
            "SELECT kind, parent_checkpoint, CAST(data_selection AS VARCHAR), CAST(recipe AS VARCHAR), n_examples, "
            "status FROM training_runs WHERE run_id = ?",
            [finetuned],
        ).fetchone()
        val_rows = con.execute(
            "SELECT count(*) FROM training_log WHERE run_id = ? AND phase = 'val'", [finetuned]
        ).fetchone()[0]
    selection, recipe = json.loads(selection), json.loads(recipe)
    assert kind == "finetune" and status in ("finished", "stopped_early")
    assert parent == ws.relative(resolve_checkpoint(ws, pretrain)) and parent.startswith(f"checkpoints/{pretrain}/")
    assert (selection["source"], selection["split"]) == ("collected", "train")
    assert selection["val"]["val_split"] == "val" and recipe["name"] == "human"
    assert n == count_instructions(ws, DataSelection(split="train", source="collected")) > 0
    assert val_rows > 0, "the val split gave validation losses"
    state = torch.load(resolve_checkpoint(ws, finetuned), weights_only=False)
    assert state["parent_checkpoint"] == parent and state["data_selection"]["source"] == "collected"
    chain = lineage(ws, finetuned)
    assert [c["run_id"] for c in chain] == [finetuned, pretrain]
    assert [c["kind"] for c in chain] == ["finetune", "train"]


FAST = ["train.batch_size=4", "train.log_every=1", "train.warmup_steps=0", "train.eval_every=1", "train.patience=0"]


def test_re_running_a_finished_finetune_does_nothing_and_resume_extends(ws: Workspace, runs: tuple[str, str]) -> None:
    def again(steps: int, resume: bool = False):
        return finetune(ws, runs[0], "human", FAST, source="collected", max_steps=steps, resume=resume, progress=False)

    first = again(2)
    assert not first.already_done and first.training is not None and first.training.step == 2
    assert first.n_train > 0 and first.n_val > 0 and first.parent == ws.relative(resolve_checkpoint(ws, runs[0]))
    with ws.connect(read_only=True) as con:
        rows = con.execute("SELECT count(*) FROM training_log WHERE run_id = ?", [first.run_id]).fetchone()[0]
    second = again(2)
    assert second.already_done and second.training is None
    assert (second.run_id, second.checkpoint) == (first.run_id, first.checkpoint)
    with ws.connect(read_only=True) as con:
        assert con.execute("SELECT count(*) FROM training_log WHERE run_id = ?", [first.run_id]).fetchone()[0] == rows
    with pytest.raises(ValueError, match="--resume"):
        again(3)  # more steps of the same run: only with resume
    third = again(3, resume=True)
    assert third.run_id == first.run_id and third.training.start_step == 2 and third.training.step == 3


def test_frozen_parts_keep_the_parents_weights(ws: Workspace, runs: tuple[str, str]) -> None:
    frozen = ["train.freeze=['gnn', 'crop_cnn']"]
    result = finetune(ws, runs[0], "human", FAST + frozen, source="collected", max_steps=2, progress=False)
    parent = torch.load(resolve_checkpoint(ws, runs[0]), weights_only=False)["model_state"]
    child = torch.load(result.checkpoint, weights_only=False)["model_state"]
    frozen_names = [n for n in parent if n.startswith(("gnn.", "crop_cnn."))]
    assert frozen_names and all(torch.equal(child[n], parent[n]) for n in frozen_names)
    assert not all(torch.equal(child[n], parent[n]) for n in parent if n.startswith(("parser.", "grounding.")))
    with pytest.raises(ValueError, match="unknown part.*decoder.*parts: crop_cnn"):
        finetune(ws, runs[0], "human", FAST + ["train.freeze=['decoder']"], source="collected", progress=False)


def test_unfrozen_sub_modules_of_a_frozen_part_learn(ws: Workspace, runs: tuple[str, str]) -> None:
    frozen = ["train.freeze=['gnn', 'crop_cnn']", "train.unfreeze=['gnn.edge_fwd', 'gnn.edge_rev']"]
    result = finetune(ws, runs[0], "human", FAST + frozen, source="collected", max_steps=2, progress=False)
    parent = torch.load(resolve_checkpoint(ws, runs[0]), weights_only=False)["model_state"]
    child = torch.load(result.checkpoint, weights_only=False)["model_state"]
    gnn = [n for n in child if n.startswith("gnn.")]
    moved = {n for n in gnn if not torch.equal(child[n], parent[n])}
    assert moved and all(n.startswith(("gnn.edge_fwd.", "gnn.edge_rev.")) for n in moved), moved
    with pytest.raises(ValueError, match="no sub-module 'gnn.edges'"):
        finetune(ws, runs[0], "human", FAST + [frozen[0], "train.unfreeze=['gnn.edges']"], source="collected",
                 progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="parser.mpnn is not a sub-module of a frozen part"):
        finetune(ws, runs[0], "human", FAST + [frozen[0], "train.unfreeze=['parser.mpnn']"], source="collected",
                 progress=False)  # fmt: skip


def test_the_shipped_recipe_adds_its_parts_to_a_parent_without_them(ws: Workspace, runs: tuple[str, str]) -> None:
    result = finetune(ws, runs[0], "human", FAST, source="collected", max_steps=2, progress=False)
    state = torch.load(result.checkpoint, weights_only=False)
    parent = torch.load(resolve_checkpoint(ws, runs[0]), weights_only=False)
    assert not parent["model_config"]["parser_words"] and not parent["model_config"]["relation_adapter"]
    config = state["model_config"]
    assert (config["parser_words"], config["relation_adapter"], config["grounding_position"]) == (True, 128, True)
    new = {n for n in state["model_state"] if n not in parent["model_state"]}
    assert new == {
        "parser.mpnn.words.0.weight", "parser.mpnn.words.0.bias", "parser.mpnn.words.1.weight",
        "parser.mpnn.words.1.bias", "relation_adapter.net.0.weight", "relation_adapter.net.0.bias",
        "relation_adapter.net.1.weight", "relation_adapter.net.1.bias", "relation_adapter.net.3.weight",
        "relation_adapter.net.3.bias", "grounding.position.weight", "grounding.position.bias",
    }  # fmt: skip
    for name in ("parser.mpnn.words.1.weight", "relation_adapter.net.3.weight", "grounding.position.weight"):
        assert state["model_state"][name].abs().sum() > 0, f"{name} learnt"
    assert all(
        torch.equal(state["model_state"][n], w) for n, w in parent["model_state"].items() if n.startswith("gnn.")
    )
    shape = FAST + ["model.particle_dim=7"]
    with pytest.raises(ValueError, match="does not fit the model"):
        finetune(ws, runs[0], "human", shape, source="collected", max_steps=1, progress=False)


def test_rehearsal_fine_tunes_on_structured_examples_too(ws: Workspace, runs: tuple[str, str]) -> None:
    result = finetune(ws, runs[0], "human", FAST + ["data.rehearsal=0.5"], source="collected", max_steps=2,
                      progress=False)  # fmt: skip
    assert result.training is not None and result.training.step == 2
    state = torch.load(result.checkpoint, weights_only=False)
    assert state["recipe"]["data"]["rehearsal"] == 0.5


def test_human_source_with_only_simulated_answers_points_to_collected(ws: Workspace, runs: tuple[str, str]) -> None:
    with pytest.raises(ValueError, match="--source collected"):
        finetune(ws, runs[0], "human", max_steps=1, progress=False)


def test_no_human_split_says_to_run_split_first(tmp_path_factory: pytest.TempPathFactory) -> None:
    base = tmp_path_factory.getbasetemp()
    plain = copy_workspace(generated_source(base), tmp_path_factory.mktemp("no-split") / "ws")
    from paragon.training import train

    parent = train(plain, tiny_recipe(tiny_clip_dir(base), name="nosplit", max_steps=1), progress=False)
    with pytest.raises(ValueError, match="run paragon-data split first"):
        finetune(plain, parent.run_id, "human", progress=False)
    result = CliRunner().invoke(app, ["finetune", "-w", str(plain.root), "--from", parent.run_id, "--no-progress"])
    assert result.exit_code == 2 and "run paragon-data split first" in result.output.replace("\n", " ")
    missing = CliRunner().invoke(app, ["finetune", "-w", str(plain.root), "--from", "nothing-here"])
    assert missing.exit_code == 2 and "no checkpoint" in missing.output


def test_evaluate_on_the_human_test_stores_predictions_and_attention(ws: Workspace, runs: tuple[str, str]) -> None:
    selection = DataSelection(split="test", source="collected")
    n = count_instructions(ws, selection)
    result = evaluate(ws, runs[1], selection, repeats=2, seed=5)
    assert result.n_examples == n > 0
    with ws.connect(read_only=True) as con:
        stored = con.execute(
            "SELECT data_selection->>'$.source', data_selection->>'$.split', n_examples FROM evaluation_runs "
            "WHERE eval_id = ?",
            [result.eval_id],
        ).fetchone()
        preds = con.execute("SELECT count(*) FROM predictions WHERE eval_id = ?", [result.eval_id]).fetchone()[0]
        tokens, subject, objects = con.execute(
            "SELECT tokens, subject, objects FROM prediction_attention WHERE eval_id = ? LIMIT 1", [result.eval_id]
        ).fetchone()
        n_attention = con.execute(
            "SELECT count(*) FROM prediction_attention WHERE eval_id = ?", [result.eval_id]
        ).fetchone()[0]
        categories = {
            r[0]
            for r in con.execute(
                "SELECT group_name FROM evaluation_metrics WHERE eval_id = ? AND group_kind = 'category'",
                [result.eval_id],
            ).fetchall()  # fmt: skip
        }
    assert stored == ("collected", "test", n) and preds == 2 * n and n_attention == n
    tokens, subject, objects = json.loads(tokens), json.loads(subject), json.loads(objects)
    assert len(subject) == len(tokens) and all(len(row) == len(tokens) for row in objects)
    assert sum(subject) == pytest.approx(1.0, abs=1e-2)
    assert categories <= {"single", "comp", "comp*"} and categories
    cli = CliRunner().invoke(
        app,
        ["evaluate", "-w", str(ws.root), "--ckpt", runs[0], "--ckpt", runs[1], "--source", "collected",
         "--split", "test", "--repeats", "2", "--no-relations"],
    )  # fmt: skip
    assert cli.exit_code == 0, cli.output
    assert "collected/test" in cli.output


def test_finetune_cli_prints_one_json_object(ws: Workspace, runs: tuple[str, str]) -> None:
    pretrain, _ = runs
    args = ["finetune", "-w", str(ws.root), "--from", pretrain, "--source", "collected", "--max-steps", "1"]
    result = CliRunner().invoke(app, [*args, "--run-name", "json-check", "--no-progress", "--json"])
    assert result.exit_code == 0, result.output
    record = json.loads(result.stdout)
    assert record["run_id"] == "json-check" and record["training"]["step"] == 1
    assert record["data"]["source"] == "collected" and record["n_train"] > 0
