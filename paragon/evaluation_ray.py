"""``evaluate --backend ray``: the forward passes of an evaluation as Ray tasks.

The work unit is a shard of examples with every repeat: ``evaluation.predict_repeats`` on
consecutive examples starting at a multiple of the batch size (each batch encoded once for all
seeds, as locally), so every batch and the seeds it draws its particles from are those of the
local pass over all examples, and the shards put back in order are the local predictions. The
checkpoint goes to the object store once, each shard's examples (features attached) with its
task; scoring and storing stay on the driver, as locally.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from paragon.checkpoint import Checkpoint
from paragon.data import Example
from paragon.evaluation import Predictions, predict_repeats
from paragon_data.model_interface import RETRIES, ray_session

SHARD_BATCHES = 8  # batches per task at most: big enough to keep a worker busy, small enough to spread


def shard_batches(n: int, batch_size: int, workers: int) -> int:
    """Batches per shard: ``SHARD_BATCHES``, or fewer where that would leave some of the
    cluster's ``workers`` without a shard (every repeat of a shard is one task)."""
    return max(1, min(SHARD_BATCHES, math.ceil(math.ceil(n / batch_size) / max(workers, 1))))


def shard_starts(n: int, batch_size: int, batches: int = SHARD_BATCHES) -> list[int]:
    """First example of each shard: multiples of ``batch_size`` (so shards cut between batches)."""
    return list(range(0, n, batch_size * batches))


def merge(parts: Sequence[Predictions]) -> Predictions:
    """Shards of one repeat, in order, as the one ``Predictions`` of a pass over all examples."""
    attention = [a for p in parts for a in p.attention] if parts[0].attention is not None else None
    return Predictions(
        np.concatenate([p.particles for p in parts]), np.concatenate([p.weights for p in parts]), attention
    )


def predict_repeats_on_ray(
    checkpoint: Checkpoint,
    examples: Sequence[Example],
    seeds: Sequence[int],
    batch_size: int,
    device: str,
    address: str | None = None,
    on_batch: Callable[[int], None] | None = None,
) -> list[Predictions]:
    """One ``Predictions`` per seed, as ``predict_repeats`` gives locally (repeat 0 with the
    parser's attention); ``on_batch(n)`` as each shard comes back, n its examples x seeds. GPU
    devices ask Ray for a GPU per task."""
    with ray_session(address) as ray:
        gpus = 0 if device == "cpu" else 1
        workers = int(ray.cluster_resources().get("GPU" if gpus else "CPU", 1))
        starts = shard_starts(len(examples), batch_size, shard_batches(len(examples), batch_size, workers))
        stops = starts[1:] + [len(examples)]
        task = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=RETRIES)(predict_repeats)
        model = ray.put(checkpoint)
        refs = {
            task.remote(model, list(examples[a:b]), list(seeds), batch_size, device, attention=True, offset=a): k
            for k, (a, b) in enumerate(zip(starts, stops))
        }
        parts: dict[int, list[Predictions]] = {}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                k = refs[ready[0]]
                parts[k] = ray.get(ready[0])
                if on_batch:
                    on_batch((stops[k] - starts[k]) * len(seeds))
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
    return [merge([parts[k][r] for k in range(len(starts))]) for r in range(len(seeds))]
