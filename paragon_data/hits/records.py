"""What a HIT batch is made of: its folder's file names, the six categories, the gold relations,
the worked example every HIT shows, a candidate task, the batch's summary and its errors."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

MANIFEST_FORMAT = "paragon-hit-batch/1"
MANIFEST_NAME = "batch.json"
LAYOUT_NAME = "layout.html"
INPUT_NAME = "input.csv"
PREVIEW_NAME = "preview.html"
IMAGES_DIR = "images"

# Category tags as the generator counts them; balance is over these six.
CATEGORIES: tuple[str, ...] = (
    "single",
    "single/ambiguous",
    "comp",
    "comp/ambiguous",
    "comp*",
    "comp*/ambiguous",
)
GOLD_RELATIONS: tuple[str, ...] = ("left", "right", "front", "behind", "near")

# The worked example of every HIT: a made-up pair drawn in SVG by hits/pairs.html.j2 (never a
# task of the batch). Stored in batch.json so that QC can spot answers copied from it.
EXAMPLE: dict[str, Any] = {
    "text": "Pick up the red mug and put it to the left of the blue bowl, in front of the green block.",
    "bad": [
        {"text": "Move the mug.", "why": "it does not say where the mug should go."},
        {"text": "The mug is now left of the bowl.", "why": "it describes the table instead of asking the robot."},
        {
            "text": "Put the thing in the yellow box over there.",
            "why": "the robot cannot see the yellow box, and “over there” is no place.",
        },
    ],
}
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


class HitsError(ValueError):
    """A batch cannot be made as asked (reported to the user with exit code 2)."""


@dataclass(frozen=True)
class Candidate:
    """One task that may go into a batch, with what the batch needs to show it."""

    task_id: str
    scene_id: str
    category: str  # one of CATEGORIES
    n_relations: int
    relation_1: str
    ambiguous: bool
    program_margin: float
    program: str  # JSON
    before_path: str  # workspace-relative
    after_path: str
    before_box: tuple[int, int, int, int] | None  # the target's box (x0, y0, x1, y1), None if hidden
    after_box: tuple[int, int, int, int] | None
    before_uv: tuple[float, float]
    after_uv: tuple[float, float]

    @property
    def gold_eligible(self) -> bool:
        return self.n_relations == 1 and not self.ambiguous and self.relation_1 in GOLD_RELATIONS


@dataclass
class BatchSummary:
    """What ``build_batch`` made."""

    batch_id: str
    folder: Path
    n_hits: int
    n_pairs: int
    n_gold: int
    gold_requested: int
    categories: dict[str, int]
    cost: dict[str, Any]
    warnings: list[str] = field(default_factory=list)


def category_tag(category: str, comp_star: bool, ambiguous: bool) -> str:
    """The category tag of a task row: "single", "comp", "comp*", each maybe with "/ambiguous"."""
    base = "comp*" if comp_star else category
    return base + ("/ambiguous" if ambiguous else "")


def safe_name(text: str) -> str:
    """A file name safe in URLs: letters, digits, '.', '_' and '-' only."""
    name = _SAFE_NAME.sub("-", text).strip("-.")
    if not name:
        raise HitsError(f"cannot make a file name from {text!r}")
    return name
