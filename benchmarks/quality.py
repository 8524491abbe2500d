"""Benchmark: the model's quality under the evaluation protocol, with the paper's ablations beside it.

    python benchmarks/quality.py --workspace WS [--designs main,no-soft-parsing] [--minutes 45]
                                 [--steps 5000] [--recipe pretrain] [--repeats 5] [--eval-limit 0]
                                 [--curve] [--at-step S] [--prefix quality] [--out quality.json]
                                 [--train-only | --evaluate-only] [--set model.KEY=VALUE ...]

``WS`` is a generated workspace of at least 20K structured tasks, from a seed never used in
development (``paragon-data generate -w WS --scenes 32000 --processes 2 --seed S --width 320
--height 240``). The script

1. fills the feature cache (spaCy parses, text embeddings, image crops) for the training,
   validation and test examples, timed on its own;
2. trains each design in ``--designs`` side by side, one CPU thread each, with ``paragon-data
   train`` (run id ``PREFIX-DESIGN``): the recipe as shipped (``main``) and the paper's
   ablations of it (``DESIGNS``: no soft parsing, no particles, no resampling) or the recipe on
   10% of the training examples (``data-10``). Every design follows the same cosine schedule of
   ``--steps`` steps and stops there or after ``--minutes`` of training, whichever comes first;
   every step checkpoint is kept;
3. evaluates each run's last checkpoint (or its step ``--at-step`` checkpoint, to compare runs
   that stopped at different steps at the same point of the one schedule) on the structured val
   and test splits, ``--repeats`` seeded forward passes each, one thread per process, with
   ``--set``'s inference settings when given; ``--evaluate-only`` skips 1 and 2, ``--train-only``
   stops after 2;
4. with ``--curve``, evaluates every step checkpoint of each run on val (one repeat): the
   learning curve, success against training steps and minutes.

It prints one JSON object (also written to ``--out``): per run the steps, examples, samples/s and
training seconds, and for ``val`` (``"use": "choices"``: the split every choice is made on) and
``test`` (``"use": "report"``: read only to report) each group of the evaluation (overall,
single / comp / comp*, each without and with ambiguity, held-out colours, each relation) with the
three metrics side by side (``success``, the paper's metric; ``top1``; ``placeable``, which also
needs the table and clearance), each with its spread over repeats and its 95% bootstrap interval
over tasks. Targets (issues 30 and 31): 85 / 80 / 75 on unambiguous single / comp / comp*, then
the paper's 93.5 / 92.1 / 90.2; the no-soft-parsing ablation at least 30 points lower on comp*.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from paragon.cache import Encoders  # noqa: E402
from paragon.data import DataSelection  # noqa: E402
from paragon.evaluation import EvaluationResult, evaluate  # noqa: E402
from paragon.recipe import inference_overrides, load_recipe  # noqa: E402
from paragon.training import prepare_examples  # noqa: E402
from paragon_data.workspace import open_workspace  # noqa: E402

# Each design's recipe overrides; ``data-10`` gets its example limit from the training set's size.
DESIGNS = {
    "main": [],
    "no-soft-parsing": ["model.soft_parsing=false"],
    "no-particles": ["model.particles=false"],
    "no-resampling": ["model.resampling=false"],
    "data-10": [],
}
DATA_FRACTIONS = {"data-10": 0.1}
SPLITS = {"val": "choices", "test": "report"}  # structured split evaluated: what its figures are for
GROUPS = ("overall", "category", "cell", "colours", "relation")  # evaluation groups printed


def train_side_by_side(workspace: Path, args: argparse.Namespace, n_train: int) -> dict[str, dict]:
    """Every design at once, one thread each; each run's last output lines and wall time."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    procs = {}
    for design in args.designs:
        name = f"{args.prefix}-{design}"
        overrides = [*DESIGNS[design], "train.num_threads=1", f"train.max_minutes={args.minutes}"]
        overrides += ["train.keep_checkpoints=0"]
        if design in DATA_FRACTIONS:
            overrides.append(f"data.limit={max(1, round(DATA_FRACTIONS[design] * n_train))}")
        command = [
            sys.executable, "-m", "paragon_data", "train", "-w", str(workspace), "--recipe", args.recipe,
            "--run-name", name, "--max-steps", str(args.steps), "--no-progress",
            *(part for o in overrides for part in ("--set", o)),
        ]  # fmt: skip
        log = open(workspace / "logs" / f"{name}.log", "w", encoding="utf-8")
        procs[name] = (subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env), log, time.time())
    out = {}
    for name, (proc, log, started) in procs.items():
        code = proc.wait()
        log.close()
        text = (workspace / "logs" / f"{name}.log").read_text(encoding="utf-8")
        if code != 0:
            raise SystemExit(f"training {name} failed (exit {code}):\n{text[-3000:]}")
        out[name] = {"wall_s": round(time.time() - started, 1), "output": text.strip().splitlines()[-2:]}
    return out


