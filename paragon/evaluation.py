"""Evaluation: the metrics ARCHITECTURE.md defines, per category, with two kinds of spread.

Each prediction (one forward pass on one example) gets three scores, all computed by
``paragon_data.programs.scores`` (``repeat_scores``: every repeat of an example in one call) on
the particles turned back into table metres
(``paragon.data.denormalise``) against the scene's true layout (objects' x, y and
footprint_radius from the database, the viewer frame, the workspace bounds), under the model's
own normalised particle weights (no tempering):

* ``success`` (the headline, the paper's metric): the weight of the particles where every
  relation of the program holds, each within 0.4 m of its references;
* ``top1``: 1 when the heaviest particle is such a placement;
* ``placeable``: ``success`` that also requires the placement on the table and clear of every
  other object.

The ambiguity rule (a relation holds if it holds for any object its reference matches) lives in
``relations``. A run averages each score over examples (one per instruction: for generated data,
one per task) and over ``repeats`` forward passes with different seeds (the particles are
random), and reports it overall, per category (``single`` / ``comp`` / ``comp*``), per cell
(category x ``ambiguous`` / ``unambiguous``), per ambiguity, per colours (``held-out``: the
moved object or a reference has a colour only test scenes show; else ``seen``) and per relation
(the examples whose program uses it). Each group carries the sample standard deviation of its mean over repeats
(inference noise) and a 95% percentile interval from a bootstrap over tasks (``BOOTSTRAP``
resamples, seeded by the evaluation's seed; sampling error over which tasks were drawn).

Speed without changing a bit (``benchmarks/evaluate.py`` measures it beside the path it
replaced): each batch is collated and encoded (parser, grounding: nothing random in eval mode)
once and only the particle GNN runs once per repeat, without autograd on its blocked path
(``ParticleGNN.iterate_blocked``: each distinct resampled particle once); a group's metrics share its bootstrap draws;
the ``predictions`` rows go to DuckDB as Arrow columns. A test pins the results to a
straightforward reference (one full forward pass per repeat, one prediction scored at a time).

Tables (docs/training.md): ``evaluation_runs``, ``evaluation_metrics``, ``predictions``, and
``prediction_attention`` (the soft parser's attention of repeat 0, for reports).

The module reads top to bottom as one evaluation does: groups and scores, the bootstrap,
predicting, ``evaluate``, storing (about 550 lines; the Ray backend is ``evaluation_ray``).
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd
import pyarrow as pa
import torch

from paragon.batches import collate
from paragon.cache import Encoders, attach_features
from paragon.checkpoint import Checkpoint, load_checkpoint, resolve_checkpoint, workspace_path
from paragon.data import (
    DataSelection,
    Example,
    count_instructions,
    denormalise,
    examples_for,
    load_selection,
)
from paragon.modeling_paragon import ParagonOutput
from paragon.seeding import seed_for
from paragon.training import shard_name
from paragon_data.model_interface import METRICS, Program, Workspace, check_backend, held_out_colours, repeat_scores

CATEGORIES = ("single", "comp", "comp*")
BOOTSTRAP = 1000  # resamples of the tasks behind each interval
CONFIDENCE = 0.95
_ATTENTION_KEYS = ("subject", "objects", "relations", "subject_belief", "object_belief")
_STAT_COLUMNS = (("", "mean"), ("_std", "std"), ("_ci_low", "ci_low"), ("_ci_high", "ci_high"))  # per metric


@dataclass(frozen=True)
class Predictions:
    """Particles of one forward pass over examples: ``particles`` (N, K, 2) in table metres, ``weights`` (N, K).

    ``attention`` (with ``predict_examples(..., attention=True)``): per example, the soft
    parser's ``subject`` (L,), ``objects`` (N, L) and ``relations`` (N, L) attention over its
    tokens and the grounding beliefs ``subject_belief`` (O,) and ``object_belief`` (N, O).
    """

    particles: np.ndarray
    weights: np.ndarray
    attention: list[dict[str, np.ndarray]] | None = None


@dataclass(frozen=True)
class Stat:
    """One metric of one group: the mean over repeats of the group's mean, its sample std over
    repeats, the bootstrap interval over tasks (``ci_low``, ``ci_high``) and each repeat's mean."""

    mean: float
    std: float
    ci_low: float
    ci_high: float
    per_repeat: tuple[float, ...]


