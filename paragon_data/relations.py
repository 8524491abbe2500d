"""Spatial relations: the one definition of "left of the mug", used everywhere.

The generator samples placements with these predicates, the evaluator scores predictions with
them, and QC and reports name relations with this vocabulary. Everything is in table metres:
points are world ``(x, y)`` on the table top (origin at the table centre) and directions are read
in the viewer's frame, derived from the stored camera:

* ``right``: the image's rightward direction projected onto the table ("left" is its opposite);
* ``away``: the camera's viewing direction projected onto the table, made exactly perpendicular
  to ``right`` (they differ only for a rolled camera), so margins stay in metres ("behind" =
  farther from the camera, "front" = nearer).

Every predicate returns a signed margin in metres: positive when the relation holds, and the
distance the point could move before it stops holding. A relation to a reference also requires
the point to lie within ``MAX_REFERENCE_DISTANCE`` (0.4 m, the paper's threshold) of it.

Referential ambiguity: a reference expression may match several identical objects (its
*candidates*). The relation holds if it holds for any of them, so the margin is the maximum over
candidates, and the correct placement is multimodal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

RELATIONS: tuple[str, ...] = (
    "left",
    "right",
    "front",
    "behind",
    "front-left",
    "front-right",
    "behind-left",
    "behind-right",
    "near",
    "between",
)

# Unit direction of each directional relation in the viewer frame (right, away).
_S = 1.0 / math.sqrt(2.0)
DIRECTIONS: dict[str, tuple[float, float]] = {
    "left": (-1.0, 0.0),
    "right": (1.0, 0.0),
    "front": (0.0, -1.0),
    "behind": (0.0, 1.0),
    "front-left": (-_S, -_S),
    "front-right": (_S, -_S),
    "behind-left": (-_S, _S),
    "behind-right": (_S, _S),
}

MAX_REFERENCE_DISTANCE = 0.4  # m, centre to centre: farther than this is not "next to" anything
DIRECTION_HALF_ANGLE = math.radians(45.0)  # cone around each direction (diagonals: a quadrant)
NEAR_GAP = 0.10  # m, edge to edge: closer than this is "near"
BETWEEN_SPAN = (0.2, 0.8)  # the point's projection lies in this fraction of the segment A->B
BETWEEN_HALF_WIDTH = 0.25  # and at most this fraction of |AB| away from the segment's line
COLLISION_CLEARANCE = 0.005  # m between footprints


def arity(relation: str) -> int:
    """How many reference objects the relation takes (two for "between", else one)."""
    check_relation(relation)
    return 2 if relation == "between" else 1


def check_relation(relation: str) -> None:
    """Raise a clear error for a name outside the vocabulary."""
    if relation not in RELATIONS:
        raise ValueError(f"unknown relation {relation!r}; the vocabulary is {', '.join(RELATIONS)}")


@dataclass(frozen=True)
class Frame:
    """The viewer's axes on the table, as unit vectors in world (x, y)."""

    right: tuple[float, float]
    away: tuple[float, float]

    @classmethod
    def from_camera(cls, eye: Sequence[float], target: Sequence[float], up: Sequence[float]) -> "Frame":
        """Derive the axes from a look-at camera: its right vector and viewing direction, on the table."""
        forward = np.asarray(target, float) - np.asarray(eye, float)
        right3 = np.cross(forward, np.asarray(up, float))
        right = _unit(right3[:2])
        away = forward[:2] - np.dot(forward[:2], right) * right
        return cls(right=tuple(right), away=tuple(_unit(away)))

    def to_viewer(self, delta: np.ndarray) -> np.ndarray:
        """World offsets ``(..., 2)`` to viewer coordinates ``(..., 2)``: (rightward, away)."""
        basis = np.array([self.right, self.away])  # (2, 2), rows are the axes
        return delta @ basis.T


@dataclass(frozen=True)
class Layout:
    """Where the objects of one scene stand, for evaluating predicates.

    Attributes:
        centres: ``(O, 2)`` world (x, y) of each object's footprint centre, table metres.
        radii: ``(O,)`` radius of the circle covering each footprint.
        frame: the viewer's axes.
        bounds: ``(xmin, xmax, ymin, ymax)`` of the area a placement must stay in.
    """

    centres: np.ndarray
    radii: np.ndarray
    frame: Frame
    bounds: tuple[float, float, float, float]


