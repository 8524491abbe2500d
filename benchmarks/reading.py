"""Benchmark: how a trained model reads instructions, per category: grounding and relation binding.

    python benchmarks/reading.py --workspace WS --ckpt RUN [--ckpt RUN2 ...] [--split test]
                                 [--limit 1500] [--seed 0] [--set model.KEY=VALUE ...] [--out reading.json]

For a sample of structured examples (``--limit``, drawn with ``--seed`` from the split) it runs
the model once in eval mode and reports, per category (single / comp / comp*):

- ``subject``: the moved object has the subject's highest belief;
- ``reference``: each reference of the program has some slot whose highest belief is one of the
  objects its expression matches (the slot that puts most belief on them "holds" it);
- ``relation``: the slot holding a reference names that reference's relation with the relation
  head (needs ``relation_supervision``): whether the relation phrase the GNN reads in that slot
  is the right one, the binding of relation words to object words;
- ``relation_class``: the same with the head's "none" class left out (which relation the slot
  reads, whether or not its gate is open);
- ``holder_gate``: the mean gate ``1 - p(none)`` of the slots holding a reference (as the GNN
  used it: after ``eval_close_duplicates``, when on), and ``spare_gate_open``: the share of the
  other slots whose gate is above 0.5 (both with ``relation_supervision``): a closed gate
  silences a reference, an open spare slot adds a relation the instruction does not have
  (docs/model.md, "Slot gating");
- ``object_words`` and ``relation_words``: the share of the holding slot's object attention on
  the reference's own words, and of its relation attention on that reference's relation words
  (``paragon.phrases``; mean over the references whose words were found): whether the slot
  reads the right words at all;
- ``misgrounded``: for the references no slot grounds, where the holding slot's belief went
  instead, as shares of them: ``moved_object`` (the object being moved, never a reference),
  ``other_reference`` (an object another reference of the program matches), ``same_kind``
  (another object of the reference's kind), ``other``;
- ``success`` with the model's inference settings, and ``success_grounded``: over the examples
  whose subject and references are all grounded.

``--set`` overrides the checkpoints' inference settings, as ``paragon-data evaluate --set`` does
(e.g. ``model.eval_exclude_subject=false``). Success lost with everything grounded is the
placement's or the binding's; comparing ``relation`` across categories shows whether
compositions lose their relations. Prints one JSON object (also written to ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from paragon.batches import collate  # noqa: E402
from paragon.cache import Encoders, attach_features  # noqa: E402
from paragon.checkpoint import Checkpoint, load_checkpoint, resolve_checkpoint  # noqa: E402
from paragon.data import DataSelection, Example, load_selection  # noqa: E402
from paragon.evaluation import category_of, predict_examples, score  # noqa: E402
from paragon.recipe import inference_overrides  # noqa: E402
from paragon_data.workspace import open_workspace  # noqa: E402


@torch.no_grad()
def reading_facts(checkpoint: Checkpoint, examples: list[Example], batch_size: int = 64) -> list[dict]:
    """Per example: the category, whether the subject and each reference are grounded, whether
    each held reference's slot names its relation (None without a relation head), and the share
    of that slot's attentions on the reference's words and relation words (None where not found)."""
    model = checkpoint.model.eval()
    facts = []
    for start in range(0, len(examples), batch_size):
        chunk = examples[start : start + batch_size]
        batch = collate(chunk)
        out = model(batch, generator=torch.Generator().manual_seed(start))
        subject = out.subject_belief.argmax(-1) == batch["subject_index"]  # (B,)
        top = out.object_belief.argmax(-1)  # (B, N): each slot's most believed object
        named = None if out.relation_logits is None else out.relation_logits.argmax(-1)  # (B, N)
        named_class = None if out.relation_logits is None else out.relation_logits[..., :-1].argmax(-1)  # (B, N)
        gate = out.slot_gate  # (B, N) or None
        for i, ex in enumerate(chunk):
            candidates = batch["ref_candidates"][i]  # (R, O)
            refs = [r for r in range(candidates.shape[0]) if candidates[r].any()]
            holder = [int(out.object_belief[i][:, candidates[r]].sum(-1).argmax()) for r in refs]  # slot per ref
            words, relation_words = batch["ref_words"][i], batch["rel_words"][i]  # (R, L)
            grounded = [bool(candidates[r, top[i]].any()) for r in refs]  # some slot's top object is r's
            facts.append(
                {
                    "category": category_of(ex),
                    "subject": bool(subject[i]),
                    "references": grounded,
                    "relations": None
                    if named is None
                    else [bool(named[i, n] == batch["ref_relation"][i, r]) for r, n in zip(refs, holder)],
                    "relation_classes": None
                    if named is None
                    else [bool(named_class[i, n] == batch["ref_relation"][i, r]) for r, n in zip(refs, holder)],
                    "holder_gates": None if gate is None else [float(gate[i, n]) for n in holder],
                    "spare_gates": None
                    if gate is None
                    else [float(gate[i, n]) for n in range(gate.shape[1]) if n not in holder],
                    "misgrounded": [
                        misgrounding(ex, candidates, refs, r, int(top[i, n]))
                        for r, n, ok in zip(refs, holder, grounded)
                        if not ok
                    ],
                    "object_words": [share(out.object_attn[i, n], words[r]) for r, n in zip(refs, holder)],
                    "relation_words": [share(out.relation_attn[i, n], relation_words[r]) for r, n in zip(refs, holder)],
                }
            )
    return facts


def misgrounding(ex: Example, candidates: torch.Tensor, refs: list[int], r: int, picked: int) -> str:
    """Where reference ``r``'s holding slot put its belief instead (``picked``): the moved object,
    another reference's object, an object of the same kind, or another object. ``candidates`` (R, O)."""
    if picked == ex.subject_index:
        return "moved_object"
    if any(bool(candidates[other, picked]) for other in refs if other != r):
        return "other_reference"
    kinds = {ex.task.objects[m].kind for m in range(candidates.shape[1]) if candidates[r, m]}
    return "same_kind" if ex.task.objects[picked].kind in kinds else "other"