@dataclass(frozen=True)
class Metric:
    """One row of ``evaluation_metrics``: a group's ``stats`` by metric name (``METRICS``)."""

    group_kind: str
    group_name: str
    n_examples: int
    stats: Mapping[str, Stat]

    @property
    def success(self) -> float:
        """The headline: mean ``success``."""
        return self.stats["success"].mean

    @property
    def success_std(self) -> float:
        return self.stats["success"].std


@dataclass
class EvaluationResult:
    """One evaluation; ``scores`` holds each metric's ``(R, N)`` per repeat and example."""

    eval_id: str
    checkpoint: Path
    n_examples: int
    repeats: int
    seeds: list[int]
    metrics: list[Metric]
    scores: dict[str, np.ndarray]
    seconds: float
    inference: dict[str, Any] = field(default_factory=dict)  # overridden inference settings

    @property
    def success(self) -> np.ndarray:
        """``success`` of every prediction, (R, N)."""
        return self.scores["success"]

    def metric(self, kind: str, name: str) -> Metric:
        return next(m for m in self.metrics if m.group_kind == kind and m.group_name == name)


def category_of(example: Example) -> str:
    """``single``, ``comp`` or ``comp*`` (a composition with a held-out signature)."""
    task = example.task
    return "single" if task.category == "single" else ("comp*" if task.comp_star else "comp")


def colours_of(example: Example) -> str:
    """``held-out`` when the moved object or one of its references has a held-out colour
    (``paragon_data.catalog.held_out_colours``), else ``seen``."""
    program = Program.from_json(example.program)
    involved = {program.target} | {i for c in program.clauses for slot in c.candidates for i in slot}
    held_out = held_out_colours()
    return "held-out" if any(example.task.objects[i].colour in held_out for i in involved) else "seen"


def cell_of(example: Example) -> str:
    return f"{category_of(example)}/{'ambiguous' if example.task.ambiguous else 'unambiguous'}"


def score_repeats(examples: Sequence[Example], runs: Sequence[Predictions]) -> dict[str, np.ndarray]:
    """Every metric ``(R, N)`` of each run's weighted particles (table metres) per example, by
    name, via ``programs.repeat_scores``: one call per example for all R runs."""
    for predictions in runs:
        if len(examples) != len(predictions.particles):
            raise ValueError(f"{len(examples)} examples but {len(predictions.particles)} predictions")
    particles = np.stack([p.particles for p in runs], axis=1)  # (N, R, K, 2)
    weights = np.stack([p.weights for p in runs], axis=1)  # (N, R, K)
    programs: dict[str, Program] = {}
    out = np.empty((len(runs), len(examples), len(METRICS)))
    for i, ex in enumerate(examples):
        program = programs.get(ex.task_id) or programs.setdefault(ex.task_id, Program.from_json(ex.program))
        out[:, i] = repeat_scores(program, particles[i], weights[i], ex.layout)
    return {name: out[..., m] for m, name in enumerate(METRICS)}


def score_all(examples: Sequence[Example], predictions: Predictions) -> dict[str, np.ndarray]:
    """Every metric ``(N,)`` of one run's weighted particles per example, by name (``score_repeats``)."""
    return {name: values[0] for name, values in score_repeats(examples, [predictions]).items()}


def score(examples: Sequence[Example], predictions: Predictions) -> np.ndarray:
    """``success`` ``(N,)`` of each example's weighted particles (``score_all``)."""
    return score_all(examples, predictions)["success"]


def bootstrap_interval(
    values: np.ndarray, tasks: np.ndarray, rng: np.random.Generator, resamples: int = BOOTSTRAP
) -> tuple[float, float]:
    """The ``CONFIDENCE`` percentile interval of the mean of ``values`` (N,) over examples, when
    the tasks behind them (``tasks`` (N,), one id per example) are drawn again with replacement:
    the examples of one task go in and out together."""
    ((low, high),) = bootstrap_intervals(np.asarray(values, dtype=float)[None], tasks, rng, resamples)
    return low, high


