"""Benchmark ``evaluate``: tasks/s now beside the path it replaced, measured in one run, and on Ray.

Usage: python benchmarks/evaluate.py [--workspace WS --ckpt RUN | --scenes 300] [--recipe pretrain]
       [--repeats 5] [--limit 0] [--ray-cpus 2] [--threads 0] [--no-ray]

Without ``--workspace`` a temporary one is generated (``--scenes`` at 320x240) and the recipe is
trained for ``--train-steps`` steps (evaluation speed does not depend on how well it places).
Then, on the test split (features cached before anything is timed):

* ``previous``: the path ``evaluate`` took before (kept here only, to measure against):
  ``predict_repeats`` with the particle GNN's differentiable path (``ParticleGNN.iterate``:
  every particle computed on the whole batch, each context particle's observation computed
  again), then ``score_repeats`` and ``summarise``; forward passes, scoring and ``summarise``
  timed apart;
* ``current``: the same stages as ``evaluate`` runs them now: ``predict_repeats`` without
  autograd (``ParticleGNN.iterate_blocked``: each distinct resampled particle once, on blocks
  that stay in cache), ``score_repeats``, ``summarise``;
* ``evaluate_call``: the whole ``evaluate(..., store=False)`` call (loading the checkpoint and
  the examples included), and ``store_s``, what ``store_evaluation`` then takes (it writes the
  evaluation into the workspace, as ``evaluate`` does; running again replaces it);
* ``ray``: ``evaluate --backend ray`` on a Ray instance of ``--ray-cpus`` CPUs started here.

All are checked to give the same particles, scores and metrics to the last bit. A task is one
example x one repeat. Prints one JSON object; CPU seconds are this process's (all threads) and
are the figure to compare on a shared machine (for Ray, only the driver's are seen).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

# The repository first: its ``finetune`` package (the shipped recipes), not benchmarks/finetune.py.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from train import generated  # noqa: E402  (benchmarks/train.py, beside this script)

from paragon.checkpoint import load_checkpoint, resolve_checkpoint  # noqa: E402
from paragon.data import DataSelection  # noqa: E402
from paragon.evaluation import (  # noqa: E402
    evaluate,
    predict_repeats,
    prepared_examples,
    score_repeats,
    store_evaluation,
    summarise,
)
from paragon.recipe import load_recipe  # noqa: E402
from paragon.seeding import seed_for  # noqa: E402
from paragon.training import train  # noqa: E402
from paragon_data.programs import METRICS  # noqa: E402
from paragon_data.workspace import open_workspace  # noqa: E402


def timed(function, *args, **kwargs):
    """``function(...)``, its wall seconds and this process's CPU seconds."""
    wall, cpu = time.perf_counter(), time.process_time()
    value = function(*args, **kwargs)
    return value, time.perf_counter() - wall, time.process_time() - cpu


def rates(tasks: int, wall: float, cpu: float) -> dict:
    return {
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "tasks_per_s": round(tasks / wall, 1),
        "tasks_per_cpu_s": round(tasks / cpu, 1) if cpu else None,
    }


def stages(
    tasks: int, forward: tuple[float, float], scoring: tuple[float, float], summary: tuple[float, float]
) -> dict:
    """The rates of one path, each stage a (wall, CPU) pair: forward passes, scoring and
    ``summarise`` together, then apart."""
    return {
        **rates(tasks, forward[0] + scoring[0] + summary[0], forward[1] + scoring[1] + summary[1]),
        "forward": rates(tasks, *forward),
        "scoring": rates(tasks, *scoring),
        "summarise_s": round(summary[0], 2),
    }


@contextlib.contextmanager
def differentiable_gnn(model: torch.nn.Module):
    """The particle GNN's differentiable path (``ParticleGNN.iterate``), which evaluation ran
    before: grad mode on (the GNN's switch), every parameter frozen so that no graph is recorded."""
    flags = [p.requires_grad for p in model.parameters()]
    model.requires_grad_(False)
    try:
        with torch.enable_grad():
            yield
    finally:
        for p, flag in zip(model.parameters(), flags):
            p.requires_grad_(flag)


def previous_predictions(checkpoint, examples, seeds, batch_size):
    """``predict_repeats`` (its body, without its inference mode) on the GNN's differentiable path."""
    with differentiable_gnn(checkpoint.model):
        return predict_repeats.__wrapped__(checkpoint, examples, seeds, batch_size, attention=True)


