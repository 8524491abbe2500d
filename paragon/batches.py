"""The batches the model takes: ``collate`` pads examples into tensors, with the supervision
targets the losses read beside what inference may see (``OBSERVED_KEYS``).

```python
from paragon.batches import collate
batch = collate(examples, supervision=False)  # dict of tensors: what a robot observes
```

The keys, their shapes and meaning are specified in docs/model-interface.md. Targets come from
the task's program and the simulator's layout (``reference_targets``, ``factor_targets``,
``between_targets``); ``supervision=False`` leaves every such key out, so an inference batch
holds only what a robot could observe: the instruction's words and parse, the objects' crops and
boxes, the places estimated from those boxes, and the workspace bounds.
"""

from __future__ import annotations

import hashlib
from typing import Sequence

import numpy as np
import torch

from paragon.data import Example, normalise
from paragon.parsing import Parse, batch_parses
from paragon.phrases import phrase_targets
from paragon_data.model_interface import (
    RELATIONS,
    TEMPLATE_SOURCE,
    ObjectWords,
    Program,
    arity,
    between_margin,
    pair_margin,
)


def _grammar_words(ex: Example) -> tuple[Parse, tuple[ObjectWords, ...], str] | None:
    """What ``phrase_targets`` needs of a generator's sentence; None for any other text: the
    phrase term reads the grammar's wording, and a person's words are not it (docs/model.md,
    "Phrase supervision"), whichever recipe turns the term on."""
    if ex.source != TEMPLATE_SOURCE:
        return None
    return ex.parse, ex.task.objects, ex.program


def collate(
    examples: Sequence[Example], device: torch.device | str | None = None, supervision: bool = True
) -> dict[str, torch.Tensor]:
    """Pad ``examples`` into one batch, as ``docs/model-interface.md`` specifies.

    B examples, L = most tokens, O = most objects. Padded token and object slots are zero and
    masked out; dependency edges exist only between real tokens. Each example must carry a parse
    and word embeddings, and either crop features (``obj_feat``) or crop pixels (``crops``).
    ``supervision=False`` builds what inference may read, ``OBSERVED_KEYS`` alone: every key
    that carries the task's program, its true placement or its moved object is left out.
    """
    if not examples:
        raise ValueError("cannot collate an empty batch")
    b = len(examples)
    for ex in examples:
        if ex.parse is None or ex.word_emb is None:
            raise ValueError(f"example {ex.instruction_id} has no parse / word embeddings attached")
    lengths = [len(ex.parse) for ex in examples]
    counts = [len(ex.obj_pos) for ex in examples]
    length, objects = max(max(lengths), 1), max(counts)
    dw = examples[0].word_emb.shape[-1]

    word_emb = torch.zeros(b, length, dw)
    for i, ex in enumerate(examples):
        n = lengths[i]
        if ex.word_emb.shape[0] != n:
            raise ValueError(f"example {ex.instruction_id}: {ex.word_emb.shape[0]} word vectors for {n} tokens")
        word_emb[i, :n] = torch.as_tensor(ex.word_emb, dtype=torch.float32)
    graph = batch_parses([ex.parse for ex in examples], max_len=length)

    obj_mask = torch.zeros(b, objects, dtype=torch.bool)
    obj_pos = torch.zeros(b, objects, 2)
    obj_box = torch.zeros(b, objects, 4)
    obj_radius = torch.zeros(b, objects)
    for i, ex in enumerate(examples):
        o = counts[i]
        obj_mask[i, :o] = True
        obj_pos[i, :o] = torch.as_tensor(ex.obj_pos, dtype=torch.float32)
        obj_box[i, :o] = torch.as_tensor(ex.obj_box, dtype=torch.float32)
        obj_radius[i, :o] = torch.as_tensor(ex.obj_radius, dtype=torch.float32)

    batch: dict[str, torch.Tensor] = {
        "word_emb": word_emb,
        **graph,
        "obj_mask": obj_mask,
        "obj_pos": obj_pos,
        "obj_box": obj_box,
        "obj_radius": obj_radius,
        "bounds": torch.tensor([ex.bounds for ex in examples], dtype=torch.float32),
    }
    if supervision:
        batch["target_pos"] = torch.as_tensor(np.stack([ex.target_pos for ex in examples]), dtype=torch.float32)
        batch["subject_index"] = torch.tensor([ex.subject_index for ex in examples], dtype=torch.long)
        batch.update(reference_targets([ex.program for ex in examples], objects))
        R = batch["ref_candidates"].shape[1]
        batch.update(phrase_targets([_grammar_words(ex) for ex in examples], R, length))
        batch.update(factor_targets(examples, R))
        batch.update(between_targets(examples))
    if all(ex.obj_feat is not None for ex in examples):
        dv = examples[0].obj_feat.shape[-1]
        obj_feat = torch.zeros(b, objects, dv)
        for i, ex in enumerate(examples):
            obj_feat[i, : counts[i]] = torch.as_tensor(ex.obj_feat, dtype=torch.float32)
        batch["obj_feat"] = obj_feat
    elif all(ex.crops is not None for ex in examples):
        size = examples[0].crops.shape[-1]
        crops = torch.zeros(b, objects, 3, size, size, dtype=torch.uint8)
        for i, ex in enumerate(examples):
            crops[i, : counts[i]] = torch.as_tensor(ex.crops)
        batch["obj_crops"] = crops.float().div_(255.0)
    else:
        raise ValueError("every example needs crop features (obj_feat) or crop pixels (crops)")
    if device is not None:
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    return batch