def bootstrap_intervals(
    values: np.ndarray, tasks: np.ndarray, rng: np.random.Generator, resamples: int = BOOTSTRAP
) -> list[tuple[float, float]]:
    """``bootstrap_interval`` of each row of ``values`` (M, N) under the same draws of tasks."""
    ids, index = np.unique(tasks, return_inverse=True)
    counts = np.bincount(index, minlength=len(ids)).astype(float)  # (T,)
    draws = rng.integers(0, len(ids), size=(resamples, len(ids)))  # (S, T)
    drawn = counts[draws].sum(axis=1)  # (S,) examples in each resample
    tail = (1 - CONFIDENCE) / 2 * 100
    out = []
    for row in values:
        totals = np.bincount(index, weights=row, minlength=len(ids))  # (T,) per task
        low, high = np.percentile(totals[draws].sum(axis=1) / drawn, [tail, 100 - tail])
        out.append((float(low), float(high)))
    return out


def summarise(
    examples: Sequence[Example], scored: np.ndarray | Mapping[str, np.ndarray], seed: int = 0
) -> list[Metric]:
    """Group means of each metric's scores (R, N) per repeat, their mean and spread over
    repeats, and the bootstrap interval over tasks of the mean over repeats. ``scored`` is a
    mapping by metric name, or one array scored as ``success``. The bootstrap draws are seeded
    by ``seed`` and the group, and shared by a group's metrics."""
    by_metric = scored if isinstance(scored, Mapping) else {"success": scored}
    by_metric = {name: np.atleast_2d(np.asarray(v, dtype=float)) for name, v in by_metric.items()}
    tasks = np.array([ex.task_id for ex in examples])
    groups: dict[tuple[str, str], list[int]] = {("overall", "all"): list(range(len(examples)))}
    for i, ex in enumerate(examples):
        groups.setdefault(("category", category_of(ex)), []).append(i)
        groups.setdefault(("cell", cell_of(ex)), []).append(i)
        groups.setdefault(("ambiguity", "ambiguous" if ex.task.ambiguous else "unambiguous"), []).append(i)
        groups.setdefault(("colours", colours_of(ex)), []).append(i)
        for relation in sorted(set(ex.task.relations)):
            groups.setdefault(("relation", relation), []).append(i)
    metrics = []
    for (kind, name), idx in groups.items():
        if not idx:
            continue
        # The same draws for each metric of the group.
        rng = np.random.default_rng([seed & 0xFFFFFFFFFFFFFFFF, *f"{kind}/{name}".encode()])
        chosen = {metric: values[:, idx] for metric, values in by_metric.items()}  # (R, n) each
        means = np.stack([values.mean(axis=0) for values in chosen.values()])  # (M, n) over repeats
        intervals = bootstrap_intervals(means, tasks[idx], rng)
        stats = {}
        for (metric, values), (low, high) in zip(chosen.items(), intervals):
            per_repeat = values.mean(axis=1)  # (R,)
            std = float(per_repeat.std(ddof=1)) if len(per_repeat) > 1 else 0.0
            stats[metric] = Stat(float(per_repeat.mean()), std, low, high, tuple(map(float, per_repeat)))
        metrics.append(Metric(kind, name, len(idx), stats))
    order = {"overall": 0, "category": 1, "cell": 2, "ambiguity": 3, "colours": 4, "relation": 5}
    return sorted(metrics, key=lambda m: (order[m.group_kind], m.group_name))