def _unit(v: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    if norm < 1e-9:
        raise ValueError("the camera looks straight down or along its up vector: no viewer frame")
    return np.asarray(v, float) / norm


def direction_margin(relation: str, offsets: np.ndarray) -> np.ndarray:
    """Signed distance (m) of viewer offsets ``(..., 2)`` inside the relation's cone.

    With ``a`` the offset along the direction and ``b`` across it, a point lies in the cone of
    half-angle θ when ``a sin θ - |b| cos θ >= 0``. That expression is the signed distance to the
    nearer boundary line of the cone: exact inside the cone and beside it; for points more than
    90° + θ away from the direction it understates how far outside they are (the sign is right).
    """
    u = np.array(DIRECTIONS[relation])
    along = offsets @ u
    across = offsets @ np.array([-u[1], u[0]])
    return along * math.sin(DIRECTION_HALF_ANGLE) - np.abs(across) * math.cos(DIRECTION_HALF_ANGLE)


def pair_margin(
    relation: str,
    points: np.ndarray,
    ref: np.ndarray,
    ref_radius: float,
    target_radius: float,
    frame: Frame,
) -> np.ndarray:
    """Margin ``(P,)`` of a one-reference relation for points ``(P, 2)`` against one object."""
    delta = points - ref  # (P, 2)
    distance = np.linalg.norm(delta, axis=-1)  # (P,)
    within = MAX_REFERENCE_DISTANCE - distance
    if relation == "near":
        gap = distance - ref_radius - target_radius
        return np.minimum(NEAR_GAP - gap, within)
    return np.minimum(direction_margin(relation, frame.to_viewer(delta)), within)


def between_margin(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Margin ``(P,)`` of "between A and B" for points ``(P, 2)``."""
    axis = b - a
    length = float(np.linalg.norm(axis))
    if length < 1e-9:
        return np.full(len(points), -np.inf)
    unit = axis / length
    rel = points - a  # (P, 2)
    along = rel @ unit  # (P,)
    across = np.abs(rel @ np.array([-unit[1], unit[0]]))  # (P,)
    lo, hi = BETWEEN_SPAN
    margin = np.minimum(along - lo * length, hi * length - along)
    margin = np.minimum(margin, BETWEEN_HALF_WIDTH * length - across)
    for end in (a, b):
        margin = np.minimum(margin, MAX_REFERENCE_DISTANCE - np.linalg.norm(points - end, axis=-1))
    return margin


def relation_margin(
    relation: str,
    points: np.ndarray,
    candidates: Sequence[Sequence[int]],
    layout: Layout,
    target_radius: float,
) -> np.ndarray:
    """Margin ``(P,)`` of ``relation`` for points ``(P, 2)``, best over ambiguous candidates.

    Args:
        relation: a name from ``RELATIONS``.
        points: candidate placements of the target, world (x, y).
        candidates: one tuple of object indices per reference slot; every index in a slot is an
            object that the reference expression matches.
        layout: the scene.
        target_radius: footprint radius of the object being placed.
    """
    check_relation(relation)
    points = np.asarray(points, float).reshape(-1, 2)
    if len(candidates) != arity(relation):
        raise ValueError(f"{relation!r} takes {arity(relation)} reference(s), got {len(candidates)}")
    best = np.full(len(points), -np.inf)
    if relation == "between":
        for i in candidates[0]:
            for j in candidates[1]:
                if i != j:
                    best = np.maximum(best, between_margin(points, layout.centres[i], layout.centres[j]))
        return best
    for i in candidates[0]:
        margin = pair_margin(relation, points, layout.centres[i], layout.radii[i], target_radius, layout.frame)
        best = np.maximum(best, margin)
    return best


def table_margin(points: np.ndarray, bounds: tuple[float, float, float, float], target_radius: float) -> np.ndarray:
    """Margin ``(P,)`` of lying on the table: the footprint's distance inside the workspace bounds."""
    points = np.asarray(points, float).reshape(-1, 2)
    xmin, xmax, ymin, ymax = bounds
    return np.minimum.reduce(
        [
            points[:, 0] - (xmin + target_radius),
            (xmax - target_radius) - points[:, 0],
            points[:, 1] - (ymin + target_radius),
            (ymax - target_radius) - points[:, 1],
        ]
    )


def clearance_margins(
    points: np.ndarray, layout: Layout, target: int, target_radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """Margins ``(P, O - 1)`` of staying clear of each other object, and those objects' indices."""
    points = np.asarray(points, float).reshape(-1, 2)
    others = np.array([i for i in range(len(layout.centres)) if i != target], dtype=int)
    distance = np.linalg.norm(points[:, None, :] - layout.centres[others][None], axis=-1)  # (P, O-1)
    return distance - layout.radii[others][None] - target_radius - COLLISION_CLEARANCE, others


def placement_margin(points: np.ndarray, layout: Layout, target: int, target_radius: float) -> np.ndarray:
    """Margin ``(P,)`` of the rules every placement obeys: on the table and clear of other objects."""
    inside = table_margin(points, layout.bounds, target_radius)
    clearance, others = clearance_margins(points, layout, target, target_radius)
    if len(others) == 0:
        return inside
    return np.minimum(inside, clearance.min(axis=1))


# --- words: how people say the relations --------------------------------------------------------
# The one vocabulary QC reads and the simulated crowd writes. People describe the image, so
# "above", "top", "up", "north" and "far side" mean farther from the camera (behind) and "below",
# "beneath", "bottom", "down", "south" nearer (front); compass words are read in the viewer's frame
# (west = left). A word carries one or two *atoms* (the axes of ``DIRECTIONS`` plus near and
# between): "southwest" is front and left.

ATOMS: tuple[str, ...] = ("left", "right", "front", "behind", "near", "between")
OPPOSITE_ATOMS: dict[str, str] = {"left": "right", "right": "left", "front": "behind", "behind": "front"}

#: Atoms each relation needs an answer to state ("front-left": front and left).
RELATION_ATOMS: dict[str, tuple[str, ...]] = {
    "left": ("left",),
    "right": ("right",),
    "front": ("front",),
    "behind": ("behind",),
    "front-left": ("front", "left"),
    "front-right": ("front", "right"),
    "behind-left": ("behind", "left"),
    "behind-right": ("behind", "right"),
    "near": ("near",),
    "between": ("between",),
}

_ATOM_WORDS: dict[str, tuple[str, ...]] = {
    "left": ("left", "west", "westward", "leftward", "leftwards", "leftmost", "lefthand"),
    "right": ("right", "east", "eastward", "rightward", "rightwards", "rightmost", "righthand"),
    "front": (
        "front", "nearer", "closer", "toward", "towards", "forward", "foreground", "below", "beneath", "under",
        "underneath", "bottom", "lower", "south", "southward", "downward", "downwards", "infront",
    ),
    "behind": (
        "behind", "back", "far", "farther", "further", "beyond", "rear", "background", "above",
        "top", "upper", "north", "northward", "upward", "upwards", "higher", "ontop",
    ),
    "near": (
        "near", "next", "beside", "besides", "close", "by", "nearby", "adjacent", "alongside", "touching",
        "against", "touches", "touch", "flush", "abutting", "bordering", "beside",
    ),
    "between": ("between", "middle", "among", "amid", "center", "centre", "equidistant", "halfway", "inbetween"),
}  # fmt: skip
_DIAGONAL_WORDS: dict[str, tuple[str, ...]] = {
    "southwest": ("front", "left"),
    "southeast": ("front", "right"),
    "northwest": ("behind", "left"),
    "northeast": ("behind", "right"),
}

#: Every single word of the vocabulary with the atoms it states ("southwest" -> front, left).
RELATION_WORDS: dict[str, tuple[str, ...]] = {
    **{w: (atom,) for atom, words in _ATOM_WORDS.items() for w in words},
    **_DIAGONAL_WORDS,
}

#: Words that place an object without naming a direction ("the corner", "the same row").
PLACE_WORDS: tuple[str, ...] = (
    "edge", "edges", "corner", "corners", "side", "sides", "row", "column", "line", "spot", "space", "spaces",
    "position", "area", "place", "up", "down", "over", "past", "diagonal", "diagonally", "level", "align",
    "aligned", "parallel", "adjacent",
    "on", "onto", "in", "into", "at", "across", "around", "where", "until", "then", "inline", "stack", "stacked",
)  # fmt: skip

#: A word that names no side next to these words: "on top of" stacks, "right next to" and
#: "right in front of" only stress what follows. A side word is read from the reference's side
#: after "its" ("so that the bowl is on its left": the moved object is right of the bowl).
NOT_A_SIDE_AFTER: dict[str, tuple[str, ...]] = {"top": ("on",), "bottom": ("on",)}
NOT_A_SIDE_BEFORE: dict[str, tuple[str, ...]] = {
    "right": (
        "next", "in", "behind", "below", "above", "beside", "by", "under", "beneath", "underneath", "on", "at",
        "against", "near", "there", "here", "up", "down", "over", "between", "into", "onto", "touching", "along",
        "alongside", "adjacent", "where", "close", "besides", "before", "after", "to",
    ),
}  # fmt: skip
INVERTING_WORDS: tuple[str, ...] = ("its", "itself")
#: A side said of "it" with another object as the subject ("so that the bowl is directly above
#: it", "where the block is to the left of it") is the reference's side of the moved object: read
#: inverted. The subject is told by a copula up to ``COPULA_WINDOW`` words before the side word,
#: itself not after "it" ("so that it is one row above the bowl and to the right of it" keeps
#: "right": there "it" is the bowl).
COPULAS: tuple[str, ...] = ("is", "are", "sits", "lies")
COPULA_WINDOW = 4

#: Superlatives and ordinals people use to pick an object ("the closest mug", "the second block").
ORDINAL_WORDS: tuple[str, ...] = (
    "first", "second", "third", "fourth", "fifth", "last", "closest", "nearest", "farthest", "furthest",
    "leftmost", "rightmost", "topmost", "bottommost", "biggest", "smallest", "largest", "tallest", "highest",
    "lowest", "middle",
)  # fmt: skip

#: Words of multi-step paths ("two spaces left of", "then slide it ...", "until it touches").
PATH_WORDS: tuple[str, ...] = ("then", "until", "spaces", "space", "steps", "step", "columns", "rows", "twice")

#: Compass words (viewer's frame).
COMPASS_WORDS: tuple[str, ...] = (
    "west", "east", "north", "south", "southwest", "southeast", "northwest", "northeast",
)  # fmt: skip