# What an inference batch holds (``collate(..., supervision=False)``): the instruction's words and
# parse, the objects' crops and boxes, the places estimated from those boxes, the workspace bounds.
OBSERVED_KEYS = frozenset(
    {"word_emb", "token_mask", "pos_ids", "edge_index", "edge_type", "obj_feat", "obj_crops"}
    | {"obj_mask", "obj_pos", "obj_box", "obj_radius", "bounds"}
)


def reference_targets(programs: Sequence[str], n_objects: int) -> dict[str, torch.Tensor]:
    """The program's references as the supervision terms take them (R = the most references in
    the batch, at least 1; rows past an example's references are empty):

    - ``ref_candidates`` (B, R, O) bool: the objects each reference's expression matches
      (several when it is ambiguous);
    - ``ref_relation`` (B, R) long: the index in ``RELATIONS`` of the reference's clause.
    """
    refs = [program_references(Program.from_json(p)) for p in programs]
    R = max(1, *map(len, refs))
    candidates = torch.zeros(len(programs), R, n_objects, dtype=torch.bool)
    relation = torch.zeros(len(programs), R, dtype=torch.long)
    for b, example_refs in enumerate(refs):
        for r, (rel, objects) in enumerate(example_refs):
            candidates[b, r, list(objects)] = True
            relation[b, r] = RELATIONS.index(rel)
    return {"ref_candidates": candidates, "ref_relation": relation}


def program_references(program: Program) -> list[tuple[str, tuple[int, ...]]]:
    """The program's references in the order every batch key indexes them (R): clause by
    clause, each reference slot of a clause with its relation and its candidate objects."""
    return [(clause.relation, c) for clause in program.clauses for c in clause.candidates]


FACTOR_POINTS = 32  # points per reference at which the relation factor is supervised
FACTOR_RADIUS = 0.55  # m around the reference: past the relations' 0.4 m reach, so "too far" is seen too


def seeded_rng(key: str) -> np.random.Generator:
    """A generator seeded by ``key`` (an instruction id), so a batch's draws are the same every
    time it is built."""
    return np.random.default_rng(int.from_bytes(hashlib.sha1(key.encode()).digest()[:8], "little"))


def disc_points(rng: np.random.Generator, centre: np.ndarray, n: int) -> np.ndarray:
    """``n`` points (n, 2) drawn uniformly in a disc of ``FACTOR_RADIUS`` around ``centre``."""
    angle, radius = rng.uniform(0, 2 * np.pi, n), FACTOR_RADIUS * np.sqrt(rng.uniform(0, 1, n))
    return centre + np.stack([np.cos(angle), np.sin(angle)], axis=-1) * radius[:, None]


