"""Benchmark: the particle GNN alone, given perfect beliefs and relation names (an upper bound).

    python benchmarks/gnn_oracle.py --workspace WS [--minutes 4] [--recipe pretrain] [--set num_particles=32 ...]

Trains ``ParticleGNN`` on a generated workspace's structured training tasks with the language and
vision parts replaced by the truth: each reference of the program gets its own context node with
a one-hot belief on its candidates and a learnt embedding of its relation's name; unused nodes
are gated off. It then scores the held-out structured test (the first ``--test-limit`` tasks,
600) with the one success definition, overall and per cell (single / comp / comp*, unambiguous
and ambiguous), and counts why particles fail: a relation, or the placement rules (off the
table, on a reference, on another object). The full model cannot do better than this, so it separates
"the parser and grounding are wrong" from "the GNN cannot place" in minutes (docs/model.md,
"Where the placement fails"). The GNN's settings are the recipe's (``--recipe``, the CPU
``pretrain`` by default: K 16, T 4, D 64, anchored decoder, free-space factor, 100 particles and
free-space sampling at evaluation); ``--set`` overrides ``ParagonConfig`` fields (values as
JSON). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from paragon.batches import between_targets, factor_targets, reference_targets  # noqa: E402
from paragon.configuration_paragon import ParagonConfig  # noqa: E402
from paragon.data import DataSelection, Example, denormalise, load_selection  # noqa: E402
from paragon.evaluation import summarise  # noqa: E402
from paragon.factors import BETWEEN  # noqa: E402
from paragon.gnn import ParticleGNN  # noqa: E402
from paragon.losses import between_bce, factor_bce, mixture_nll  # noqa: E402
from paragon.recipe import load_recipe  # noqa: E402
from paragon_data.programs import Program, clause_margins, success  # noqa: E402
from paragon_data.relations import RELATIONS, clearance_margins, table_margin  # noqa: E402
from paragon_data.workspace import open_workspace  # noqa: E402

SLOTS = 4
EMBED = 64  # the relation names' embedding width (stands in for word_dim)
# The recipe's [model] fields that shape the GNN (the rest is language and vision).
GNN_FIELDS = (
    "num_particles", "eval_particles", "gnn_iters", "particle_dim", "particle_init_std", "anchored_decoder",
    "free_space", "free_space_temperature", "free_space_eval_temperature",
    "free_space_sampling", "alpha_train", "alpha_eval", "sigma", "relation_factor", "relation_factor_weight",
    "particles", "resampling", "between_factor",
)  # fmt: skip


def oracle_batch(examples: list[Example]) -> dict[str, torch.Tensor]:
    """The GNN's inputs from the truth: one node per reference (at most SLOTS), one-hot beliefs."""
    n_obj = max(len(e.obj_pos) for e in examples)
    refs = reference_targets([e.program for e in examples], n_obj)
    B = len(examples)
    belief = torch.zeros(B, SLOTS, n_obj)
    relation = torch.full((B, SLOTS), len(RELATIONS), dtype=torch.long)  # the last id: no relation
    gate, subject = torch.zeros(B, SLOTS), torch.zeros(B, n_obj)
    mask = torch.zeros(B, n_obj, dtype=torch.bool)
    pos, box, radius = torch.zeros(B, n_obj, 2), torch.zeros(B, n_obj, 4), torch.zeros(B, n_obj)
    for i, e in enumerate(examples):
        o = len(e.obj_pos)
        mask[i, :o], subject[i, e.subject_index] = True, 1.0
        pos[i, :o], box[i, :o] = torch.as_tensor(e.obj_pos), torch.as_tensor(e.obj_box)
        radius[i, :o] = torch.as_tensor(e.obj_radius)
        belief[i, :, :o] = 1.0 / o
        for r in range(min(refs["ref_candidates"].shape[1], SLOTS)):
            candidates = refs["ref_candidates"][i, r]
            if candidates.any():
                belief[i, r] = candidates.float() / candidates.sum()
                relation[i, r], gate[i, r] = refs["ref_relation"][i, r], 1.0
    target = torch.as_tensor(np.stack([e.target_pos for e in examples]))
    bounds = torch.tensor([e.bounds for e in examples], dtype=torch.float32)
    return {"belief": belief, "relation": relation, "gate": gate, "subject": subject, "mask": mask,
            "pos": pos, "box": box, "radius": radius, "bounds": bounds, "target": target,
            "ref_candidates": refs["ref_candidates"]}  # fmt: skip