def share(attn: torch.Tensor, words: torch.Tensor) -> float | None:
    """The attention (L,) on the words (L,) bool; None when there are none."""
    return float(attn[words].sum()) if words.any() else None


def mean_of(values: list[float | None]) -> float | None:
    found = [v for v in values if v is not None]
    return float(np.mean(found)) if found else None


def misgrounded_shares(kinds: list[str]) -> dict[str, float | int]:
    """How many references were not grounded, and the share (%) of each place their belief went."""
    places = ("moved_object", "other_reference", "same_kind", "other")
    return {"n": len(kinds), **{p: round(100 * kinds.count(p) / len(kinds), 1) if kinds else 0.0 for p in places}}


def summary(facts: list[dict], success: np.ndarray) -> dict[str, dict]:
    """Percentages per category (and over all examples)."""
    groups: dict[str, list[int]] = defaultdict(list)
    for i, f in enumerate(facts):
        groups[f["category"]].append(i)
        groups["all"].append(i)
    out = {}
    for name, idx in sorted(groups.items()):
        chosen = [facts[i] for i in idx]
        grounded = [i for i in idx if facts[i]["subject"] and all(facts[i]["references"])]
        row = {
            "examples": len(idx),
            "subject": np.mean([f["subject"] for f in chosen]),
            "reference": np.mean([r for f in chosen for r in f["references"]]),
            "relation": None
            if chosen[0]["relations"] is None
            else np.mean([r for f in chosen for r in f["relations"]]),
            "relation_class": None
            if chosen[0]["relations"] is None
            else np.mean([r for f in chosen for r in f["relation_classes"]]),
            "holder_gate": None
            if chosen[0]["holder_gates"] is None
            else mean_of([g for f in chosen for g in f["holder_gates"]]),
            "spare_gate_open": None
            if chosen[0]["spare_gates"] is None
            else mean_of([float(g > 0.5) for f in chosen for g in f["spare_gates"]]),
            "misgrounded": misgrounded_shares([m for f in chosen for m in f["misgrounded"]]),
            "object_words": mean_of([v for f in chosen for v in f["object_words"]]),
            "relation_words": mean_of([v for f in chosen for v in f["relation_words"]]),
            "success": success[idx].mean(),
            "grounded": len(grounded) / len(idx),
            "success_grounded": success[grounded].mean() if grounded else None,
        }
        out[name] = {
            k: v if k in ("examples", "misgrounded") or v is None else round(100 * float(v), 1) for k, v in row.items()
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, required=True)
    parser.add_argument("--ckpt", action="append", required=True, help="a checkpoint, run folder or run id")
    parser.add_argument("--split", default="test")
    parser.add_argument("--limit", type=int, default=1500, help="examples drawn from the split (0 = all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], help="an inference setting, model.KEY=VALUE")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    inference = inference_overrides(args.set)
    ws = open_workspace(args.workspace)
    examples = load_selection(ws, DataSelection(split=args.split, source="template"))
    if args.limit and args.limit < len(examples):
        picked = np.random.default_rng(args.seed).permutation(len(examples))[: args.limit]
        examples = [examples[i] for i in sorted(picked)]
    result = {"split": args.split, "examples": len(examples), "seed": args.seed, "inference": inference, "runs": {}}
    for spec in args.ckpt:
        checkpoint = load_checkpoint(resolve_checkpoint(ws, spec), inference=inference)
        attach_features(examples, ws, Encoders(checkpoint.config), f"template-{args.split}")
        success = score(examples, predict_examples(checkpoint, examples, args.seed))
        result["runs"][spec] = summary(reading_facts(checkpoint, examples), success)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
