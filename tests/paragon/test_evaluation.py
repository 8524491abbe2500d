"""Evaluation's scoring (independent of model quality), stored results, predict, and the CLI."""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from paragon.batches import OBSERVED_KEYS, collate
from paragon.cache import Encoders, attach_features
from paragon.checkpoint import load_checkpoint, resolve_checkpoint
from paragon.configuration_paragon import INFERENCE_FIELDS
from paragon.data import DataSelection, examples_for, load_examples
from paragon.evaluation import (
    BOOTSTRAP,
    CONFIDENCE,
    Predictions,
    bootstrap_interval,
    category_of,
    cell_of,
    colours_of,
    evaluate,
    placements_for,
    predict_examples,
    prepared_examples,
    score,
    score_all,
    summarise,
)
from paragon.predict import predict
from paragon.seeding import seed_for
from paragon.training import train
from paragon_data.catalog import held_out_colours
from paragon_data.cli import app
from paragon_data.cli.model import evaluate as evaluate_command
from paragon_data.programs import Program, success
from paragon_data.relations import DIRECTIONS
from paragon_data.workspace import Workspace
from tests.paragon.workspaces import copy_workspace, generated_source, tiny_model, tiny_recipe


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    base = tmp_path_factory.getbasetemp()
    return copy_workspace(generated_source(base), tmp_path_factory.mktemp("evaluation") / "ws")


@pytest.fixture(scope="module")
def checkpoint(ws: Workspace, clip: Path) -> Path:
    return train(ws, tiny_recipe(clip, name="tinyeval", max_steps=2), progress=False).checkpoint


# Every switch of the shipped recipe that reads the objects' places or radii at inference.
SHIPPED_SWITCHES = dict(
    anchored_decoder=True,
    grounding_position=True,
    free_space=True,
    free_space_eval_temperature=0.0005,
    free_space_sampling=0.045,
    relation_factor=True,
    relation_factor_weight=3.0,
    relation_supervision=True,
    reference_supervision=True,
    subject_supervision=True,
    between_factor=True,
    eval_exclude_subject=True,
    eval_close_duplicates=True,
)


@pytest.fixture(scope="module")
def shipped_checkpoint(ws: Workspace, clip: Path) -> Path:
    recipe = tiny_recipe(clip, name="tinyshipped", max_steps=2)
    recipe = dataclasses.replace(recipe, model=tiny_model(clip, **SHIPPED_SWITCHES))
    return train(ws, recipe, progress=False).checkpoint


def _far(example) -> np.ndarray:
    xmin, xmax, ymin, ymax = example.bounds
    return np.array([xmax + 1.0, ymax + 1.0])  # off the table: fails every program


def test_score_is_programs_success_on_hand_made_particles(ws: Workspace) -> None:
    examples = load_examples(ws, split=None)
    k = 6
    at_truth = np.stack([np.repeat(ex.task.after[None], k, axis=0) for ex in examples])
    far = np.stack([np.repeat(_far(ex)[None], k, axis=0) for ex in examples])
    uniform = np.full((len(examples), k), 1.0 / k)
    with ws.connect(read_only=True) as con:
        margins = dict(con.execute("SELECT task_id, program_margin FROM tasks").fetchall())
    truth = score(examples, Predictions(at_truth, uniform))
    assert np.all(truth[[margins[ex.task_id] > 0 for ex in examples]] == 1.0)
    assert np.all(score(examples, Predictions(far, uniform)) == 0.0)
    # Mixed: two particles at the truth carrying 0.7 of the weight, the rest far away.
    mixed = far.copy()
    mixed[:, :2] = at_truth[:, :2]
    weights = np.array([0.4, 0.3, 0.1, 0.1, 0.05, 0.05])[None].repeat(len(examples), 0)
    got = score(examples, Predictions(mixed, weights))
    for i, ex in enumerate(examples):
        expected = success(Program.from_json(ex.program), mixed[i], weights[i], ex.layout)
        assert got[i] == pytest.approx(expected)
        if margins[ex.task_id] > 0:
            assert got[i] == pytest.approx(0.7)


