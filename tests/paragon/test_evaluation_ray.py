"""``evaluate --backend ray`` on the two-node cluster: the same predictions, scores and rows as local."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from paragon.data import DataSelection
from paragon.evaluation import evaluate
from paragon.evaluation_ray import SHARD_BATCHES, shard_batches, shard_starts
from paragon.training import train
from paragon_data.cli import app
from paragon_data.workspace import Workspace
from tests.paragon.workspaces import copy_workspace, generated_source, tiny_recipe

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    base = tmp_path_factory.getbasetemp()
    return copy_workspace(generated_source(base), tmp_path_factory.mktemp("evaluation-ray") / "ws")


@pytest.fixture(scope="module")
def checkpoint(ws: Workspace, clip: Path) -> Path:
    return train(ws, tiny_recipe(clip, name="tinyray", max_steps=2), progress=False).checkpoint


def stored(ws: Workspace, eval_id: str) -> dict[str, list[tuple]]:
    with ws.connect(read_only=True) as con:
        return {
            "predictions": con.execute(
                "SELECT * FROM predictions WHERE eval_id = ? ORDER BY repeat, instruction_id", [eval_id]
            ).fetchall(),
            "metrics": con.execute(
                "SELECT * FROM evaluation_metrics WHERE eval_id = ? ORDER BY group_kind, group_name", [eval_id]
            ).fetchall(),
            "attention": con.execute(
                "SELECT * FROM prediction_attention WHERE eval_id = ? ORDER BY instruction_id", [eval_id]
            ).fetchall(),
        }


def test_small_evaluations_are_cut_into_a_shard_per_worker() -> None:
    assert shard_batches(10_000, 64, 2) == SHARD_BATCHES  # 157 batches: full shards keep 2 workers busy
    assert shard_batches(123, 64, 2) == 1  # 2 batches: one shard each, not one shard for both
    assert shard_batches(24, 1, 2) == SHARD_BATCHES and shard_batches(24, 1, 8) == 3
    assert shard_batches(5, 64, 4) == 1 and shard_batches(5, 64, 0) == 1
    assert shard_starts(123, 64, shard_batches(123, 64, 2)) == [0, 64]


def test_shards_of_every_split_and_repeat_give_the_local_evaluation(ws, checkpoint, ray_cluster) -> None:
    selection = DataSelection(split=None)  # every split: 24 examples, three shards of 8 at batch size 1
    local = evaluate(ws, checkpoint, selection, repeats=2, seed=4, batch_size=1)
    rows = stored(ws, local.eval_id)
    assert len(shard_starts(local.n_examples, 1)) == 3 and SHARD_BATCHES == 8
    on_ray = evaluate(ws, checkpoint, selection, repeats=2, seed=4, batch_size=1, backend="ray")
    assert on_ray.eval_id == local.eval_id
    assert on_ray.scores.keys() == local.scores.keys()
    for name in local.scores:  # success, top1, placeable: (R, N) each
        np.testing.assert_array_equal(on_ray.scores[name], local.scores[name])
    assert on_ray.metrics == local.metrics
    assert stored(ws, on_ray.eval_id) == rows and len(rows["predictions"]) == 2 * local.n_examples


def test_evaluate_runs_on_the_cluster_from_the_command_line(ws, checkpoint, ray_cluster) -> None:
    local = evaluate(ws, checkpoint, DataSelection(split="test"), repeats=1, store=False)
    options = ["--ckpt", str(checkpoint), "--repeats", "1", "--no-progress", "--json", "--backend", "ray"]
    result = CliRunner().invoke(app, ["evaluate", "-w", str(ws.root), *options])
    assert result.exit_code == 0, result.output
    (record,) = json.loads(result.stdout)["evaluations"]
    assert record["eval_id"] == local.eval_id
    assert [m["stats"]["success"]["mean"] for m in record["metrics"]] == [m.success for m in local.metrics]
