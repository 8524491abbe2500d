"""What a report is made of: the groups it tabulates, the evaluations it shows (``EvalRef``), a
metric row (``Metric``), the files it writes (``ReportPaths``) and how selections are named."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

CATEGORIES = ("single", "comp", "comp*")
AMBIGUITY = ("unambiguous", "ambiguous")
COLLECTED_SOURCES = ("human", "collected", "simulated")
ABLATION_FLAGS = ("soft_parsing", "particles", "resampling")
LENGTH_BINS = ((1, 7), (8, 10), (11, 13), (14, 17), (18, 22), (23, 10_000))
CSV_COLUMNS = (
    "eval_id",
    "run_id",
    "label",
    "kind",
    "selection",
    "group_kind",
    "group_name",
    "n_examples",
    "success",
    "success_std",
    "success_ci_low",
    "success_ci_high",
    "top1",
    "top1_std",
    "top1_ci_low",
    "top1_ci_high",
    "placeable",
    "placeable_std",
    "placeable_ci_low",
    "placeable_ci_high",
    "repeats",
)
# The metrics' columns of evaluation_metrics beside success and success_std (NULL in rows stored
# before they existed; docs/training.md, "Metrics").
EXTRA_METRIC_COLUMNS = CSV_COLUMNS[CSV_COLUMNS.index("success_ci_low") : CSV_COLUMNS.index("repeats")]


class ReportError(ValueError):
    """A run that cannot be found, or nothing to report."""


@dataclass
class EvalRef:
    """One evaluation in the report, with what trained its checkpoint."""

    eval_id: str
    run_id: str
    checkpoint: str
    step: int
    selection: dict[str, Any]
    repeats: int
    n_examples: int
    success: float
    success_std: float
    seconds: float
    created_at: str
    kind: str = "train"
    parent_checkpoint: str | None = None
    parent_run: str | None = None
    model_flags: dict[str, bool] = field(default_factory=dict)
    label: str = ""
    inference: dict[str, Any] = field(default_factory=dict)  # evaluate --set overrides
    # approved collected instructions of its split per source ("human", "simulated"), for its title
    writers: dict[str, int] | None = None

    @property
    def selection_key(self) -> str:
        return selection_key(self.selection)

    @property
    def human_test(self) -> bool:
        return self.selection.get("source") in COLLECTED_SOURCES and self.selection.get("split") == "test"


@dataclass
class Metric:
    """One group of one evaluation: ``success`` (the paper's metric) with its spread over repeats,
    each metric's 95% bootstrap interval over tasks, ``top1`` and ``placeable`` (None for an
    evaluation stored before they existed)."""

    eval_id: str
    group_kind: str
    group_name: str
    n_examples: int
    success: float
    success_std: float
    per_repeat: list[float]
    success_ci_low: float | None = None
    success_ci_high: float | None = None
    top1: float | None = None
    top1_std: float | None = None
    top1_ci_low: float | None = None
    top1_ci_high: float | None = None
    placeable: float | None = None
    placeable_std: float | None = None
    placeable_ci_low: float | None = None
    placeable_ci_high: float | None = None


@dataclass
class ReportPaths:
    html: Path
    json: Path
    csv: Path
    data: dict[str, Any]


def selection_key(selection: dict[str, Any]) -> str:
    key = f"{selection.get('source', 'template')}/{selection.get('split') or 'all'}"
    return key + (f" (first {selection['limit']})" if selection.get("limit") else "")


def selection_title(selection: dict[str, Any], writers: dict[str, int] | None = None) -> str:
    """A readable name of a data selection. For collected instructions it says who wrote them,
    from ``writers`` (instructions per source of that split) where known: a test the simulated
    crowd wrote alone is never called a human test."""
    source, split = selection.get("source", "template"), selection.get("split") or "all"
    if source in COLLECTED_SOURCES and split in ("train", "val", "test"):
        noun, who = _who_wrote(source, writers)
        title = f"{noun} {split} ({who})"
    elif source == "template" and split in ("train", "val", "test"):
        title = f"structured {split} (templated instructions)"
    else:
        title = f"{source} instructions, split {split}"
    return title + (f", first {selection['limit']}" if selection.get("limit") else "")


def _who_wrote(source: str, writers: dict[str, int] | None) -> tuple[str, str]:
    """("human" or "simulated-crowd", who wrote a collected selection's instructions)."""
    people = (writers or {}).get("human", 0) if source in ("human", "collected") else 0
    crowd = (writers or {}).get("simulated", 0) if source in ("simulated", "collected") else 0
    if people and crowd:
        return "human", f"people: {people} instructions, the simulated crowd: {crowd}"
    if people:
        return "human", "people"
    if crowd:
        return "simulated-crowd", "the simulated crowd, no people"
    planned = {
        "human": "people",
        "collected": "collected: people and the simulated crowd",
        "simulated": "the simulated crowd only",
    }[source]
    return ("simulated-crowd" if source == "simulated" else "human"), planned


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    arr = np.asarray(values, dtype=float)
    return float(arr.mean()), float(arr.std(ddof=1)) if len(arr) > 1 else 0.0