def test_summarise_groups_by_category_cell_relation_with_spread(ws: Workspace) -> None:
    examples = load_examples(ws, split=None)
    scores = np.stack([np.ones(len(examples)), np.zeros(len(examples))])  # repeat 0 all right, repeat 1 all wrong
    singles = [i for i, ex in enumerate(examples) if ex.task.category == "single"]
    scores[1, singles] = 1.0
    metrics = {(m.group_kind, m.group_name): m for m in summarise(examples, scores)}
    overall = metrics[("overall", "all")]
    assert overall.n_examples == len(examples)
    assert overall.stats["success"].per_repeat == (1.0, len(singles) / len(examples))
    assert overall.success_std == pytest.approx(np.std(overall.stats["success"].per_repeat, ddof=1))
    single = metrics[("category", "single")]
    assert single.success == 1.0 and single.success_std == 0.0 and single.n_examples == len(singles)
    comp = [m for (kind, name), m in metrics.items() if kind == "category" and name != "single"]
    assert comp and all(m.stats["success"].per_repeat == (1.0, 0.0) and m.success == 0.5 for m in comp)
    cells = {name for kind, name in metrics if kind == "cell"}
    assert cells <= {f"{c}/{a}" for c in ("single", "comp", "comp*") for a in ("ambiguous", "unambiguous")}
    assert sum(m.n_examples for (kind, _), m in metrics.items() if kind == "cell") == len(examples)
    relations = {r for ex in examples for r in ex.task.relations}
    assert {name for kind, name in metrics if kind == "relation"} == relations
    # Held-out colours: the moved object or a reference has one (test scenes only).
    held_out = [
        ex for ex in examples
        if any(ex.task.objects[i].colour in held_out_colours() for i in involved(Program.from_json(ex.program)))
    ]  # fmt: skip
    colours = {name: m.n_examples for (kind, name), m in metrics.items() if kind == "colours"}
    assert held_out and all(ex.split == "test" for ex in held_out)
    assert colours == {"held-out": len(held_out), "seen": len(examples) - len(held_out)}


def involved(program: Program) -> set[int]:
    """The moved object and every reference candidate of a program."""
    return {program.target} | {i for clause in program.clauses for slot in clause.candidates for i in slot}


def test_the_three_metrics_by_hand(ws: Workspace) -> None:
    """success, top1 and placeable of hand-made particles: the generator's placement (every
    rule holds), a point 1 cm from the reference in the relation's direction (the relation
    holds, but the target would stand inside the reference), and a point far off the table."""
    ex = next(
        e for e in load_examples(ws, split=None) if e.task.category == "single" and e.task.relations[0] in DIRECTIONS
    )
    program, layout = Program.from_json(ex.program), ex.layout
    clause = program.clauses[0]
    right, away = np.array(layout.frame.right), np.array(layout.frame.away)
    d_right, d_away = DIRECTIONS[clause.relation]
    inside = layout.centres[clause.refs[0]] + 0.01 * (d_right * right + d_away * away)
    particles = np.stack([ex.task.after, inside, _far(ex)])[None]  # (1, 3, 2)
    got = score_all([ex], Predictions(particles, np.array([[0.2, 0.5, 0.3]])))
    assert got["success"][0] == pytest.approx(0.7)  # the first two hold the relation
    assert got["placeable"][0] == pytest.approx(0.2)  # only the first is also clear
    assert got["top1"][0] == 1.0  # the heaviest (inside the reference) holds the relation
    far_heaviest = score_all([ex], Predictions(particles, np.array([[0.2, 0.1, 0.7]])))
    assert (far_heaviest["success"][0], far_heaviest["top1"][0]) == (pytest.approx(0.3), 0.0)
    assert far_heaviest["placeable"][0] == pytest.approx(0.2)