@torch.inference_mode()
def predict_repeats(
    checkpoint: Checkpoint,
    examples: Sequence[Example],
    seeds: Sequence[int],
    batch_size: int = 64,
    device: str = "cpu",
    attention: bool = False,
    on_batch: Callable[[int], None] | None = None,
    offset: int = 0,
) -> list[Predictions]:
    """One forward pass (eval mode, ``alpha_eval``) per seed over examples with features attached.

    Each batch is collated and encoded (parsing, grounding: no random draw in eval mode) once and
    its particles drawn for every seed, each from the seed of the batch's position
    (``seed_for(seed, offset + start)``), so a seed's predictions are those of a pass of its own.
    ``on_batch(n)`` after each batch of n examples of one seed (progress bars). ``offset``: where
    these examples start in a longer list split into shards (a multiple of ``batch_size``), so
    the shards of a list give the predictions of the whole. ``attention``: the first seed's
    ``Predictions`` also carry the soft parser's attention (the same for every seed).
    """
    model, config = checkpoint.model, checkpoint.config
    model.eval()
    particles: list[list[np.ndarray]] = [[] for _ in seeds]
    weights: list[list[np.ndarray]] = [[] for _ in seeds]
    attentions: list[dict[str, np.ndarray]] = []
    for start in range(0, len(examples), batch_size):
        chunk = examples[start : start + batch_size]
        batch = collate(chunk, device, supervision=False)
        encoding = model.encode(batch)
        bounds = torch.tensor([ex.bounds for ex in chunk], dtype=torch.float64, device=device)[:, None, :]
        for r, seed in enumerate(seeds):
            generator = torch.Generator(device=device).manual_seed(seed_for(seed, offset + start))
            out = model(batch, alpha=config.alpha(False), generator=generator, encoding=encoding)
            particles[r].append(denormalise(out.particles.double(), bounds).cpu().numpy())  # (b, K, 2)
            weights[r].append(out.log_weights.double().exp().cpu().numpy())
            if on_batch:
                on_batch(len(chunk))
        if attention:
            attentions.extend(_attention(chunk, out))
    if any(len({p.shape[1] for p in per_seed}) > 1 for per_seed in particles):
        raise ValueError("the model returned different particle counts across batches")
    return [
        Predictions(np.concatenate(p), np.concatenate(w), attentions if attention and r == 0 else None)
        for r, (p, w) in enumerate(zip(particles, weights))
    ]


def _attention(chunk: Sequence[Example], out: ParagonOutput) -> list[dict[str, np.ndarray]]:
    """Per example of a batch, the soft parser's attention over its tokens and the grounding beliefs."""
    rows = []
    for i, ex in enumerate(chunk):
        n, o = len(ex.parse), len(ex.obj_pos)
        rows.append(
            {
                "subject": out.subject_attn[i, :n].float().cpu().numpy(),
                "objects": out.object_attn[i, :, :n].float().cpu().numpy(),
                "relations": out.relation_attn[i, :, :n].float().cpu().numpy(),
                "subject_belief": out.subject_belief[i, :o].float().cpu().numpy(),
                "object_belief": out.object_belief[i, :, :o].float().cpu().numpy(),
            }
        )
    return rows


def predict_examples(
    checkpoint: Checkpoint,
    examples: Sequence[Example],
    seed: int,
    batch_size: int = 64,
    device: str = "cpu",
    attention: bool = False,
    on_batch: Callable[[int], None] | None = None,
    offset: int = 0,
) -> Predictions:
    """One forward pass over examples with one seed (``predict_repeats``)."""
    (predictions,) = predict_repeats(checkpoint, examples, [seed], batch_size, device, attention, on_batch, offset)
    return predictions


def prepared_examples(
    workspace: Workspace, checkpoint: Checkpoint, selection: DataSelection, device: str = "cpu"
) -> list[Example]:
    examples = load_selection(workspace, selection)
    if not examples:
        hint = ""
        if selection.source == "human" and count_instructions(workspace, replace(selection, source="collected")):
            hint = ": the human split holds only the simulated crowd's instructions (use --source collected)"
        raise ValueError(f"no examples for {selection.to_dict()} in {workspace.root}{hint}")
    attach_features(examples, workspace, Encoders(checkpoint.config, device=device), shard_name(selection))
    return examples


def eval_id_for(
    checkpoint_rel: str,
    checkpoint_step: int,
    selection: DataSelection,
    repeats: int,
    seed: int,
    inference: Mapping[str, Any] | None = None,
) -> str:
    parts: list[Any] = [checkpoint_rel, checkpoint_step, selection.to_dict(), repeats, seed]
    if inference:  # evaluations without overrides keep the ids they always had
        parts.append(dict(inference))
    return "e" + hashlib.sha1(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:10]


