"""Placement programs: which object moves and which relations its new place must satisfy.

A program is a target object and one (single) or 2-3 (compositional) clauses, each a relation
to reference objects. It is stored as JSON on the task row and evaluated with ``relations``.
The one definition of each metric of a weighted set of particles (``scores``):

* ``success`` (the paper's metric): the total weight of the particles at which every clause
  holds, each within 0.4 m of its references (``holds``);
* ``top1``: 1 when the heaviest particle is such a placement, else 0;
* ``placeable``: the weight of the particles that also obey the placement rules, on the table
  and clear of every other object (``placeable``: the rule the generator samples with).

Comp* tasks use a composition *signature* (the sorted multiset of relation types) from
``COMP_STAR_SIGNATURES``: a fixed, documented list that the generator never puts in a training
split, not even inside a longer program (``behind+left`` inside ``behind+left+near``:
``contains_comp_star``), so a test on them measures generalisation to unseen compositions of
seen relations.
"""

from __future__ import annotations

import functools
import json
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from paragon_data.relations import Layout, arity, check_relation, placement_margin, relation_margin

# Held out of every training split. Each relation type in them appears in training on its own
# and in other compositions; only these combinations are new at test time.
COMP_STAR_SIGNATURES: frozenset[str] = frozenset(
    {
        "behind+left",
        "front-right+near",
        "between+front",
        "behind-left+right",
        "behind+front-left+near",
        "left+near+right",
    }
)


def signature_of(relations: list[str] | tuple[str, ...]) -> str:
    """The composition signature: relation types sorted and joined by '+'."""
    return "+".join(sorted(relations))


def contains_comp_star(relations: list[str] | tuple[str, ...]) -> bool:
    """Whether the relations hold a held-out signature as a sub-multiset (the signature itself
    or a longer program around it)."""
    return _holds_comp_star(tuple(sorted(relations)))


@functools.lru_cache(maxsize=None)
def _holds_comp_star(relations: tuple[str, ...]) -> bool:
    """``contains_comp_star`` of sorted relations, once per multiset (sampling asks thousands of times)."""
    counts = Counter(relations)
    return any(not Counter(s.split("+")) - counts for s in COMP_STAR_SIGNATURES)


@dataclass(frozen=True)
class Clause:
    """One relation of a program.

    Attributes:
        relation: a name from ``relations.RELATIONS``.
        refs: the reference objects the generator chose (two for "between"), by object index.
        candidates: per reference slot, every object its expression matches (more than one when
            the reference is ambiguous); each slot contains the chosen ref.
    """

    relation: str
    refs: tuple[int, ...]
    candidates: tuple[tuple[int, ...], ...]

    def __post_init__(self) -> None:
        check_relation(self.relation)
        if len(self.refs) != arity(self.relation) or len(self.candidates) != len(self.refs):
            raise ValueError(f"clause {self.relation!r} needs {arity(self.relation)} reference(s): {self}")
        for ref, slot in zip(self.refs, self.candidates):
            if ref not in slot:
                raise ValueError(f"clause {self.relation!r}: reference {ref} missing from its candidates {slot}")

    @property
    def ambiguous(self) -> bool:
        return any(len(slot) > 1 for slot in self.candidates)


@dataclass(frozen=True)
class Program:
    """A target object and the clauses its placement must satisfy."""

    target: int
    clauses: tuple[Clause, ...]

    def __post_init__(self) -> None:
        if not 1 <= len(self.clauses) <= 3:
            raise ValueError(f"a program has 1 to 3 clauses, got {len(self.clauses)}")
        for clause in self.clauses:
            if any(self.target in slot for slot in clause.candidates):
                raise ValueError(f"the target {self.target} cannot be its own reference: {clause}")

    @property
    def relations(self) -> tuple[str, ...]:
        return tuple(c.relation for c in self.clauses)

    @property
    def signature(self) -> str:
        return signature_of(self.relations)

    @property
    def category(self) -> str:
        """'single' for one relation, 'comp' for a composition of 2-3."""
        return "single" if len(self.clauses) == 1 else "comp"

    @property
    def comp_star(self) -> bool:
        """Whether the program holds a held-out signature (``contains_comp_star``)."""
        return contains_comp_star(self.relations)

    @property
    def ambiguous(self) -> bool:
        return any(c.ambiguous for c in self.clauses)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def to_dict(self) -> dict[str, Any]:
        return {
            "target": self.target,
            "clauses": [
                {"relation": c.relation, "refs": list(c.refs), "candidates": [list(s) for s in c.candidates]}
                for c in self.clauses
            ],
        }

    @classmethod
    def from_json(cls, text: str) -> "Program":
        data = json.loads(text)
        return cls(
            target=int(data["target"]),
            clauses=tuple(
                Clause(
                    relation=c["relation"],
                    refs=tuple(int(r) for r in c["refs"]),
                    candidates=tuple(tuple(int(i) for i in s) for s in c["candidates"]),
                )
                for c in data["clauses"]
            ),
        )