def test_bootstrap_interval_resamples_tasks_not_examples() -> None:
    # Task a: two examples scoring 1; task b: one scoring 0. A resample of two tasks has mean
    # 1 (a, a), 2/3 (a, b) or 0 (b, b); drawing examples alone would also give 1/3 and 1/2.
    values, tasks = np.array([1.0, 1.0, 0.0]), np.array(["a", "a", "b"])
    low, high = bootstrap_interval(values, tasks, np.random.default_rng(0))
    assert (low, high) == (0.0, 1.0)  # each extreme has probability 1/4 > 2.5%
    means = [bootstrap_interval(values, tasks, np.random.default_rng(s), resamples=1)[0] for s in range(40)]
    assert set(np.round(means, 6)) <= {0.0, round(2 / 3, 6), 1.0}
    assert bootstrap_interval(np.full(5, 0.3), np.arange(5), np.random.default_rng(1)) == pytest.approx((0.3, 0.3))
    # Seeded: the same generator gives the same interval.
    wide = np.random.default_rng(5).uniform(size=50)
    assert bootstrap_interval(wide, np.arange(50), np.random.default_rng(2)) == bootstrap_interval(
        wide, np.arange(50), np.random.default_rng(2)
    )


def test_summarise_gives_each_metric_its_mean_spread_and_interval(ws: Workspace) -> None:
    examples = load_examples(ws, split=None)[:4]
    scored = {
        "success": np.array([[1.0, 0.5, 0.0, 0.5], [1.0, 0.5, 0.0, 0.1]]),
        "top1": np.array([[1.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 1.0]]),
        "placeable": np.array([[0.5, 0.5, 0.0, 0.5], [0.5, 0.5, 0.0, 0.1]]),
    }
    overall = next(m for m in summarise(examples, scored, seed=3) if m.group_kind == "overall")
    assert list(overall.stats) == ["success", "top1", "placeable"]
    s, t, p = overall.stats["success"], overall.stats["top1"], overall.stats["placeable"]
    assert (
        s.per_repeat == (0.5, 0.4)
        and s.mean == pytest.approx(0.45)
        and s.std == pytest.approx(np.std([0.5, 0.4], ddof=1))
    )
    assert t.per_repeat == (0.5, 0.5) and t.std == 0.0
    assert p.per_repeat == (0.375, 0.275) and p.mean == pytest.approx(0.325)
    for stat in (s, t, p):  # the interval lies around the mean, within the per-task extremes
        assert 0.0 <= stat.ci_low <= stat.mean <= stat.ci_high <= 1.0 and stat.ci_low < stat.ci_high
    again = next(m for m in summarise(examples, scored, seed=3) if m.group_kind == "overall")
    assert again == overall  # seeded


def test_the_retired_weight_temperature_changes_nothing(tmp_path: Path, ws: Workspace, checkpoint: Path) -> None:
    """A checkpoint whose config still asks for tempered weights (``eval_weight_temperature``
    0.01, the recipes' old setting) is scored under the model's own weights."""
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    state["model_config"] = {**state["model_config"], "eval_weight_temperature": 0.01}
    old = tmp_path / "tempered.pt"
    torch.save(state, old)
    plain, tempered = load_checkpoint(checkpoint), load_checkpoint(old)
    examples = prepared_examples(ws, plain, DataSelection(split="test"))
    a, b = (predict_examples(c, examples, seed=4) for c in (plain, tempered))
    assert np.array_equal(a.weights, b.weights) and np.array_equal(a.particles, b.particles)


def perturbed(example):
    """The example with every simulator-only and ground-truth field changed: settled positions,
    catalog radii, true placement, program, moved object, categories."""
    task = example.task
    rng = np.random.default_rng(abs(hash(example.task_id)) % 2**32)
    n = task.n_objects
    target = (task.target_index + 1) % n
    others = [i for i in range(n) if i != target]
    program = Program.from_json(
        json.dumps(
            {"target": target, "clauses": [{"relation": "near", "refs": [others[0]], "candidates": [[others[0]]]}]}
        )
    )
    task = dataclasses.replace(
        task,
        centres=task.centres + rng.normal(0, 0.2, task.centres.shape),
        radii=task.radii * 3 + 0.1,
        after=task.after + 0.3,
        program=program.to_json(),
        relations=("near",),
        target_index=target,
        category="single",
        comp_star=not task.comp_star,
        ambiguous=not task.ambiguous,
        signature="near",
    )
    return dataclasses.replace(example, task=task, target_pos=-example.target_pos, subject_index=target)