def evaluate(
    workspace: Workspace,
    ckpt: str | Path,
    selection: DataSelection | None = None,
    repeats: int = 5,
    seed: int = 0,
    batch_size: int = 64,
    device: str = "cpu",
    store: bool = True,
    on_progress: Callable[[int, int], None] | None = None,
    inference: Mapping[str, Any] | None = None,
    backend: str = "local",
    address: str | None = None,
) -> EvaluationResult:
    """Evaluate one checkpoint on a selection (default: the structured test split); store the
    run, its metrics and every prediction. ``on_progress(done, total)`` counts predictions
    (examples x repeats) as they are made. ``inference`` overrides the checkpoint's inference
    settings (``INFERENCE_FIELDS``, e.g. ``{"eval_particles": 200}``). ``backend="ray"`` runs
    the forward passes as Ray tasks on the cluster at ``address`` (``paragon.evaluation_ray``),
    with the same predictions; scoring and storing stay here.

    The evaluation id is a hash of (checkpoint, step, selection, repeats, seed, inference):
    evaluating the same thing again replaces its rows instead of adding a second copy.
    """
    if repeats < 1:
        raise ValueError(f"repeats={repeats}: expected >= 1")
    check_backend(backend, address)
    selection = selection or DataSelection(split="test")
    path = resolve_checkpoint(workspace, ckpt)
    inference = dict(inference or {})
    checkpoint = load_checkpoint(path, device, inference)
    examples = prepared_examples(workspace, checkpoint, selection, device)
    start = time.perf_counter()
    seeds = [seed_for(seed, r) for r in range(repeats)]
    total, done = len(examples) * repeats, 0

    def advance(n: int) -> None:
        nonlocal done
        done += n
        if on_progress:
            on_progress(done, total)

    # Repeat 0 also keeps the soft parser's attention (table prediction_attention, for reports).
    if backend == "ray":
        from paragon.evaluation_ray import predict_repeats_on_ray

        runs = predict_repeats_on_ray(checkpoint, examples, seeds, batch_size, device, address, on_batch=advance)
    else:
        runs = predict_repeats(checkpoint, examples, seeds, batch_size, device, attention=True, on_batch=advance)
    scored = score_repeats(examples, runs)  # (R, N) each
    seconds = time.perf_counter() - start
    metrics = summarise(examples, scored, seed)
    rel = workspace_path(workspace, path)
    eval_id = eval_id_for(rel, checkpoint.step, selection, repeats, seed, inference)
    result = EvaluationResult(eval_id, path, len(examples), repeats, seeds, metrics, scored, seconds, inference)
    if store:
        store_evaluation(workspace, result, checkpoint, selection, examples, runs)
    return result


def store_evaluation(
    workspace: Workspace,
    result: EvaluationResult,
    checkpoint: Checkpoint,
    selection: DataSelection,
    examples: Sequence[Example],
    runs: Sequence[Predictions],
) -> None:
    """Write ``evaluation_runs``, ``evaluation_metrics``, ``predictions``, ``prediction_attention`` at once."""
    overall = result.metric("overall", "all")
    frame = prediction_table(result, examples, runs)  # noqa: F841 - read by DuckDB below
    attention = [
        [result.eval_id, ex.instruction_id, json.dumps(list(ex.parse.tokens) if ex.parse is not None else [])]
        + [json.dumps(np.round(np.asarray(att[key], dtype=float), 4).tolist()) for key in _ATTENTION_KEYS]
        for ex, att in zip(examples, runs[0].attention or [])
    ]
    metric_frame = pd.DataFrame(  # noqa: F841
        [
            {
                "eval_id": result.eval_id,
                "group_kind": m.group_kind,
                "group_name": m.group_name,
                "n_examples": m.n_examples,
                "per_repeat": list(m.stats["success"].per_repeat),
                **{
                    f"{name}{suffix}": getattr(m.stats[name], part)
                    for name in METRICS
                    for suffix, part in _STAT_COLUMNS
                },
            }
            for m in result.metrics
        ]
    )
    with workspace.connect() as con:
        con.execute("BEGIN")
        try:
            for table in ("evaluation_runs", "evaluation_metrics", "predictions", "prediction_attention"):
                con.execute(f"DELETE FROM {table} WHERE eval_id = ?", [result.eval_id])
            con.execute(
                "INSERT INTO evaluation_runs (eval_id, checkpoint, run_id, step, data_selection, repeats, seeds, "
                "alpha, n_examples, success, success_std, seconds, created_at, inference, top1, placeable) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    result.eval_id,
                    workspace_path(workspace, result.checkpoint),
                    checkpoint.run_id,
                    checkpoint.step,
                    json.dumps(selection.to_dict(), sort_keys=True),
                    result.repeats,
                    result.seeds,
                    checkpoint.config.alpha(False),
                    result.n_examples,
                    overall.success,
                    overall.success_std,
                    result.seconds,
                    datetime.now(timezone.utc).replace(tzinfo=None),
                    json.dumps(result.inference, sort_keys=True),
                    overall.stats["top1"].mean,
                    overall.stats["placeable"].mean,
                ],
            )
            stat_columns = ", ".join(f"{name}{suffix}" for name in METRICS for suffix, _ in _STAT_COLUMNS)
            con.execute(
                f"INSERT INTO evaluation_metrics (eval_id, group_kind, group_name, n_examples, per_repeat, "
                f"{stat_columns}) SELECT eval_id, group_kind, group_name, n_examples, "
                f"CAST(per_repeat AS DOUBLE[]), {stat_columns} FROM metric_frame"
            )
            con.execute(
                "INSERT INTO predictions (eval_id, repeat, instruction_id, task_id, seed, success, top1, placeable, "
                "particles, weights, best_x, best_y) SELECT eval_id, repeat, instruction_id, task_id, seed, "
                "success, top1, placeable, CAST(particles AS DOUBLE[][]), CAST(weights AS DOUBLE[]), best_x, best_y "
                "FROM frame"
            )
            if attention:
                con.executemany("INSERT INTO prediction_attention VALUES (?, ?, ?, ?, ?, ?, ?, ?)", attention)
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise


