"""Benchmark ``evaluate``: tasks/s of the local backend (the baseline) and of the Ray backend, in one run.

Usage: python benchmarks/evaluate.py [--workspace WS --ckpt RUN | --scenes 300] [--recipe pretrain]
       [--repeats 2] [--limit 0] [--ray-cpus 2] [--threads 0]

Without ``--workspace`` a temporary one is generated (``--scenes`` at 320x240) and the recipe is
trained for ``--train-steps`` steps (evaluation speed does not depend on how well it places).
Then, on the test split (features cached before anything is timed): ``evaluate`` with the local
backend, its time split into the forward passes (``predict_examples``) and scoring
(``programs.success`` via ``evaluation.score``), and ``evaluate --backend ray`` on a Ray instance
of ``--ray-cpus`` CPUs started here; the two are checked to give the same successes. A task is
one example x one repeat. Prints one JSON object; CPU seconds are this process's (all threads)
and are the figure to compare on a shared machine (for Ray, only the driver's are seen).
"""

from __future__ import annotations

import argparse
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
from paragon.evaluation import evaluate, predict_examples, prepared_examples, score  # noqa: E402
from paragon.recipe import load_recipe  # noqa: E402
from paragon.seeding import seed_for  # noqa: E402
from paragon.training import train  # noqa: E402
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=None)
    parser.add_argument("--ckpt", default=None)
    parser.add_argument("--scenes", type=int, default=300)
    parser.add_argument("--recipe", default="pretrain")
    parser.add_argument("--train-steps", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--limit", type=int, default=0)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--ray-cpus", type=int, default=2)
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

        runs, forward_wall, forward_cpu = timed(
            lambda: [predict_examples(checkpoint, examples, s, args.batch_size) for s in seeds]
        )
        _, score_wall, score_cpu = timed(lambda: [score(examples, p) for p in runs])
        local, local_wall, local_cpu = timed(
            evaluate, workspace, ckpt, selection, args.repeats, batch_size=args.batch_size, store=False
        )
        import ray

        ray.init(num_cpus=args.ray_cpus, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
        try:
            on_ray, ray_wall, ray_cpu = timed(
                evaluate,
                workspace,
                ckpt,
                selection,
                args.repeats,
                batch_size=args.batch_size,
                store=False,
                backend="ray",
            )
        finally:
            ray.shutdown()
    print(
        json.dumps(
            {
                "benchmark": "evaluate",
                "recipe": args.recipe,
                "examples": len(examples),
                "repeats": args.repeats,
                "tasks": tasks,
                "particles": checkpoint.config.effective_eval_particles,
                "torch_threads": torch.get_num_threads(),
                "local_baseline": {
                    **rates(tasks, local_wall, local_cpu),
                    "seconds_in_evaluate": round(local.seconds, 2),
                    "forward": rates(tasks, forward_wall, forward_cpu),
                    "scoring": rates(tasks, score_wall, score_cpu),
                },
                "ray": {
                    "wall_s": round(ray_wall, 2),
                    "driver_cpu_s": round(ray_cpu, 2),  # the workers' CPU time is not seen from here
                    "tasks_per_s": round(tasks / ray_wall, 1),
                    "seconds_in_evaluate": round(on_ray.seconds, 2),
                    "cpus": args.ray_cpus,
                },
                "identical_successes": bool(np.array_equal(local.success, on_ray.success)),
                "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load": os.getloadavg()},
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