def test_inference_reads_only_what_a_robot_observes(ws: Workspace, shipped_checkpoint: Path) -> None:
    """The contract: evaluation's particles and weights are bit-identical when every
    ground-truth and simulator-only field of the examples is perturbed, and when the batch
    carries every supervision key (perturbed) beside the observed ones."""
    checkpoint = load_checkpoint(shipped_checkpoint)
    examples = prepared_examples(ws, checkpoint, DataSelection(split=None))
    changed = [perturbed(ex) for ex in examples]
    a, b = (predict_examples(checkpoint, exs, seed=11, batch_size=8) for exs in (examples, changed))
    assert np.array_equal(a.particles, b.particles) and np.array_equal(a.weights, b.weights)
    observed = collate(examples[:8], supervision=False)
    assert set(observed) <= OBSERVED_KEYS
    full = collate(changed[:8])  # supervision keys of the perturbed programs and placements
    assert set(full) - set(observed)  # the contract is tested with them present
    model = checkpoint.model.eval()
    g = lambda: torch.Generator().manual_seed(seed_for(11, 0))  # noqa: E731
    with torch.no_grad():
        x, y = model(observed, generator=g()), model(full, generator=g())
    assert torch.equal(x.particles, y.particles) and torch.equal(x.log_weights, y.log_weights)
    assert np.array_equal(x.particles.double().numpy().shape, a.particles[:8].shape)


def test_evaluate_stores_metrics_with_spread_and_predictions(ws: Workspace, checkpoint: Path) -> None:
    result = evaluate(ws, checkpoint, DataSelection(split="test"), repeats=2, seed=1)
    n = result.n_examples
    assert result.success.shape == (2, n) and np.all((0 <= result.success) & (result.success <= 1))
    with ws.connect(read_only=True) as con:
        run = con.execute(
            "SELECT repeats, n_examples, success, success_std, len(seeds) FROM evaluation_runs WHERE eval_id = ?",
            [result.eval_id],
        ).fetchone()
        metrics = con.execute(
            "SELECT group_name, success, success_std, len(per_repeat) FROM evaluation_metrics "
            "WHERE eval_id = ? AND group_kind = 'category'",
            [result.eval_id],
        ).fetchall()
        rows, k, total = con.execute(
            "SELECT count(*), min(len(particles)), sum(abs(list_sum(weights) - 1) > 1e-6) FROM predictions "
            "WHERE eval_id = ?",
            [result.eval_id],
        ).fetchone()
    assert run[:2] == (2, n) and run[2] == pytest.approx(result.metric("overall", "all").success) and run[4] == 2
    assert {m[0] for m in metrics} <= {"single", "comp", "comp*"} and all(m[3] == 2 for m in metrics)
    assert rows == 2 * n and k == 8 and total == 0
    # Scoring the stored particles again gives the stored success (they are table metres).
    examples = {ex.instruction_id: ex for ex in load_examples(ws, split="test")}
    with ws.connect(read_only=True) as con:
        stored = con.execute(
            "SELECT instruction_id, particles, weights, success FROM predictions WHERE eval_id = ? AND repeat = 0",
            [result.eval_id],
        ).fetchall()
    for iid, particles, weights, value in stored:
        ex = examples[iid]
        assert success(Program.from_json(ex.program), np.array(particles), np.array(weights), ex.layout) == value
    # Every metric is stored beside success: per prediction, per group with its interval, per run.
    with ws.connect(read_only=True) as con:
        bad = con.execute(
            "SELECT count(*) FILTER (WHERE placeable > success + 1e-12 OR top1 NOT IN (0, 1)) FROM predictions "
            "WHERE eval_id = ?",
            [result.eval_id],
        ).fetchone()[0]
        stored = con.execute(
            "SELECT success, success_ci_low, success_ci_high, top1, top1_std, placeable, placeable_ci_high "
            "FROM evaluation_metrics WHERE eval_id = ? AND group_kind = 'overall'",
            [result.eval_id],
        ).fetchone()
        run_top1, run_placeable = con.execute(
            "SELECT top1, placeable FROM evaluation_runs WHERE eval_id = ?", [result.eval_id]
        ).fetchone()
    overall = result.metric("overall", "all").stats
    assert bad == 0
    assert stored == pytest.approx(
        (
            overall["success"].mean,
            overall["success"].ci_low,
            overall["success"].ci_high,
            overall["top1"].mean,
            overall["top1"].std,
            overall["placeable"].mean,
            overall["placeable"].ci_high,
        )
    )
    assert (run_top1, run_placeable) == pytest.approx((overall["top1"].mean, overall["placeable"].mean))
    again = evaluate(ws, checkpoint, DataSelection(split="test"), repeats=2, seed=1)
    assert again.eval_id == result.eval_id and np.array_equal(again.success, result.success)
    assert again.metrics == result.metrics  # the intervals are seeded too
    with ws.connect(read_only=True) as con:
        assert (
            con.execute("SELECT count(*) FROM predictions WHERE eval_id = ?", [result.eval_id]).fetchone()[0] == 2 * n
        )