def same(a, b) -> bool:
    """Scores and metrics equal to the last bit."""
    return all(np.array_equal(a.scores[name], b.scores[name]) for name in METRICS) and a.metrics == b.metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=None)
    parser.add_argument("--ckpt", default=None)
    parser.add_argument("--scenes", type=int, default=300)
    parser.add_argument("--recipe", default="pretrain")
    parser.add_argument("--train-steps", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--limit", type=int, default=0)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--ray-cpus", type=int, default=2)
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray backend")
    parser.add_argument("--threads", type=int, default=0)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        workspace = open_workspace(args.workspace) if args.workspace else generated(Path(tmp) / "ws", args.scenes)
        ckpt = args.ckpt
        if ckpt is None:
            recipe = load_recipe(args.recipe).with_overrides(max_steps=args.train_steps, checkpoint_every=10**9)
            ckpt = train(workspace, recipe, run_name="bench-eval", progress=False).checkpoint
        selection = DataSelection(split="test", limit=args.limit)
        checkpoint = load_checkpoint(resolve_checkpoint(workspace, ckpt))
        examples = prepared_examples(workspace, checkpoint, selection)  # fills the feature cache, untimed
        tasks = len(examples) * args.repeats
        seeds = [seed_for(0, r) for r in range(args.repeats)]
        batch = args.batch_size

        old_runs, old_forward_wall, old_forward_cpu = timed(previous_predictions, checkpoint, examples, seeds, batch)
        old_scored, old_score_wall, old_score_cpu = timed(score_repeats, examples, old_runs)
        _, old_sum_wall, old_sum_cpu = timed(summarise, examples, old_scored, 0)
        runs, forward_wall, forward_cpu = timed(predict_repeats, checkpoint, examples, seeds, batch, attention=True)
        scored, score_wall, score_cpu = timed(score_repeats, examples, runs)
        _, sum_wall, sum_cpu = timed(summarise, examples, scored, 0)
        local, local_wall, local_cpu = timed(
            evaluate, workspace, ckpt, selection, args.repeats, batch_size=batch, store=False
        )
        _, store_wall, _ = timed(store_evaluation, workspace, local, checkpoint, selection, examples, runs)
        previous = stages(
            tasks, (old_forward_wall, old_forward_cpu), (old_score_wall, old_score_cpu), (old_sum_wall, old_sum_cpu)
        )
        current = stages(tasks, (forward_wall, forward_cpu), (score_wall, score_cpu), (sum_wall, sum_cpu))
        identical = all(
            np.array_equal(old_scored[name], local.scores[name]) and np.array_equal(scored[name], local.scores[name])
            for name in METRICS
        ) and all(
            np.array_equal(a.particles, b.particles) and np.array_equal(a.weights, b.weights)
            for a, b in zip(old_runs, runs)
        )
        on_ray = None
        if not args.no_ray:
            import ray

            ray.init(num_cpus=args.ray_cpus, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
            try:
                on_ray, ray_wall, ray_cpu = timed(
                    evaluate, workspace, ckpt, selection, args.repeats, batch_size=batch, store=False, backend="ray"
                )
            finally:
                ray.shutdown()
    record = {
        "benchmark": "evaluate",
        "recipe": args.recipe,
        "examples": len(examples),
        "repeats": args.repeats,
        "tasks": tasks,
        "particles": checkpoint.config.effective_eval_particles,
        "torch_threads": torch.get_num_threads(),
        "previous": previous,
        "current": current,
        "speedup_wall": round(current["tasks_per_s"] / previous["tasks_per_s"], 2),
        "speedup_cpu": round(current["tasks_per_cpu_s"] / previous["tasks_per_cpu_s"], 2),
        "evaluate_call": {  # the whole call: loading the checkpoint and the examples included
            **rates(tasks, local_wall, local_cpu),
            "seconds_in_evaluate": round(local.seconds, 2),
            "store_s": round(store_wall, 2),
        },
        "identical_to_previous": bool(identical and local.metrics == summarise(examples, old_scored, 0)),
    }
    if on_ray is not None:
        record["ray"] = {
            "wall_s": round(ray_wall, 2),
            "driver_cpu_s": round(ray_cpu, 2),  # the workers' CPU time is not seen from here
            "tasks_per_s": round(tasks / ray_wall, 1),
            "seconds_in_evaluate": round(on_ray.seconds, 2),
            "cpus": args.ray_cpus,
            "identical_to_local": same(on_ray, local),
        }
    record["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(), "load": os.getloadavg()}
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
