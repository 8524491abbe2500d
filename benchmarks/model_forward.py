"""Benchmark the ParaGon model: forward + backward + Adam step, samples per second.

Usage: python benchmarks/model_forward.py [--batch-size 32] [--threads 2] [--steps 6] [--warmup 2]
Prints one JSON object: for the paper's model (finetune/paper.toml) at K=32, T=8, D=128 and at
its own K=100, T=16, D=128, with the crop CNN trained in the model (the offline default) and with cached
frozen crop features, the median step time and samples per second; also the machine's matmul
speed before and after, and its load, since a shared machine's numbers vary severalfold. Batches are fabricated with
the interface's shapes: 16 tokens (MiniLM's 384-d vectors), 8 objects, 32 px crops.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from paragon.configuration_paragon import ParagonConfig
from paragon.losses import paragon_loss
from paragon.modeling_paragon import ParagonModel
from paragon.parsing import DEP_LABELS, POS_TAGS, Parse, batch_parses
from paragon.recipe import load_recipe

PAPER_RECIPE = Path(__file__).resolve().parents[1] / "finetune" / "paper.toml"
SETTINGS = {
    "cpu": {"num_particles": 32, "gnn_iters": 8, "particle_dim": 128},
    "paper": {"num_particles": 100, "gnn_iters": 16, "particle_dim": 128},
}


def fabricate(config: ParagonConfig, batch_size: int, tokens: int, objects: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    parses = []
    for _ in range(batch_size):
        heads = (0, *(int(rng.integers(0, i)) for i in range(1, tokens)))
        parses.append(
            Parse(
                text="",
                tokens=("w",) * tokens,
                offsets=(0,) * tokens,
                pos_ids=tuple(int(x) for x in rng.integers(1, len(POS_TAGS), tokens)),
                heads=heads,
                dep_ids=tuple(int(x) for x in rng.integers(0, len(DEP_LABELS), tokens)),
            )
        )
    g = torch.Generator().manual_seed(seed)
    batch = batch_parses(parses)
    S = config.crop_size
    batch.update(
        word_emb=torch.randn(batch_size, tokens, config.word_dim, generator=g),
        obj_feat=torch.randn(batch_size, objects, config.visual_dim, generator=g),
        obj_crops=torch.rand(batch_size, objects, 3, S, S, generator=g),
        obj_mask=torch.ones(batch_size, objects, dtype=torch.bool),
        obj_pos=torch.rand(batch_size, objects, 2, generator=g) * 2 - 1,
        obj_box=torch.rand(batch_size, objects, 4, generator=g),
        target_pos=torch.rand(batch_size, 2, generator=g) * 2 - 1,
        subject_index=torch.zeros(batch_size, dtype=torch.long),
    )
    return batch


def measure(config: ParagonConfig, batch: dict, steps: int, warmup: int) -> dict:
    torch.manual_seed(0)
    model = ParagonModel(config).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    times = []
    for step in range(warmup + steps):
        start = time.perf_counter()
        loss, _ = paragon_loss(model(batch), batch, config)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        if step >= warmup:
            times.append(time.perf_counter() - start)
    median = statistics.median(times)
    batch_size = batch["word_emb"].shape[0]
    return {
        "median_step_s": round(median, 4),
        "samples_per_s": round(batch_size / median, 1),
        "parameters": sum(p.numel() for p in model.parameters()),
    }


def matmul_gflops(seconds: float = 1.0) -> float:
    """This machine's speed right now on a (5120, 128) x (128, 128) matmul, the GNN's typical
    shape: read the samples/s against it when the machine is shared."""
    x, w = torch.randn(5120, 128), torch.randn(128, 128)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        x @ w
        count += 1
    return round(2 * 5120 * 128 * 128 * count / (time.perf_counter() - start) / 1e9, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--tokens", type=int, default=16)
    parser.add_argument("--objects", type=int, default=8)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    results = {}
    gflops_before = matmul_gflops()
    for name, overrides in SETTINGS.items():
        for vision in ("crop_cnn", "cached"):
            vision_encoder = "crop_cnn" if vision == "crop_cnn" else "clip"
            config = load_recipe(PAPER_RECIPE).model_config().replace(**overrides, vision_encoder=vision_encoder)
            if vision == "cached":
                config = config.replace(visual_dim=512)  # CLIP ViT-B/32's crop embedding
            batch = fabricate(config, args.batch_size, args.tokens, args.objects)
            results[f"{name}/{vision}"] = {**overrides, **measure(config, batch, args.steps, args.warmup)}
    print(
        json.dumps(
            {
                "benchmark": "model_forward_backward",
                "batch_size": args.batch_size,
                "threads": args.threads,
                "tokens": args.tokens,
                "objects": args.objects,
                "torch": torch.__version__,
                "machine": platform.machine(),
                "cpu_count": os.cpu_count(),
                "load_average": [round(x, 2) for x in os.getloadavg()],
                "matmul_gflops_before_after": [gflops_before, matmul_gflops()],
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