def test_evaluate_overrides_inference_settings_under_their_own_id(ws: Workspace, checkpoint: Path) -> None:
    plain = evaluate(ws, checkpoint, DataSelection(split="test"), repeats=1, store=False)
    wider = evaluate(ws, checkpoint, DataSelection(split="test"), repeats=1, inference={"eval_particles": 12})
    assert wider.eval_id != plain.eval_id
    with ws.connect(read_only=True) as con:
        k, inference = con.execute(
            "SELECT min(len(p.particles)), CAST(any_value(r.inference) AS VARCHAR) FROM predictions p "
            "JOIN evaluation_runs r USING (eval_id) WHERE eval_id = ?",
            [wider.eval_id],
        ).fetchone()
    assert k == 12 and inference == '{"eval_particles": 12}'
    with pytest.raises(ValueError, match="particle_dim: not an inference setting"):
        evaluate(ws, checkpoint, DataSelection(split="test"), repeats=1, inference={"particle_dim": 8})


def test_placements_for_scores_each_given_instruction(ws: Workspace, checkpoint: Path) -> None:
    examples = load_examples(ws, split="test")[:3]
    texts = ["put it to the left of the plate", "move it next to the mug", examples[2].text]
    values = placements_for(ws, checkpoint, [ex.task_id for ex in examples], texts)
    assert len(values) == 3 and all(isinstance(v, float) and 0.0 <= v <= 1.0 for v in values)
    assert placements_for(ws, checkpoint, [], []) == []


def test_an_empty_and_a_very_long_text_keep_their_batch_working(ws: Workspace, checkpoint: Path) -> None:
    """QC's batch of worker texts: an empty one is placed from the scene alone, one of 2,400
    tokens is read up to ``max_tokens``, and neither changes the other instructions' results."""
    examples = load_examples(ws, split="test")[:3]
    ids = [ex.task_id for ex in examples]
    long = "put the mug to the left of the plate and then " * 220
    good = placements_for(ws, checkpoint, ids, [examples[0].text, examples[1].text, examples[2].text])
    odd = placements_for(ws, checkpoint, ids, [examples[0].text, "", long])
    assert odd[0] == pytest.approx(good[0]) and all(0.0 <= v <= 1.0 for v in odd)
    model = load_checkpoint(resolve_checkpoint(ws, checkpoint)).config
    given = examples_for(ws, ids, [examples[0].text, "", long])
    attach_features(given, ws, Encoders(model), "given")
    assert len(given[1].parse) == 0 and given[1].word_emb.shape == (0, model.word_dim)
    assert len(given[2].parse) == model.max_tokens and given[2].parse.dropped > 2000
    batch = collate(given, supervision=False)
    assert batch["pos_ids"].shape == (3, model.max_tokens)
    assert batch["word_emb"].shape == (3, model.max_tokens, model.word_dim)


