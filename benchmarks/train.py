"""Benchmark training and evaluation: training samples/s and peak memory of a recipe, evaluation tasks/s.

Usage: python benchmarks/train.py [--workspace WS] [--scenes 300] [--recipe pretrain] [--steps 40]
       [--warmup 5] [--device cpu] [--threads 0] [--eval-limit 200]

Without ``--workspace`` a temporary one is generated (``--scenes`` at 320x240). Training runs
``warmup + steps`` steps of the recipe (a fresh run each time); samples/s counts the steps after
the warm-up (data collation included, feature caching excluded: it is timed on its own).
Evaluation runs one repeat over at most ``--eval-limit`` test examples: tasks/s includes the
forward pass, denormalising and ``programs.success``. Peak memory is the largest resident memory
of this process (and, on CUDA, the largest allocated GPU memory). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch
from memory import PeakMemory  # benchmarks/memory.py, beside this script

from paragon.cache import Encoders, attach_features
from paragon.data import DataSelection, load_selection
from paragon.evaluation import evaluate
from paragon.recipe import load_recipe
from paragon.training import shard_name, train
from paragon_data.workspace import Workspace, init_workspace, open_workspace


def generated(root: Path, scenes: int) -> Workspace:
    from paragon_data.generate import run_generation

    workspace = init_workspace(root)
    config = replace(workspace.config.generate, image_width=320, image_height=240, seed=0)
    run_generation(workspace, config, scenes, workers=min(2, os.cpu_count() or 1))
    return workspace


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=None)
    parser.add_argument("--scenes", type=int, default=300)
    parser.add_argument("--recipe", default="pretrain")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--device", default=None)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--eval-limit", type=int, default=200)
    parser.add_argument("--set", action="append", default=[], help="recipe override section.key=value")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        workspace = open_workspace(args.workspace) if args.workspace else generated(Path(tmp) / "ws", args.scenes)
        generate_s = time.perf_counter() - t0
        recipe = load_recipe(args.recipe, args.set).with_overrides(
            max_steps=args.warmup + args.steps,
            log_every=1,
            checkpoint_every=10**9,
            device=args.device,
            batch_size=args.batch_size,
            keep_checkpoints=1,
        )
        config = recipe.model_config()
        device = recipe.train.device
        encoders = Encoders(config, device="cuda" if device.startswith("cuda") else "cpu")
        memory = PeakMemory()
        memory.start()

        t0 = time.perf_counter()
        selection = recipe.data.selection()
        examples = load_selection(workspace, selection)
        attach_features(examples, workspace, encoders, shard_name(selection))
        features_s = time.perf_counter() - t0

        memory.reset()
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        stamps: list[float] = []
        run_name = f"bench-{int(time.time())}"
        result = train(
            workspace, recipe, run_name=run_name, progress=False, encoders=encoders,
            on_log=lambda step, parts: stamps.append(time.perf_counter()),
        )  # fmt: skip
        measured = stamps[args.warmup - 1 :] if args.warmup else [stamps[0] - 1e-9, *stamps]
        train_sps = recipe.train.batch_size * (len(measured) - 1) / (measured[-1] - measured[0])
        train_peak = memory.peak
        gpu_peak = torch.cuda.max_memory_allocated() if device.startswith("cuda") else None

        memory.reset()
        evaluation = evaluate(
            workspace, result.checkpoint, DataSelection(split="test", limit=args.eval_limit), repeats=1,
            device=device, store=False,
        )  # fmt: skip
        memory.stop.set()
        out = {
            "benchmark": "train",
            "recipe": recipe.name,
            "device": device,
            "torch_threads": torch.get_num_threads(),
            "model": {
                k: getattr(config, k)
                for k in ("num_particles", "gnn_iters", "particle_dim", "text_encoder", "vision_encoder")
            },
            "batch_size": recipe.train.batch_size,
            "train_examples": result.n_examples,
            "measured_steps": len(measured) - 1,
            "train_samples_per_s": round(train_sps, 1),
            "train_peak_rss_mb": round(train_peak / 2**20, 1),
            "train_peak_gpu_mb": round(gpu_peak / 2**20, 1) if gpu_peak is not None else None,
            "feature_cache_fill_s": round(features_s, 2),
            "eval_examples": evaluation.n_examples,
            "eval_tasks_per_s": round(evaluation.n_examples * evaluation.repeats / evaluation.seconds, 1),
            "eval_peak_rss_mb": round(memory.peak / 2**20, 1),
            "generate_s": round(generate_s, 1) if not args.workspace else None,
            "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load_1min": os.getloadavg()[0]},
        }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