def factor_targets(examples: Sequence[Example], n_refs: int) -> dict[str, torch.Tensor]:
    """Where the relation factor learns each relation's shape (docs/model.md, "Relation factor"):
    for every one-object reference of the program, ``FACTOR_POINTS`` points drawn uniformly in a
    disc of ``FACTOR_RADIUS`` around one of its candidate objects, labelled by the relation module
    (``paragon_data.relations.pair_margin``, the definition success uses). The draws are seeded
    by the instruction id, so a batch is the same every time it is built. "between" (two
    objects) is left out: one slot's factor sees one object.

    - ``factor_offsets`` (B, R, P, 2): each point minus the chosen candidate, normalised units;
    - ``factor_labels`` (B, R, P): 1 where the relation holds;
    - ``factor_mask`` (B, R) bool: the references that carry points.
    """
    B, P = len(examples), FACTOR_POINTS
    offsets, labels = torch.zeros(B, n_refs, P, 2), torch.zeros(B, n_refs, P)
    mask = torch.zeros(B, n_refs, dtype=torch.bool)
    for b, ex in enumerate(examples):
        program, layout = Program.from_json(ex.program), ex.layout
        rng = seeded_rng(ex.instruction_id)
        target_radius = float(layout.radii[program.target])
        for r, (relation, candidates) in enumerate(program_references(program)):
            if arity(relation) != 1:
                continue
            c = int(rng.choice(sorted(candidates)))
            centre = layout.centres[c]
            points = disc_points(rng, centre, P)  # (P, 2)
            holds = pair_margin(relation, points, centre, float(layout.radii[c]), target_radius, layout.frame) > 0
            offsets[b, r] = torch.as_tensor(normalise(points, ex.bounds) - normalise(centre, ex.bounds))
            labels[b, r], mask[b, r] = torch.as_tensor(holds, dtype=torch.float32), True
    return {"factor_offsets": offsets, "factor_labels": labels, "factor_mask": mask}


def between_targets(examples: Sequence[Example]) -> dict[str, torch.Tensor]:
    """Where the between factor learns its shape (docs/model.md, "Between factor"): for the first
    "between" clause of each program, one candidate of each end (two different objects) and
    ``FACTOR_POINTS`` points, half uniform in a disc of ``FACTOR_RADIUS`` around the midpoint and
    half in the segment's neighbourhood (along -0.2..1.2 of it, across +-0.5 of its length),
    where the relation holds, labelled by ``paragon_data.relations.between_margin`` (the
    definition success uses). Seeded by the instruction id, apart from ``factor_targets``' draws.

    - ``between_points`` (B, P, 2) and ``between_ends`` (B, 2, 2): normalised units;
    - ``between_labels`` (B, P): 1 where the point lies between the ends;
    - ``between_mask`` (B,) bool: the examples that carry points.
    """
    B, P = len(examples), FACTOR_POINTS
    points_out, ends_out = torch.zeros(B, P, 2), torch.zeros(B, 2, 2)
    labels, mask = torch.zeros(B, P), torch.zeros(B, dtype=torch.bool)
    for b, ex in enumerate(examples):
        program, layout = Program.from_json(ex.program), ex.layout
        clause = next((c for c in program.clauses if c.relation == "between"), None)
        pairs = [] if clause is None else [(i, j) for i in clause.candidates[0] for j in clause.candidates[1] if i != j]
        if not pairs:
            continue
        rng = seeded_rng(f"between/{ex.instruction_id}")
        i, j = pairs[int(rng.integers(len(pairs)))]
        a, e = layout.centres[i], layout.centres[j]
        near, disc = P // 2, P - P // 2
        axis = e - a
        normal = np.array([-axis[1], axis[0]])
        along, across = rng.uniform(-0.2, 1.2, near), rng.uniform(-0.5, 0.5, near)
        segment = a + along[:, None] * axis + across[:, None] * normal
        points = np.concatenate([segment, disc_points(rng, (a + e) / 2, disc)])  # (P, 2) table metres
        labels[b] = torch.as_tensor(between_margin(points, a, e) > 0, dtype=torch.float32)
        points_out[b] = torch.as_tensor(normalise(points, ex.bounds))
        ends_out[b] = torch.as_tensor(normalise(np.stack([a, e]), ex.bounds))
        mask[b] = True
    return {"between_points": points_out, "between_ends": ends_out, "between_labels": labels, "between_mask": mask}