def fill_feature_cache(workspace: Path, recipe: str) -> dict:
    """Parse, embed and crop the training, val and test examples once, before the runs start
    (they share the cache; filling it from several at once would race)."""
    started = time.perf_counter()
    config = load_recipe(recipe).model_config()
    encoders = Encoders(config)
    ws = open_workspace(workspace)
    counts = {"train_examples": len(prepare_examples(ws, load_recipe(recipe).data.selection(), encoders))}
    for split in SPLITS:
        counts[f"{split}_examples"] = len(prepare_examples(ws, DataSelection(split=split), encoders))
    return {**counts, "seconds": round(time.perf_counter() - started, 1)}


def run_facts(workspace: Path, name: str) -> dict:
    """Steps, examples and timings of a finished run, from the workspace's tables."""
    ws = open_workspace(workspace)
    with ws.connect(read_only=True) as con:
        step, status, n = con.execute(
            "SELECT last_step, status, n_examples FROM training_runs WHERE run_id = ?", [name]
        ).fetchone()
        seconds, sps = con.execute(
            "SELECT max(elapsed_s), avg(samples_per_s) FROM training_log WHERE run_id = ? AND phase = 'train'", [name]
        ).fetchone()
    return {"steps": step, "status": status, "examples": n, "train_s": round(seconds or 0, 1), "samples_per_s": sps}


def step_minutes(workspace: Path, name: str) -> dict[int, float]:
    """Training minutes at each logged step of a run (its ``training_log``)."""
    with open_workspace(workspace).connect(read_only=True) as con:
        rows = con.execute(
            "SELECT step, elapsed_s FROM training_log WHERE run_id = ? AND phase = 'train'", [name]
        ).fetchall()
    return {int(step): round(seconds / 60, 2) for step, seconds in rows}


def checkpoint_of(workspace: Path, name: str, step: int | None) -> str:
    """The run's last checkpoint, or its checkpoint at ``step``."""
    if step is None:
        return f"{name}/last"
    path = workspace / "checkpoints" / name / f"step-{step:08d}.pt"
    if not path.is_file():
        raise SystemExit(f"run {name} has no checkpoint at step {step} ({path})")
    return str(path)


def evaluate_run(workspace: Path, ckpt: str, split: str, limit: int, repeats: int, inference: dict) -> dict:
    """One checkpoint's metrics per group on one structured split, on one thread (in its own process)."""
    # On 2 busy cores torch's two threads were 3-5x slower than one (measured here).
    torch.set_num_threads(1)
    selection = DataSelection(split=split, limit=limit)
    evaluation = evaluate(open_workspace(workspace), ckpt, selection, repeats=repeats, inference=inference)
    return summarise(split, evaluation)


def summarise(split: str, evaluation: EvaluationResult) -> dict:
    """One evaluation as printed: what the split is for, its size, per-group metrics, seconds."""
    groups: dict[str, dict] = {}
    for m in evaluation.metrics:
        if m.group_kind in GROUPS:
            stats = {name: percent(stat) for name, stat in m.stats.items()}
            groups.setdefault(m.group_kind, {})[m.group_name] = {"n": m.n_examples, **stats}
    return {
        "use": SPLITS[split],
        "examples": evaluation.n_examples,
        "repeats": len(evaluation.seeds),
        **groups,
        "eval_s": round(evaluation.seconds, 1),
    }


def percent(stat) -> dict:
    """One metric of one group in percent: mean, spread over repeats, bootstrap interval over tasks."""
    return {
        "pct": round(100 * stat.mean, 1),
        "std": round(100 * stat.std, 1),
        "ci95": [round(100 * stat.ci_low, 1), round(100 * stat.ci_high, 1)],
    }