def test_predict_says_when_an_instruction_was_empty_or_cut(ws: Workspace, checkpoint: Path) -> None:
    task_id = load_examples(ws, split="test")[0].task_id
    long = "put the mug to the left of the plate and then " * 20  # 220 tokens
    cut = predict(ws, checkpoint, task_id, long, draw=False)
    assert len(cut.tokens) == 128 and cut.dropped == 220 - 128
    empty = predict(ws, checkpoint, task_id, "", draw=False)
    assert empty.tokens == () and empty.dropped == 0 and sum(p.weight for p in empty.placements) == pytest.approx(1)
    runner = CliRunner()
    base = ["predict", "-w", str(ws.root), "--ckpt", str(checkpoint), "--task", task_id, "--instruction"]
    said = runner.invoke(app, [*base, long])
    assert said.exit_code == 0 and "first 128 tokens" in said.output and "92 more were cut" in said.output
    said = runner.invoke(app, [*base, ""])
    assert said.exit_code == 0 and "the instruction is empty" in said.output


def test_predict_writes_a_png_with_the_particles(tmp_path: Path, ws: Workspace, checkpoint: Path) -> None:
    example = load_examples(ws, split="test")[0]
    out = tmp_path / "p.png"
    result = predict(ws, checkpoint, example.task_id, example.text, out=out)
    image = cv2.imread(str(out))
    assert result.image == out and image is not None and image.shape[1] >= 640
    weights = [p.weight for p in result.placements]
    assert len(weights) == 8 and weights == sorted(weights, reverse=True) and sum(weights) == pytest.approx(1.0)
    assert 0.0 <= result.success <= 1.0
    assert result.tokens and result.attention["subject"].shape == (len(result.tokens),)
    assert result.attention["object_belief"].shape[1] == len(example.obj_pos)