def prediction_table(result: EvaluationResult, examples: Sequence[Example], runs: Sequence[Predictions]) -> pa.Table:
    """The ``predictions`` rows of an evaluation, repeat by repeat, as Arrow columns built from
    the runs' arrays (no Python object per particle)."""
    particles = np.stack([p.particles for p in runs])  # (R, N, K, 2)
    weights = np.stack([p.weights for p in runs])  # (R, N, K)
    R, N, K = weights.shape
    best = np.take_along_axis(particles, weights.argmax(axis=2)[..., None, None], axis=2)[:, :, 0]  # (R, N, 2)
    points = _lists(pa.array(particles.reshape(-1)), 2, R * N * K)
    return pa.table(
        {
            "eval_id": pa.array([result.eval_id] * (R * N)),
            "repeat": pa.array(np.repeat(np.arange(R, dtype=np.int32), N)),
            "instruction_id": pa.array([ex.instruction_id for ex in examples] * R),
            "task_id": pa.array([ex.task_id for ex in examples] * R),
            "seed": pa.array(np.repeat(np.asarray(result.seeds, dtype=np.int64), N)),
            **{name: pa.array(result.scores[name].reshape(-1).astype(float)) for name in METRICS},
            "particles": _lists(points, K, R * N),
            "weights": _lists(pa.array(weights.reshape(-1)), K, R * N),
            "best_x": pa.array(best[..., 0].reshape(-1)),
            "best_y": pa.array(best[..., 1].reshape(-1)),
        }
    )


def _lists(values: pa.Array, width: int, rows: int) -> pa.ListArray:
    """``values`` cut into ``rows`` lists of ``width`` each."""
    return pa.ListArray.from_arrays(pa.array(np.arange(0, rows * width + 1, width, dtype=np.int32)), values)


def placements_for(
    workspace: Workspace,
    ckpt: str | Path,
    task_ids: Sequence[str],
    texts: Sequence[str],
    seed: int = 0,
    batch_size: int = 64,
    device: str = "cpu",
    on_batch: Callable[[int], None] | None = None,
) -> list[float]:
    """Success of the model's placement for each (task, instruction text): QC's execution check.

    For ``qc --with-model``: one forward pass per instruction (eval mode, seeded), scored like
    ``evaluate`` against the task's program; returns floats in [0, 1] in the input order.
    Nothing is stored; the instructions' parses and text vectors go to the cache shard ``given``.
    ``on_batch(n)`` after each batch of n predictions (progress bars).
    """
    if not task_ids:
        return []
    checkpoint = load_checkpoint(resolve_checkpoint(workspace, ckpt), device)
    examples = examples_for(workspace, task_ids, texts)
    attach_features(examples, workspace, Encoders(checkpoint.config, device=device), "given")
    predictions = predict_examples(checkpoint, examples, seed_for(seed, 0), batch_size, device, on_batch=on_batch)
    return score(examples, predictions).tolist()