def clause_margins(program: Program, points: np.ndarray, layout: Layout) -> np.ndarray:
    """Margin ``(C, P)`` of each clause for points ``(P, 2)``."""
    radius = float(layout.radii[program.target])
    return np.stack([relation_margin(c.relation, points, c.candidates, layout, radius) for c in program.clauses])


def program_margin(program: Program, points: np.ndarray, layout: Layout) -> np.ndarray:
    """Margin ``(P,)``: the smallest of the placement rules and every clause; > 0 means success."""
    points = np.asarray(points, float).reshape(-1, 2)
    rules = placement_margin(points, layout, program.target, float(layout.radii[program.target]))
    return np.minimum(rules, clause_margins(program, points, layout).min(axis=0))


def holds(program: Program, points: np.ndarray, layout: Layout) -> np.ndarray:
    """Boolean ``(P,)``: where every clause holds (each within 0.4 m of its references)."""
    points = np.asarray(points, float).reshape(-1, 2)
    return clause_margins(program, points, layout).min(axis=0) > 0.0


def placeable(program: Program, points: np.ndarray, layout: Layout) -> np.ndarray:
    """Boolean ``(P,)``: where every clause holds and the placement rules are obeyed."""
    return program_margin(program, points, layout) > 0.0


METRICS: tuple[str, ...] = ("success", "top1", "placeable")


@dataclass(frozen=True)
class Scores:
    """The metrics of one prediction (module doc), each in [0, 1]."""

    success: float
    top1: float
    placeable: float


def scores(program: Program, points: np.ndarray, weights: np.ndarray, layout: Layout) -> Scores:
    """The metrics of weighted particles ``(K, 2)``, ``(K,)``, under the weights as given
    (normalised here); the heaviest particle is the first of the largest weight."""
    points, weights = np.asarray(points, float).reshape(1, -1, 2), np.asarray(weights, float).reshape(1, -1)
    return Scores(*map(float, repeat_scores(program, points, weights, layout)[0]))


def repeat_scores(program: Program, points: np.ndarray, weights: np.ndarray, layout: Layout) -> np.ndarray:
    """``scores`` of R weighted particle sets of one program and scene at once: points
    ``(R, K, 2)``, weights ``(R, K)`` -> ``(R, len(METRICS))``, each row the ``Scores`` of one
    set (the margins of all R x K points in one call; each set's sums as for it alone)."""
    weights = np.asarray(weights, float)
    totals = weights.sum(axis=1)  # (R,)
    if np.any(totals <= 0):
        raise ValueError("particle weights must have a positive sum")
    points = np.asarray(points, float).reshape(-1, 2)
    clauses = clause_margins(program, points, layout).min(axis=0)  # (R*K,)
    rules = placement_margin(points, layout, program.target, float(layout.radii[program.target]))
    ok = (clauses > 0.0).reshape(weights.shape)
    placed = (np.minimum(rules, clauses) > 0.0).reshape(weights.shape)
    out = np.empty((len(weights), len(METRICS)))
    for r, (w, total) in enumerate(zip(weights, totals)):
        out[r] = w[ok[r]].sum() / total, float(ok[r, int(w.argmax())]), w[placed[r]].sum() / total
    return out


def success(program: Program, points: np.ndarray, weights: np.ndarray, layout: Layout) -> float:
    """The paper's success of weighted particles ``(K, 2)``, ``(K,)`` (``scores``)."""
    return scores(program, points, weights, layout).success