def test_cli_train_evaluate_predict(tmp_path: Path, ws: Workspace, clip: Path) -> None:
    runner = CliRunner()
    overrides = [f"model.{k}={v!r}".replace("'", '"') for k, v in tiny_model(clip).items()]
    sets = [arg for o in overrides + ["train.log_every=1", "train.num_threads=1"] for arg in ("--set", o)]
    args = ["train", "-w", str(ws.root), "--recipe", "pretrain", "--max-steps", "2", "--batch-size", "4"]
    result = runner.invoke(app, [*args, *sets, "--device", "cpu", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "steps 0 -> 2" in result.output and "checkpoint checkpoints/pretrain-" in result.output
    run_id = result.output.split("run ", 1)[1].split(":", 1)[0]
    again = runner.invoke(app, [*args, *sets, "--no-progress"])
    assert again.exit_code == 2 and "--resume" in again.output
    resumed = runner.invoke(
        app, [*args[:-4], "--max-steps", "3", "--batch-size", "4", *sets, "--resume", "--no-progress", "--json"]
    )
    assert resumed.exit_code == 0, resumed.output
    record = json.loads(resumed.stdout)
    assert (record["run_id"], record["start_step"], record["step"]) == (run_id, 2, 3)

    result = runner.invoke(
        app, ["evaluate", "-w", str(ws.root), "--ckpt", run_id, "--ckpt", f"{run_id}/last", "--repeats", "2"]
    )
    assert result.exit_code == 0, result.output
    assert "single" in result.output and "±" in result.output and "relation" in result.output
    assert "top1" in result.output and "placeable" in result.output and "bootstrap" in result.output
    n_test = len(load_examples(ws, split="test"))
    assert f"evaluating {run_id}" in result.output and f"{2 * n_test}/{2 * n_test}" in result.output  # the bar
    quiet = runner.invoke(app, ["evaluate", "-w", str(ws.root), "--ckpt", run_id, "--repeats", "2", "--no-progress"])
    assert quiet.exit_code == 0 and "evaluating" not in quiet.output
    scripted = runner.invoke(app, ["evaluate", "-w", str(ws.root), "--ckpt", run_id, "--repeats", "2", "--json"])
    assert scripted.exit_code == 0, scripted.output
    (evaluation,) = json.loads(scripted.stdout)["evaluations"]
    overall = next(m for m in evaluation["metrics"] if m["group_kind"] == "overall")
    assert (
        evaluation["repeats"] == 2
        and evaluation["n_examples"] == n_test
        and 0 <= overall["stats"]["success"]["mean"] <= 1
    )
    wider = runner.invoke(
        app, ["evaluate", "-w", str(ws.root), "--ckpt", run_id, "--set", "model.eval_particles=12", "--no-progress"]
    )
    assert wider.exit_code == 0 and "inference settings: eval_particles=12" in wider.output, wider.output
    learnt = runner.invoke(app, ["evaluate", "-w", str(ws.root), "--ckpt", run_id, "--set", "model.gnn_iters=2"])
    assert learnt.exit_code == 2 and "gnn_iters: not an inference setting" in learnt.output

    task = load_examples(ws, split="test")[0].task_id
    out = tmp_path / "cli.png"
    result = runner.invoke(
        app,
        [
            "predict",
            "-w",
            str(ws.root),
            "--ckpt",
            run_id,
            "--task",
            task,
            "--instruction",
            "put it left of the bowl",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    assert out.is_file() and "weight" in result.output and "success" in result.output and "subject" in result.output
    missing = runner.invoke(
        app, ["predict", "-w", str(ws.root), "--ckpt", "nope", "--task", task, "--instruction", "x"]
    )
    assert missing.exit_code == 2 and "no checkpoint" in missing.output


def test_evaluate_help_names_every_inference_setting() -> None:
    # The CLI lists them literally (importing the config would load torch at start-up); this
    # keeps that copy of INFERENCE_FIELDS whole.
    help_text = typing.get_type_hints(evaluate_command, include_extras=True)["set_"].__metadata__[0].help
    assert [f for f in INFERENCE_FIELDS if f not in help_text] == []


# --- the fast path gives the results of the straightforward one, to the last bit ----------------


def reference_predictions(checkpoint, examples, seed: int, batch_size: int) -> Predictions:
    """One full forward pass per batch (parser and grounding included) on the GNN's
    differentiable path (grad mode on: ``ParticleGNN.iterate``, every particle on the whole batch),
    the particles reindexed with ``torch.gather``: how evaluation predicted before batches were
    encoded once and before the GNN computed each distinct resampled particle once."""
    from paragon import gnn
    from paragon.data import denormalise

    def gather_along_k(x: torch.Tensor, ancestors: torch.Tensor) -> torch.Tensor:
        B, V, K, D = x.shape
        return x.gather(2, ancestors[:, None, :, None].expand(B, V, K, D))

    model = checkpoint.model.eval()
    particles, weights = [], []
    kept, gnn.gather_particles = gnn.gather_particles, gather_along_k
    try:
        with torch.enable_grad():
            for start in range(0, len(examples), batch_size):
                chunk = examples[start : start + batch_size]
                generator = torch.Generator().manual_seed(seed_for(seed, start))
                out = model(
                    collate(chunk, supervision=False), alpha=checkpoint.config.alpha(False), generator=generator
                )
                bounds = torch.tensor([ex.bounds for ex in chunk], dtype=torch.float64)
                particles.append(denormalise(out.particles.detach().double(), bounds[:, None, :]).numpy())
                weights.append(out.log_weights.detach().double().exp().numpy())
    finally:
        gnn.gather_particles = kept
    return Predictions(np.concatenate(particles), np.concatenate(weights))


def reference_scores(examples, runs) -> dict[str, np.ndarray]:
    """Each metric (R, N) from its definition, one prediction at a time."""
    from paragon_data.programs import holds, placeable

    out = {name: np.empty((len(runs), len(examples))) for name in ("success", "top1", "placeable")}
    for r, run in enumerate(runs):
        for i, ex in enumerate(examples):
            program, w = Program.from_json(ex.program), run.weights[i]
            ok, placed = holds(program, run.particles[i], ex.layout), placeable(program, run.particles[i], ex.layout)
            out["success"][r, i] = w[ok].sum() / w.sum()
            out["top1"][r, i] = float(ok[int(w.argmax())])
            out["placeable"][r, i] = w[placed].sum() / w.sum()
    return out


def reference_interval(values: np.ndarray, tasks: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """The bootstrap over tasks of one metric, with draws of its own."""
    ids, index = np.unique(tasks, return_inverse=True)
    totals = np.bincount(index, weights=values, minlength=len(ids))
    counts = np.bincount(index, minlength=len(ids)).astype(float)
    draws = rng.integers(0, len(ids), size=(BOOTSTRAP, len(ids)))
    tail = (1 - CONFIDENCE) / 2 * 100
    low, high = np.percentile(totals[draws].sum(axis=1) / counts[draws].sum(axis=1), [tail, 100 - tail])
    return float(low), float(high)


def group_members(examples, kind: str, name: str) -> list[int]:
    """The positions of a group's examples, from the group's definition."""
    of = {
        "overall": lambda ex: {"all"},
        "category": lambda ex: {category_of(ex)},
        "cell": lambda ex: {cell_of(ex)},
        "ambiguity": lambda ex: {"ambiguous" if ex.task.ambiguous else "unambiguous"},
        "colours": lambda ex: {colours_of(ex)},
        "relation": lambda ex: set(ex.task.relations),
    }[kind]
    return [i for i, ex in enumerate(examples) if name in of(ex)]


def test_evaluate_gives_the_straightforward_path_to_the_last_bit(ws: Workspace, shipped_checkpoint: Path) -> None:
    """Batches encoded once for all repeats, scoring of all repeats per example at once, shared
    bootstrap draws and Arrow-built rows: the particles, weights, every score, every interval and
    every stored row are those of one full forward pass per repeat scored one prediction at a
    time (the shipped recipe's switches: free-space sampling, the relation and between factors)."""
    selection, repeats, seed, batch_size = DataSelection(split=None), 3, 7, 8
    result = evaluate(ws, shipped_checkpoint, selection, repeats=repeats, seed=seed, batch_size=batch_size)
    checkpoint = load_checkpoint(shipped_checkpoint)
    examples = prepared_examples(ws, checkpoint, selection)
    assert len(examples) > 2 * batch_size  # several batches
    runs = [reference_predictions(checkpoint, examples, s, batch_size) for s in result.seeds]
    expected = reference_scores(examples, runs)
    for name, values in expected.items():
        np.testing.assert_array_equal(result.scores[name], values)
    assert 0 < expected["success"].mean() < 1  # a real mix of hits and misses is compared
    tasks = np.array([ex.task_id for ex in examples])
    assert len(result.metrics) > 10
    for metric in result.metrics:  # every group's intervals, each metric drawing its own
        members = group_members(examples, metric.group_kind, metric.group_name)
        for name, values in expected.items():
            rng = np.random.default_rng([seed, *f"{metric.group_kind}/{metric.group_name}".encode()])
            low_high = reference_interval(values[:, members].mean(axis=0), tasks[members], rng)
            assert (metric.stats[name].ci_low, metric.stats[name].ci_high) == low_high
    with ws.connect(read_only=True) as con:
        stored = con.execute(
            "SELECT repeat, instruction_id, task_id, seed, success, top1, placeable, particles, weights, best_x, "
            "best_y "
            "FROM predictions WHERE eval_id = ? ORDER BY repeat, instruction_id",
            [result.eval_id],
        ).fetchall()
    rows = []
    for r, run in enumerate(runs):
        for i, ex in enumerate(examples):
            best = int(run.weights[i].argmax())
            rows.append(
                (r, ex.instruction_id, ex.task_id, result.seeds[r], *(expected[n][r, i] for n in expected),
                 run.particles[i].tolist(), run.weights[i].tolist(), *map(float, run.particles[i, best]))
            )  # fmt: skip
    assert stored == sorted(rows, key=lambda row: (row[0], row[1]))


def test_predict_repeats_draws_each_seed_as_its_own_pass(ws: Workspace, shipped_checkpoint: Path) -> None:
    from paragon.evaluation import predict_repeats

    checkpoint = load_checkpoint(shipped_checkpoint)
    examples = prepared_examples(ws, checkpoint, DataSelection(split="test"))
    together = predict_repeats(checkpoint, examples, [3, 9], batch_size=4, attention=True)
    alone = [predict_examples(checkpoint, examples, s, batch_size=4) for s in (3, 9)]
    for a, b in zip(together, alone):
        assert np.array_equal(a.particles, b.particles) and np.array_equal(a.weights, b.weights)
    assert not np.array_equal(together[0].particles, together[1].particles)
    assert together[0].attention is not None and len(together[0].attention) == len(examples)
    assert together[1].attention is None