def learning_curve(workspace: Path, name: str, limit: int, pool: ProcessPoolExecutor) -> list[dict]:
    """Val success of every step checkpoint of a run (one repeat), with its training minutes."""
    paths = sorted((workspace / "checkpoints" / name).glob("step-*.pt"))
    minutes = step_minutes(workspace, name)
    jobs = [(workspace, str(p), "val", limit, 1, {}) for p in paths]
    points = []
    for path, result in zip(paths, pool.map(evaluate_run, *zip(*jobs))):
        step = int(path.stem.split("-")[1])
        overall = result["overall"]["all"]
        cells = {cell: result["cell"][cell]["success"]["pct"] for cell in result.get("cell", {})}
        success = overall["success"]["pct"]
        points.append({"step": step, "minutes": minutes.get(step), "success": success, "cells": cells})
    return points


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, required=True)
    parser.add_argument("--designs", default="main,no-soft-parsing", help=f"comma-separated, of {', '.join(DESIGNS)}")
    parser.add_argument("--recipe", default="pretrain")
    parser.add_argument("--minutes", type=float, default=45.0)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--eval-limit", type=int, default=0)
    parser.add_argument("--at-step", type=int, default=None, help="evaluate each run's checkpoint at this step")
    parser.add_argument("--curve", action="store_true", help="also evaluate every step checkpoint on val")
    parser.add_argument("--curve-limit", type=int, default=0, help="val examples per curve point, 0 = all")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--prefix", default="quality", help="run ids PREFIX-DESIGN")
    parser.add_argument("--evaluate-only", action="store_true", help="evaluate the PREFIX runs, do not train")
    parser.add_argument("--train-only", action="store_true", help="train, and evaluate later with --evaluate-only")
    parser.add_argument("--set", action="append", default=[], help="an inference setting, model.KEY=VALUE")
    args = parser.parse_args()
    args.designs = [d.strip() for d in args.designs.split(",") if d.strip()]
    unknown = sorted(set(args.designs) - set(DESIGNS))
    if unknown or not args.designs:
        parser.error(f"--designs: unknown {unknown or 'none given'}; choose from {', '.join(DESIGNS)}")
    if args.train_only and args.evaluate_only:
        parser.error("--train-only and --evaluate-only exclude each other")
    return args


def main() -> None:
    args = parse_args()
    workspace = args.workspace.resolve()
    inference = inference_overrides(args.set)
    result: dict = {"recipe": args.recipe, "minutes": args.minutes, "steps_planned": args.steps, "runs": {}}
    result["inference"], result["at_step"], result["curve_limit"] = inference, args.at_step, args.curve_limit
    with open_workspace(workspace).connect(read_only=True) as con:
        result["tasks"] = dict(con.execute("SELECT split, count(*) FROM tasks GROUP BY 1").fetchall())
    names = [f"{args.prefix}-{design}" for design in args.designs]
    trained: dict[str, dict] = {name: {} for name in names}
    if not args.evaluate_only:
        result["feature_cache"] = fill_feature_cache(workspace, args.recipe)
        trained = train_side_by_side(workspace, args, result["feature_cache"]["train_examples"])
    if args.train_only:
        result["runs"] = {name: {**run_facts(workspace, name), **trained[name]} for name in names}
        report(result, args.out)
        return
    keys = [(name, split) for name in names for split in SPLITS]
    ckpts = {name: checkpoint_of(workspace, name, args.at_step) for name in names}
    jobs = [(workspace, ckpts[name], split, args.eval_limit, args.repeats, inference) for name, split in keys]
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        evaluations = list(pool.map(evaluate_run, *zip(*jobs)))
        curves = {name: learning_curve(workspace, name, args.curve_limit, pool) for name in names if args.curve}
    for name in names:
        result["runs"][name] = {**run_facts(workspace, name), **trained[name]}
        if name in curves:
            result["runs"][name]["curve"] = curves[name]
    for (name, split), evaluation in zip(keys, evaluations):
        result["runs"][name][split] = {"checkpoint": ckpts[name], **evaluation}
    report(result, args.out)


def report(result: dict, out: Path | None) -> None:
    """Print the result as JSON, and write it to ``out`` when given."""
    text = json.dumps(result, indent=2)
    print(text)
    if out:
        out.write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