def run_gnn(gnn: ParticleGNN, names: torch.nn.Embedding, b: dict, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
    return gnn(
        names(b["relation"]), b["belief"], b["pos"], b["box"], b["mask"], alpha,
        slot_weight=b["gate"], subject_belief=b["subject"], obj_radius=b["radius"], bounds=b["bounds"],
        between_share=(b["relation"] == BETWEEN).float() if gnn.between is not None else None,
    )  # fmt: skip


def oracle_factor_loss(gnn: ParticleGNN, names: torch.nn.Embedding, b: dict, examples: list[Example]) -> torch.Tensor:
    """The relation factor's term with the oracle's slots (reference r sits in node r), and the
    between factor's when there is one."""
    n_refs = b["ref_candidates"].shape[1]  # every reference of the batch, as collate counts them
    t = {k: v[:, :SLOTS] for k, v in factor_targets(examples, n_refs).items()}  # (B, R <= SLOTS, ...)
    B, R, P, _ = t["factor_offsets"].shape
    offsets = t["factor_offsets"].reshape(B, 1, R * P, 2).expand(-1, SLOTS, -1, -1)
    logits = gnn.relation.logits(offsets, names(b["relation"])).reshape(B, SLOTS, R, P)  # (B, N, R, P)
    assign = torch.arange(R).expand(B, R).masked_fill(~b["gate"][:, :R].bool(), -1)  # (B, R)
    loss = factor_bce(logits, t["factor_labels"], t["factor_mask"], assign)
    if gnn.between is not None:
        between = between_targets(examples)
        between_logits = gnn.between.target_logits(between["between_points"], between["between_ends"])  # (B, P)
        loss = loss + between_bce(between_logits, between["between_labels"], between["between_mask"])
    return loss


def failure_shares(example: Example, points: np.ndarray) -> dict[str, float]:
    """The share of particles that break a relation, leave the table, or land on (not clear of)
    a reference or another object, by the rules of ``paragon_data.relations``."""
    program, layout = Program.from_json(example.program), example.layout
    radius = float(layout.radii[program.target])
    clearance, others = clearance_margins(points, layout, program.target, radius)
    refs = {i for clause in program.clauses for slot in clause.candidates for i in slot}
    is_ref = np.isin(others, list(refs))
    return {
        "relation": float((clause_margins(program, points, layout).min(axis=0) <= 0).mean()),
        "off_table": float((table_margin(points, layout.bounds, radius) <= 0).mean()),
        "on_reference": float((clearance[:, is_ref] <= 0).any(axis=1).mean()),
        "on_other_object": float((clearance[:, ~is_ref] <= 0).any(axis=1).mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, required=True)
    parser.add_argument("--minutes", type=float, default=4.0)
    parser.add_argument("--recipe", default="pretrain", help="the recipe whose GNN settings are the start")
    parser.add_argument("--set", action="append", default=[], help="a ParagonConfig field, NAME=JSON")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--test-limit", type=int, default=600, help="structured test tasks scored (the first by id)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    overrides = {k: v for k, v in load_recipe(args.recipe).model.items() if k in GNN_FIELDS}
    overrides.update({k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)})
    # relation_supervision: the oracle's gates stand in for the relation head's (between_factor needs it)
    config = ParagonConfig(word_dim=EMBED, num_slots=SLOTS, relation_supervision=True, **overrides)
    ws = open_workspace(args.workspace)
    train = load_selection(ws, DataSelection(split="train", limit=20000))
    test = load_selection(ws, DataSelection(split="test", limit=args.test_limit))
    gnn, names = ParticleGNN(config), torch.nn.Embedding(len(RELATIONS) + 1, EMBED)
    optimiser = torch.optim.Adam([*gnn.parameters(), *names.parameters()], lr=1e-3)
    rng, steps, started = np.random.default_rng(args.seed), 0, time.perf_counter()
    while time.perf_counter() - started < args.minutes * 60:
        chosen = [train[i] for i in rng.choice(len(train), 32, replace=False)]
        b = oracle_batch(chosen)
        particles, log_w = run_gnn(gnn, names, b, config.alpha_train)
        loss = mixture_nll(particles, log_w, b["target"], config.sigma).mean()
        if config.relation_factor_weight:
            loss = loss + config.relation_factor_weight * oracle_factor_loss(gnn, names, b, chosen)
        optimiser.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(gnn.parameters(), 1.0)
        optimiser.step()
        steps += 1
    gnn.eval()
    scores, failures = [], []
    with torch.no_grad():
        for start in range(0, len(test), 64):
            chunk = test[start : start + 64]
            particles, log_w = run_gnn(gnn, names, oracle_batch(chunk), config.alpha_eval)
            for e, p, w in zip(chunk, particles.double().numpy(), log_w.double().exp().numpy()):
                points = denormalise(p, e.bounds)
                scores.append(success(Program.from_json(e.program), points, w, e.layout))
                failures.append(failure_shares(e, points))
    result = {
        "config": overrides,
        "minutes": args.minutes,
        "steps": steps,
        "train_examples": len(train),
        "test_examples": len(test),
        "success_pct": round(100 * float(np.mean(scores)), 1),
        "success_by_cell_pct": {
            m.group_name: round(100 * m.success, 1) for m in summarise(test, np.array(scores)) if m.group_kind == "cell"
        },
        "particles_failing_pct": {k: round(100 * float(np.mean([f[k] for f in failures])), 1) for k in failures[0]},
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
