"""``evaluate --backend ray``: the forward passes of an evaluation as Ray tasks.

The work unit is a shard of examples x one repeat: ``evaluation.predict_examples`` on
consecutive examples starting at a multiple of the batch size, so every batch and the seed it
draws its particles from are those of the local pass over all examples, and the shards put back
in order are the local predictions. The checkpoint and each shard's examples (features attached)
go to the object store once; scoring and storing stay on the driver, as locally.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from paragon.checkpoint import Checkpoint
from paragon.data import Example
from paragon.evaluation import Predictions, predict_examples
from paragon_data.model_interface import RETRIES, ray_session

SHARD_BATCHES = 8  # batches per task: big enough to keep a worker busy, small enough to spread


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
    """One ``Predictions`` per seed, as ``predict_examples`` gives locally (repeat 0 with the
    parser's attention); ``on_batch(n)`` as each shard of n examples comes back. GPU devices ask
    Ray for a GPU per task."""
    starts = shard_starts(len(examples), batch_size)
    stops = starts[1:] + [len(examples)]
    with ray_session(address) as ray:
        gpus = 0 if device == "cpu" else 1
        task = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=RETRIES)(predict_examples)
        model = ray.put(checkpoint)
        shards = [ray.put(list(examples[a:b])) for a, b in zip(starts, stops)]
        refs = {
            task.remote(model, shard, seed, batch_size, device, attention=r == 0, offset=start): (r, k)
            for r, seed in enumerate(seeds)
            for k, (shard, start) in enumerate(zip(shards, starts))
        }
        parts: dict[tuple[int, int], Predictions] = {}
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                parts[refs[ready[0]]] = ray.get(ready[0])
                if on_batch:
                    r, k = refs[ready[0]]
                    on_batch(stops[k] - starts[k])
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
    return [merge([parts[r, k] for k in range(len(starts))]) for r in range(len(seeds))]
