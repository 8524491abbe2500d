"""The human ceiling: people placing the object from the instruction (the verification round),
scored against the program like the model."""

from __future__ import annotations

from typing import Any

import numpy as np

from paragon_data import verification
from paragon_data.report.records import CATEGORIES

HUMAN_CEILING_SEED = 0  # seeds the bootstrap over tasks of the human row
UNFOLLOWED_SHOWN = 12  # instructions people could not follow, listed in the gallery


def _verifiers_label(sources: set[str]) -> str:
    """Who placed the objects: a row the simulated crowd filled is never called human."""
    if sources == {"human"}:
        return "people (verification round)"
    if sources == {"simulated"}:
        return "simulated verifiers (no people)"
    return "people and simulated verifiers"


def human_row(con: Any, selection: dict[str, Any]) -> dict[str, Any] | None:
    """The human ceiling of one data selection, in the cells of Table II: the share of
    verifications that placed the object where the program holds (``verifications.success``;
    "cannot follow" and "several fit" count as not followed), per category and ambiguity, each
    with a 95% bootstrap interval over tasks (``paragon.bootstrap_interval``, as the
    model's). Collected selections read people's instructions of that human split, template
    ones the verify gold units (the tasks' templated instructions) of that split. None when no
    verification falls in the selection."""
    from paragon import bootstrap_interval

    source = selection.get("source", "template")
    writers = {"human": ("human",), "simulated": ("simulated",), "collected": ("human", "simulated")}.get(source)
    rows = verification.human_success(con, selection.get("split"), writers)
    if not rows:
        return None
    tasks = np.array([r[0] for r in rows])
    success = np.array([r[4] for r in rows], float)
    base = np.array(["single" if r[1] == "single" else ("comp*" if r[2] else "comp") for r in rows])
    ambiguous = np.array([bool(r[3]) for r in rows])
    rng = np.random.default_rng(HUMAN_CEILING_SEED)
    groups = {"overall": np.ones(len(rows), bool)}
    for c in CATEGORIES:
        groups[c] = base == c
        groups[f"{c}/unambiguous"] = (base == c) & ~ambiguous
        groups[f"{c}/ambiguous"] = (base == c) & ambiguous
    cells: dict[str, dict[str, Any] | None] = {}
    for name, mask in groups.items():
        if not mask.any():
            cells[name] = None
            continue
        low, high = bootstrap_interval(success[mask], tasks[mask], rng)
        cells[name] = {"success": float(success[mask].mean()), "n": int(mask.sum()), "ci": (low, high),
                       "n_tasks": int(len(set(tasks[mask]))), "group": f"human:{name}"}  # fmt: skip
    return {"label": _verifiers_label({r[5] for r in rows}), "cells": cells}
