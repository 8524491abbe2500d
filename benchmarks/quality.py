"""Benchmark: the model's quality with the CPU recipe, and the no-soft-parsing ablation beside it.

    python benchmarks/quality.py --workspace WS [--minutes 45] [--steps 2000] [--recipe pretrain]
                                 [--repeats 3] [--eval-limit 0] [--prefix quality] [--out quality.json]
                                 [--evaluate-only] [--set model.KEY=VALUE ...]

``WS`` is a generated workspace (issue 5 asks for at least 20K structured tasks:
``paragon-data generate -w WS --scenes 32000 --processes 2 --width 320 --height 240``). The script

1. fills the feature cache (spaCy parses, text embeddings, image crops) for the training,
   validation and test examples, timed on its own;
2. trains two runs side by side, one CPU thread each, with ``paragon-data train``: the recipe as
   shipped (``PREFIX-main``) and the same recipe with ``model.soft_parsing=false``
   (``PREFIX-no-soft-parsing``; ``--prefix`` defaults to ``quality``), each stopped after
   ``--minutes`` of training (``train.max_minutes``; the cosine schedule spans ``--steps``,
   which should end near that time);
3. evaluates both on the structured val and test splits (``--repeats`` forward passes with
   different seeds), side by side, one thread each, with ``--set``'s inference settings
   (``evaluate --set``) when given; ``--evaluate-only`` skips 1 and 2 and evaluates the runs an
   earlier call trained;

and prints one JSON object (also written to ``--out``): per run the training steps, examples,
samples/s, feature-caching and training seconds, and for each of ``val`` (``"use": "choices"``:
the split every choice of recipe, inference setting and stopping point is made on) and ``test``
(``"use": "report"``: read only to report) per category (single / comp / comp*, each
without and with ambiguity) the three metrics side by side (``success``, the paper's metric;
``top1``; ``placeable``, which also needs the table and clearance), each with its spread over
repeats and its 95% bootstrap interval over tasks. Targets (issue 5): at least
85% single, 80% comp and 75% comp* without ambiguity, within 5 points with ambiguity, and the
ablation at least 10 points lower on comp*.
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

RUNS = {"main": [], "no-soft-parsing": ["--set", "model.soft_parsing=false"]}  # run id: PREFIX-NAME
SPLITS = {"val": "choices", "test": "report"}  # structured split evaluated: what its figures are for
CELLS = tuple(f"{c}/{a}" for c in ("single", "comp", "comp*") for a in ("unambiguous", "ambiguous"))


def train_side_by_side(workspace: Path, recipe: str, minutes: float, steps: int, prefix: str) -> dict[str, dict]:
    """Both runs at once, one thread each; each run's command line output and wall time."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    procs = {}
    for suffix, extra in RUNS.items():
        name = f"{prefix}-{suffix}"
        command = [
            sys.executable, "-m", "paragon_data", "train", "-w", str(workspace), "--recipe", recipe,
            "--run-name", name, "--max-steps", str(steps), "--set", "train.num_threads=1",
            "--set", f"train.max_minutes={minutes}", "--no-progress", *extra,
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
    """Parse, embed and crop the training and test examples once, before the two runs start
    (they share the cache; filling it from both at once would race)."""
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


def evaluate_run(workspace: Path, name: str, split: str, limit: int, repeats: int, inference: dict) -> dict:
    """One run's metrics per cell on one structured split, on one thread (in its own process)."""
    # On 2 busy cores torch's two threads were 3-5x slower than one (measured here).
    torch.set_num_threads(1)
    selection = DataSelection(split=split, limit=limit)
    evaluation = evaluate(open_workspace(workspace), name, selection, repeats=repeats, inference=inference)
    return summarise(split, evaluation)


def summarise(split: str, evaluation: EvaluationResult) -> dict:
    """One evaluation as printed: what the split is for, its size, per-cell metrics, seconds."""
    by_cell = {m.group_name: m for m in evaluation.metrics if m.group_kind == "cell"}
    cells = {
        cell: {"n": by_cell[cell].n_examples, **{name: percent(stat) for name, stat in by_cell[cell].stats.items()}}
        for cell in CELLS if cell in by_cell
    }  # fmt: skip
    return {
        "use": SPLITS[split],
        "examples": evaluation.n_examples,
        "cells": cells,
        "eval_s": round(evaluation.seconds, 1),
    }


def percent(stat) -> dict:
    """One metric of one cell in percent: mean, spread over repeats, bootstrap interval over tasks."""
    return {
        "pct": round(100 * stat.mean, 1),
        "std": round(100 * stat.std, 1),
        "ci95": [round(100 * stat.ci_low, 1), round(100 * stat.ci_high, 1)],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, required=True)
    parser.add_argument("--recipe", default="pretrain")
    parser.add_argument("--minutes", type=float, default=45.0)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--eval-limit", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--prefix", default="quality", help="run ids PREFIX-main and PREFIX-no-soft-parsing")
    parser.add_argument("--evaluate-only", action="store_true", help="evaluate the PREFIX runs, do not train")
    parser.add_argument("--set", action="append", default=[], help="an inference setting, model.KEY=VALUE")
    args = parser.parse_args()
    workspace = args.workspace.resolve()
    inference = inference_overrides(args.set)
    result: dict = {"recipe": args.recipe, "minutes": args.minutes, "steps_planned": args.steps, "runs": {}}
    result["inference"] = inference
    with open_workspace(workspace).connect(read_only=True) as con:
        result["tasks"] = dict(con.execute("SELECT split, count(*) FROM tasks GROUP BY 1").fetchall())
    names = [f"{args.prefix}-{suffix}" for suffix in RUNS]
    trained: dict[str, dict] = {name: {} for name in names}
    if not args.evaluate_only:
        result["feature_cache"] = fill_feature_cache(workspace, args.recipe)
        trained = train_side_by_side(workspace, args.recipe, args.minutes, args.steps, args.prefix)
    jobs = [(workspace, n, split, args.eval_limit, args.repeats, inference) for n in names for split in SPLITS]
    with ProcessPoolExecutor(len(names), mp_context=multiprocessing.get_context("spawn")) as pool:
        evaluations = list(pool.map(evaluate_run, *zip(*jobs)))
    for name in names:
        result["runs"][name] = {**run_facts(workspace, name), **trained[name]}
    for (_, name, split, *_), evaluation in zip(jobs, evaluations):
        result["runs"][name][split] = evaluation
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
