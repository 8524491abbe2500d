"""A simulated crowd: fills a HIT batch the way MTurk workers would, into an MTurk results CSV.

``simulate_batch`` reads a batch folder (``batch.json``, ``input.csv``) and the tasks' programs
and scenes from the workspace database, and writes

* ``BATCH_DIR/results.csv`` in MTurk's exact batch-results format (``mturk_format``), with
  ``RequesterAnnotation`` = ``paragon:simulated:<batch_id>``, WorkerIds starting with ``SIM``,
  ``AssignmentStatus`` Submitted, and one ``Answer.taskAnswers`` JSON list per assignment;
* ``BATCH_DIR/simulated_workers.json``: every simulated WorkerId with its kind (``good`` or a
  bad kind from ``BAD_KINDS``) and persona, so QC's precision and recall can be measured.

The crowd is a pool of ``workers`` personas. A share ``bad_fraction`` of them is bad, the bad
kinds dealt in turn so that each appears once there are five bad workers:

* ``empty``: blank answers (as if the form's checks were bypassed, e.g. through the API);
* ``spam``: random letters, keyboard mashing or one word repeated;
* ``copy_example``: the HIT's worked example (batch.json ``example.text``), mostly pasted;
* ``off_topic``: remarks about the task or a description of the scene without any move;
* ``too_fast``: short, plausible text written in implausibly few seconds.

Good workers write from the task's program and scene, the way real crowds write (calibrated on
real crowd text, ``benchmarks/crowd_realism.py``): mostly plain imperatives (``STYLE_SHARES``),
synonyms for objects, colours and relations (``catalog.kind_synonyms``, colour synonyms,
``CROWD_RELATION_PHRASES``), the image's sense and compass words for sides (``IMAGE_PHRASES``,
``COMPASS_PHRASES``), multi-step paths (``PATH_SHARE``), over- and under-specified references,
references by position ("the mug closest to you"), reordered and sometimes dropped clauses, rare
casual frames ("can you", "pls"), dropped function words, a few typos, and occasional
vagueness. Each persona has a style, typo rate, speed and productivity.

Everything is drawn from ``numpy`` generators seeded by (seed, ...): personas by (seed, worker),
who takes which HIT by (seed, batch, HIT), each answer by (seed, batch, HIT, slot). The same
batch and seed give byte-identical files. Simulated answers are never human: ingest stores their
source as ``simulated``.
"""

from __future__ import annotations

import base64
import csv
import hashlib
import json
import math
from dataclasses import asdict, astuple, dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from paragon_data import __version__
from paragon_data.catalog import colour as palette_colour
from paragon_data.catalog import kind_synonyms
from paragon_data.config import CrowdConfig
from paragon_data.hits import INPUT_NAME, load_manifest
from paragon_data.instructions import (
    RELATION_PHRASES,
    ObjectWords,
    copies_of,
    describe,
    indefinite_article,
    join_phrases,
    plural,
)
from paragon_data.mturk_format import (
    TASK_ANSWERS,
    format_rate,
    format_reward,
    java_date,
    read_results_csv,
    write_results_csv,
)
from paragon_data.programs import Clause, Program
from paragon_data.workspace import Workspace, atomic_write_text

RESULTS_NAME = "results.csv"
WORKERS_NAME = "simulated_workers.json"
SIMULATED_ANNOTATION = "paragon:simulated:"
WORKER_PREFIX = "SIM"
BAD_KINDS: tuple[str, ...] = ("empty", "spam", "copy_example", "off_topic", "too_fast")
STYLES: tuple[str, ...] = ("plain", "casual", "terse", "polite", "chatty")
# Shares of the styles in the pool: real crowds write plain imperatives (about 85% start with a
# verb, about 1% use casual frames such as "pls" or "can you").
STYLE_SHARES: tuple[float, ...] = (0.88, 0.02, 0.06, 0.02, 0.02)

# How people say each relation: the template phrasings plus casual and slightly wrong ones
# ("above" for behind, "in the middle of" for between), as crowds write them.
CROWD_RELATION_PHRASES: dict[str, tuple[str, ...]] = {
    "left": RELATION_PHRASES["left"] + ("on the left of", "just left of", "to the left side of", "left from"),
    "right": RELATION_PHRASES["right"] + ("on the right of", "just right of", "to the right side of", "right from"),
    "front": RELATION_PHRASES["front"] + ("just in front of", "closer to me than", "below", "in front of"),
    "behind": RELATION_PHRASES["behind"] + ("in back of", "further back than", "above", "beyond"),
    "front-left": RELATION_PHRASES["front-left"]
    + ("front left of", "diagonally in front and left of", "below and left of"),
    "front-right": RELATION_PHRASES["front-right"]
    + ("front right of", "diagonally in front and right of", "below and right of"),
    "behind-left": RELATION_PHRASES["behind-left"] + ("back left of", "above and to the left of", "behind left of"),
    "behind-right": RELATION_PHRASES["behind-right"]
    + ("back right of", "above and to the right of", "behind right of"),
    "near": RELATION_PHRASES["near"] + ("by", "just by", "right next to", "close by", "next to"),
    "between": RELATION_PHRASES["between"] + ("in the middle of", "in the middle between", "exactly between"),
}
# How people who describe the picture say the sides (measured on real crowd text,
# benchmarks/crowd_realism.py): above / below / top / bottom in the image's sense for behind and
# front, compass words in the viewer's frame. ``where_phrase`` draws one of these families per
# clause with ``IMAGE_WORDS_SHARE`` and ``COMPASS_SHARE``, the phrasings above otherwise.
IMAGE_PHRASES: dict[str, tuple[str, ...]] = {
    "front": ("below", "just below", "directly below", "beneath", "under", "just under", "underneath"),
    "behind": ("above", "just above", "directly above", "over", "straight above", "at the top of"),
    "front-left": ("below and to the left of", "to the lower left of", "to the bottom left corner of"),
    "front-right": ("below and to the right of", "to the lower right of", "to the bottom right corner of"),
    "behind-left": ("above and to the left of", "to the upper left of", "to the top left corner of"),
    "behind-right": ("above and to the right of", "to the upper right of", "to the top right corner of"),
}
COMPASS_PHRASES: dict[str, tuple[str, ...]] = {
    "left": ("west of", "just west of"),
    "right": ("east of", "just east of"),
    "front": ("south of",),
    "behind": ("north of",),
    "front-left": ("southwest of",),
    "front-right": ("southeast of",),
    "behind-left": ("northwest of",),
    "behind-right": ("northeast of",),
}
# How people say "near" on a table: mostly by contact ("touches", "touching", "against", "flush":
# about 18% of real texts use a contact word, under 4% "next to", "beside", "by" or "near").
# Phrases that read in every frame ("so that it is ...", "..., put the mug").
TOUCH_PHRASES: tuple[str, ...] = (
    "against",
    "up against",
    "right up against",
    "flush against",
    "flush with",
    "touching",
)
IMAGE_WORDS_SHARE = 0.75  # of clauses whose relation has an image-sense phrasing
TOUCH_SHARE = 0.7  # of "near" clauses
COMPASS_SHARE = 0.2  # of clauses whose relation has a compass phrasing
# Multi-step paths: "<verb> the mug two spaces to the left of the bowl", "..., then slide it
# until it touches the bowl" (real texts: about a fifth).
PATH_SHARE = 0.2
_STEPS = ("one space", "two spaces", "a space", "one block", "a little")
_THEN = ("then slide it until it touches {ref}", "then push it until it almost touches {ref}",
         "then move it a bit closer to {ref}")  # fmt: skip
# A vaguer word for a relation, used when a worker is vague ("by the bowl" for "behind-left of").
VAGUE_RELATIONS: tuple[str, ...] = ("near", "by", "over by", "somewhere near", "around")

_VERBS = ("put", "move", "place", "set", "slide", "push", "bring", "move", "place", "put")
_FRAMES: dict[str, tuple[str, ...]] = {
    "plain": (
        "{verb} {target} {where}",
        "{verb} {target} {where}",
        "{verb} {target} {where}",
        "{verb} {target} {where}",
        "{verb} {target} {where}",
        "pick up {target} and put it {where}",
        "take {target} and place it {where}",
        "{verb} {target} so it is {where}",
        "{verb} {target} so that it is {where}",
        "{where}, {verb} {target}",
        "{target} should be {where}",
    ),
    "casual": (
        "can you {verb} {target} {where}",
        "pls {verb} {target} {where}",
        "{target} goes {where}",
        "{target} should go {where}",
        "grab {target} and drop it {where}",
        "move {target} so its {where}",
        "i want {target} {where}",
    ),
    "terse": ("{target} {where}", "{verb} {target} {where}", "{target} goes {where}"),
    "polite": (
        "please {verb} {target} {where}",
        "could you please {verb} {target} {where}",
        "please pick up {target} and put it {where}, thank you",
        "kindly {verb} {target} {where}",
    ),
    "chatty": (
        "ok so {verb} {target} over {where}",
        "the robot should pick up {target} and put it {where}",
        "{target} needs to be moved {where}",
        "alright, take {target} and {verb} it {where}",
        "you need to {verb} {target} {where}",
    ),
}
_DROPPABLE = frozenset({"the", "a", "an", "of", "to", "it", "and", "so"})
_QWERTY = ("qwertyuiop", "asdfghjkl", "zxcvbnm")
_NEIGHBOURS: dict[str, str] = {}
for _r, _row in enumerate(_QWERTY):
    for _c, _ch in enumerate(_row):
        near = [_row[j] for j in (_c - 1, _c + 1) if 0 <= j < len(_row)]
        near += [_QWERTY[rr][_c] for rr in (_r - 1, _r + 1) if 0 <= rr < 3 and _c < len(_QWERTY[rr])]
        _NEIGHBOURS[_ch] = "".join(near)

_OFF_TOPIC = (
    "nice pictures, looks like a kids playroom",
    "I am not sure what to write here sorry",
    "this is a good task, thank you very much",
    "the robot is moving things around on the table",
    "I like the colors of the toys on this table",
    "hello, hope you are having a great day",
    "these look like computer graphics to me",
    "no idea what changed here honestly",
)
_SPAM_WORDS = ("good", "nice", "ok", "yes", "great", "done", "table")
_GENERIC_FAST = (
    "move it to the left",
    "put it next to the other one",
    "move the object over there",
    "put {target} somewhere else",
    "move {target} a bit",
    "put {target} by the {other}",
)


class CrowdError(ValueError):
    """The batch cannot be simulated as asked."""


# --- identities --------------------------------------------------------------------------------


def mturk_like_id(*parts: object, length: int = 30) -> str:
    """A stable id of MTurk's shape (upper-case letters and digits) from ``parts``."""
    digest = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).digest()
    text = base64.b32encode(digest).decode().rstrip("=")
    return text[:length]


def worker_id_for(config: CrowdConfig, index: int) -> str:
    """WorkerId of simulated worker ``index``: "SIM" + 11 characters. It hashes the whole crowd
    config, which defines the persona (a pool of another size deals the bad kinds anew): batches
    simulated with the same crowd share its workers, and another crowd never reuses their ids
    (QC's worker statistics would otherwise join two different people)."""
    return WORKER_PREFIX + mturk_like_id("worker", *astuple(config), index, length=11)


def _batch_number(batch_id: str) -> int:
    return int(hashlib.sha256(batch_id.encode()).hexdigest()[:8], 16)


# --- personas ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Persona:
    """One simulated worker: who they are and how they write."""

    worker_id: str
    index: int
    kind: str  # "good" or one of BAD_KINDS
    style: str  # one of STYLES
    typo_rate: float  # per-word probability of a typo
    drop_rate: float  # per-word probability of dropping an article or small word
    synonym_rate: float  # probability of a synonym for an object or colour word
    over_specify: float  # probability of naming a colour that is not needed
    position_rate: float  # probability of referring to an object by position when that works
    vague_rate: float  # probability of a vague answer
    clause_drop: float  # probability of leaving out a further clause of a composition
    lowercase: bool
    period: bool
    paste_rate: float
    seconds_per_pair: float  # mean time on one pair
    productivity: float  # relative share of HITs this worker takes
    arrival_minutes: float  # first arrival after the batch goes up
    approvals: tuple[tuple[int, int], tuple[int, int], tuple[int, int]]  # (approved, total): lifetime, 30 d, 7 d


def approval_history(rng: np.random.Generator, good: bool) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    """Approval counts with this requester: lifetime, last 30 days, last 7 days (many are new: 0/0)."""
    if rng.random() < 0.3:
        return (0, 0), (0, 0), (0, 0)
    total = int(rng.integers(1, 60))
    rate = rng.uniform(0.97, 1.0) if good else rng.uniform(0.6, 0.98)
    approved = min(total, int(round(total * rate)))
    t30 = int(rng.integers(0, total + 1))
    a30 = min(t30, int(round(t30 * rate)))
    t7 = int(rng.integers(0, t30 + 1))
    a7 = min(t7, int(round(t7 * rate)))
    return (approved, total), (a30, t30), (a7, t7)


def deal_bad_kinds(config: CrowdConfig, bad_kinds: Sequence[str], stream: int) -> dict[int, str]:
    """Which workers of the pool are bad, and of which kind: a share ``bad_fraction`` of the pool
    (rounded half up), drawn from the generator (seed, ``stream``), the kinds dealt in turn in a
    drawn order so that each appears once there are as many bad workers as kinds."""
    n_bad = int(config.bad_fraction * config.workers + 0.5)  # half up
    pool_rng = np.random.default_rng([config.seed, stream])
    bad_indices = [int(i) for i in pool_rng.permutation(config.workers)[:n_bad]]
    kinds_order = [bad_kinds[int(i)] for i in pool_rng.permutation(len(bad_kinds))]
    return {index: kinds_order[j % len(bad_kinds)] for j, index in enumerate(sorted(bad_indices))}


def make_personas(config: CrowdConfig) -> list[Persona]:
    """The worker pool of ``config``: the same crowd settings give the same workers in every batch."""
    kinds = deal_bad_kinds(config, BAD_KINDS, stream=0)
    personas = []
    for index in range(config.workers):
        rng = np.random.default_rng([config.seed, 1, index])
        kind = kinds.get(index, "good")
        good = kind == "good"
        typo = float(np.clip(rng.gamma(2.0, config.typo_rate / 2.0), 0.0, 0.2)) if config.typo_rate > 0 else 0.0
        speed = float(config.mean_seconds_per_pair * rng.lognormal(0.0, 0.3))
        personas.append(
            Persona(
                worker_id=worker_id_for(config, index),
                index=index,
                kind=kind,
                style=STYLES[int(rng.choice(len(STYLES), p=STYLE_SHARES))],
                typo_rate=typo,
                drop_rate=float(rng.choice([0.0, 0.0, 0.03, 0.08, 0.2])),
                synonym_rate=float(rng.uniform(0.05, 0.4)),
                over_specify=float(rng.uniform(0.0, 0.6)),
                position_rate=float(rng.uniform(0.05, 0.3)),
                vague_rate=float(np.clip(rng.gamma(2.0, config.vague_rate / 2.0), 0.0, 0.5))
                if config.vague_rate > 0
                else 0.0,
                clause_drop=float(rng.uniform(0.0, 0.25)),
                lowercase=bool(rng.random() < 0.1),
                period=bool(rng.random() < 0.7),
                paste_rate=0.01 if good else {"copy_example": 0.85, "spam": 0.3}.get(kind, 0.05),
                seconds_per_pair=speed,
                productivity=float(rng.lognormal(0.0, 0.8)),
                arrival_minutes=float(rng.exponential(45.0)),
                approvals=approval_history(rng, good),
            )
        )
    return personas


# --- scenes ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneObject(ObjectWords):
    """An object as ``instructions`` reads it, plus where it stands in the viewer's frame."""

    right: float  # metres along the viewer's rightward axis
    away: float  # metres away from the viewer


@dataclass(frozen=True)
class TaskScene:
    """What a worker sees of one task: the objects and the program behind the move."""

    task_id: str
    objects: tuple[SceneObject, ...]
    program: Program


def load_task_scenes(ws: Workspace, task_ids: Sequence[str]) -> dict[str, TaskScene]:
    """Programs and objects of ``task_ids`` from the workspace database (CrowdError if any is missing)."""
    with ws.connect(read_only=True) as con:
        tasks = con.execute(
            "SELECT t.task_id, t.scene_id, t.program, s.frame_right, s.frame_away FROM tasks t "
            "JOIN scenes s USING (scene_id) WHERE t.task_id IN (SELECT unnest(?::VARCHAR[]))",
            [list(task_ids)],
        ).fetchall()
        scene_ids = sorted({row[1] for row in tasks})
        objects = con.execute(
            "SELECT scene_id, obj_index, catalog_id, kind, colour, size, x, y FROM objects "
            "WHERE scene_id IN (SELECT unnest(?::VARCHAR[])) ORDER BY scene_id, obj_index",
            [scene_ids],
        ).fetchall()
    missing = sorted(set(task_ids) - {row[0] for row in tasks})
    if missing:
        raise CrowdError(
            f"{len(missing)} task(s) of the batch are not in the workspace {ws.root} (e.g. {missing[0]}); "
            "pass the workspace the batch was made from with -w"
        )
    by_scene: dict[str, list[tuple]] = {}
    for row in objects:
        by_scene.setdefault(row[0], []).append(row)
    scenes = {}
    for task_id, scene_id, program, right, away in tasks:
        r, a = np.asarray(right, float), np.asarray(away, float)
        objs = tuple(
            SceneObject(
                catalog_id=o[2],
                kind=o[3],
                colour=o[4],
                size=o[5],
                right=float(np.dot((o[6], o[7]), r)),
                away=float(np.dot((o[6], o[7]), a)),
            )
            for o in by_scene[scene_id]
        )
        scenes[task_id] = TaskScene(task_id=task_id, objects=objs, program=Program.from_json(program))
    return scenes


# --- writing like a person ---------------------------------------------------------------------


def _pick(rng: np.random.Generator, options: Sequence[str]) -> str:
    return options[int(rng.integers(len(options)))]


def _colour_word(name: str, persona: Persona, rng: np.random.Generator) -> str:
    synonyms = palette_colour(name).synonyms
    return _pick(rng, synonyms) if synonyms and rng.random() < persona.synonym_rate * 0.5 else name


def _kind_word(kind: str, persona: Persona, rng: np.random.Generator, many: bool = False) -> str:
    synonyms = kind_synonyms(kind)
    word = _pick(rng, synonyms) if synonyms and rng.random() < persona.synonym_rate else kind
    return plural(word) if many else word


def _position_phrase(objects: Sequence[SceneObject], index: int, rng: np.random.Generator) -> str | None:
    """ "on the left" etc. when ``index`` is the extreme one of its kind in some direction, else None."""
    same = [i for i, o in enumerate(objects) if o.kind == objects[index].kind]
    if len(same) < 2:
        return None
    me = objects[index]
    options = []
    if me.right == min(objects[i].right for i in same):
        options += ["on the left", "on the left side", "furthest left"]
    if me.right == max(objects[i].right for i in same):
        options += ["on the right", "on the right side", "furthest right"]
    if me.away == min(objects[i].away for i in same):
        options += ["at the bottom", "closest to you", "nearest the bottom"]
    if me.away == max(objects[i].away for i in same):
        options += ["at the top", "furthest away", "nearest the top"]
    return _pick(rng, options) if options else None


def refer(objects: Sequence[SceneObject], candidates: Sequence[int], persona: Persona, rng: np.random.Generator) -> str:
    """A noun phrase for one object (or one of identical copies), the way this worker would say it."""
    members = tuple(sorted(set(int(c) for c in candidates)))
    if len(members) == 1:
        members = copies_of(objects, members[0])
    first = objects[members[0]]
    description = describe(objects, members)
    words = description.singular.split(" ")
    needs_colour = first.colour in words
    needs_size = first.size in words and first.size != "medium"
    colour_given = needs_colour or rng.random() < persona.over_specify
    kind = _kind_word(first.kind, persona, rng)
    parts = []
    if needs_size:
        parts.append(
            first.size if rng.random() < 0.8 else {"small": "little", "large": "big"}.get(first.size, first.size)
        )
    if colour_given:
        parts.append(_colour_word(first.colour, persona, rng))
    if len(members) > 1:  # identical copies: an indefinite reference
        many = " ".join(parts + [_kind_word(first.kind, persona, rng, many=True)])
        forms = [f"one of the {many}", f"{indefinite_article(' '.join(parts + [kind]))} {' '.join(parts + [kind])}"]
        forms += [f"either of the {many}"] if len(members) == 2 else [f"any of the {many}"]
        return _pick(rng, forms)
    position = _position_phrase(objects, members[0], rng) if rng.random() < persona.position_rate else None
    if position and not needs_size and rng.random() < 0.7:
        parts = [p for p in parts if p != first.colour] if rng.random() < 0.5 else parts
    noun = " ".join(parts + [kind])
    if position:
        return f"the {noun} {position}"
    return f"the {noun}"


def _between_refs(objects: Sequence[SceneObject], clause: Clause, persona: Persona, rng: np.random.Generator) -> str:
    first, second = (tuple(sorted(set(s))) for s in clause.candidates)
    if first == second and len(first) > 1:
        many = _kind_word(objects[first[0]].kind, persona, rng, many=True)
        return f"the two {many}" if len(first) == 2 else f"two of the {many}"
    return f"{refer(objects, first, persona, rng)} and {refer(objects, second, persona, rng)}"


def where_phrase(
    objects: Sequence[SceneObject], clause: Clause, persona: Persona, rng: np.random.Generator, vague: bool
) -> str:
    """Where one clause puts the target, e.g. "just left of the blue bowl"."""
    if clause.relation == "between":
        phrase = _pick(rng, CROWD_RELATION_PHRASES["between"])
        return f"{phrase} {_between_refs(objects, clause, persona, rng)}"
    reference = refer(objects, clause.candidates[0], persona, rng)
    if vague:
        return f"{_pick(rng, VAGUE_RELATIONS)} {reference}"
    phrase = _relation_phrase(clause.relation, rng)
    if rng.random() < PATH_SHARE:
        if clause.relation in ("left", "right") and phrase.startswith("to the"):
            return f"{_pick(rng, _STEPS)} {phrase} {reference}"
        return f"{phrase} {reference}, {_pick(rng, _THEN).format(ref=reference)}"
    return f"{phrase} {reference}"


def _relation_phrase(relation: str, rng: np.random.Generator) -> str:
    """One way of saying ``relation``: contact (near), image-sense, compass or the plain crowd phrasings."""
    draw = rng.random()
    if relation == "near" and draw < TOUCH_SHARE:
        return _pick(rng, TOUCH_PHRASES)
    if relation in IMAGE_PHRASES and draw < IMAGE_WORDS_SHARE:
        return _pick(rng, IMAGE_PHRASES[relation])
    if relation in COMPASS_PHRASES and draw >= 1.0 - COMPASS_SHARE:
        return _pick(rng, COMPASS_PHRASES[relation])
    return _pick(rng, CROWD_RELATION_PHRASES[relation])


def _typo(word: str, rng: np.random.Generator) -> str:
    if len(word) < 3 or not word.isalpha():
        return word
    i = int(rng.integers(1, len(word)))
    op = int(rng.integers(4))
    if op == 0 and i < len(word):  # swap two letters
        return word[: i - 1] + word[i] + word[i - 1] + word[i + 1 :]
    if op == 1:  # leave one out
        return word[:i] + word[i + 1 :]
    if op == 2:  # double one
        return word[:i] + word[i] + word[i:]
    neighbours = _NEIGHBOURS.get(word[i].lower(), "")
    return word[:i] + (_pick(rng, neighbours) if neighbours else word[i]) + word[i + 1 :]


def add_noise(text: str, persona: Persona, rng: np.random.Generator, question: bool = False) -> str:
    """Dropped small words, typos, casing and the ending punctuation of this worker."""
    words = []
    for word in text.split(" "):
        if not word:
            continue
        if word.lower() in _DROPPABLE and len(words) > 1 and rng.random() < persona.drop_rate:
            continue
        if rng.random() < persona.typo_rate:
            word = _typo(word, rng)
        words.append(word)
    out = " ".join(words).replace(" ,", ",")
    out = out.lower() if persona.lowercase else out[:1].upper() + out[1:]
    if question and rng.random() < 0.6:
        out += "?"
    elif persona.period:
        out += "." if rng.random() < 0.93 else "!"
    return out


def good_instruction(scene: TaskScene, persona: Persona, rng: np.random.Generator, min_chars: int) -> str:
    """A human-like instruction for ``scene``'s move, in this worker's style."""
    program = scene.program
    vague = bool(rng.random() < persona.vague_rate)
    order = [int(i) for i in rng.permutation(len(program.clauses))]
    kept = [order[0]] + [i for i in order[1:] if rng.random() >= persona.clause_drop and not vague]
    style = persona.style
    for attempt in range(4):
        target = refer(scene.objects, [program.target], persona, rng)
        if vague and rng.random() < 0.3:
            target = _pick(rng, ("it", "that one", "the thing", target))
        wheres = [where_phrase(scene.objects, program.clauses[i], persona, rng, vague) for i in kept]
        where = join_phrases(wheres, oxford_comma=bool(rng.random() < 0.3))
        frame = _pick(rng, _FRAMES[style])
        if frame.startswith("{where}") and len(wheres) > 1:
            frame = "{verb} {target} {where}"
        text = frame.format(verb=_pick(rng, _VERBS), target=target, where=where)
        if style == "terse":
            text = " ".join(w for w in text.split(" ") if w not in ("the", "a") or rng.random() < 0.3)
        text = add_noise(text, persona, rng, question=frame.startswith(("can you", "could you")))
        if len(text.strip()) >= min_chars:
            return text
        style = "plain" if attempt == 0 else "polite"  # too short for the form: write more
    return text + (" please, thanks" if not text.endswith((".", "!", "?")) else " Thanks!")


def bad_instruction(
    kind: str,
    scene: TaskScene,
    persona: Persona,
    rng: np.random.Generator,
    example: str,
    min_chars: int,
    sticky: dict[str, str],
) -> str:
    """What a bad worker of ``kind`` types for one pair; ``sticky`` keeps text a worker repeats."""
    if kind == "empty":
        return _pick(rng, ("", "", "", " ", "."))
    if kind == "spam":
        if "spam" in sticky and rng.random() < 0.6:
            return sticky["spam"]
        form = int(rng.integers(3))
        if form == 0:
            word = _pick(rng, _SPAM_WORDS)
            text = " ".join([word] * max(3, math.ceil(min_chars / (len(word) + 1)) + 1))
        elif form == 1:
            letters = "asdfghjklqwertyuiopzxcvbnm"
            text = " ".join(
                "".join(_pick(rng, letters) for _ in range(int(rng.integers(3, 9))))
                for _ in range(int(rng.integers(3, 7)))
            )
        else:
            ch = _pick(rng, "jkfdsl")
            text = ch * int(rng.integers(max(min_chars, 12), max(min_chars, 12) + 15))
        sticky["spam"] = text
        return text
    if kind == "copy_example":
        return example if rng.random() < 0.8 else example.lower().rstrip(".")
    if kind == "off_topic":
        if rng.random() < 0.35:
            kinds = sorted({o.kind for o in scene.objects})
            a, b = (kinds[int(i)] for i in rng.choice(len(kinds), size=2, replace=len(kinds) < 2))
            return f"there is {indefinite_article(a)} {a} and {indefinite_article(b)} {b} on the table"
        return _pick(rng, _OFF_TOPIC)
    if kind == "too_fast":
        target_kind = scene.objects[scene.program.target].kind
        if rng.random() < 0.6:
            quick = Persona(**{**asdict(persona), "style": "terse", "clause_drop": 1.0, "typo_rate": 0.05})
            return good_instruction(scene, quick, rng, min_chars=0)
        other = _pick(rng, [o.kind for o in scene.objects if o.kind != target_kind] or [target_kind])
        return _pick(rng, _GENERIC_FAST).format(target=f"the {target_kind}", other=other)
    raise CrowdError(f"unknown worker kind {kind!r}")


def pair_seconds(persona: Persona, rng: np.random.Generator, first: bool) -> float:
    """Seconds the worker spends on one pair (the HIT's ``seconds_k``)."""
    if persona.kind == "good":
        seconds = persona.seconds_per_pair * rng.lognormal(0.0, 0.4) * (1.3 if first else 1.0)
        return float(np.clip(seconds, 6.0, 600.0))
    low, high = {"empty": (0.5, 4), "spam": (1.5, 8), "copy_example": (1.5, 6), "off_topic": (4, 14)}.get(
        persona.kind, (0.6, 3.0)
    )
    return float(rng.uniform(low, high))


# --- the batch ---------------------------------------------------------------------------------


@dataclass
class SimulationSummary:
    """What ``simulate_batch`` wrote."""

    batch_id: str
    results: Path
    workers_file: Path
    assignments: int
    workers_used: int
    kinds: dict[str, int]  # workers per kind in the pool
    assignments_by_kind: dict[str, int] = field(default_factory=dict)


def read_inputs(batch_dir: Path, columns: Sequence[str]) -> dict[str, dict[str, str]]:
    """The batch's ``input.csv`` rows by hit_id (CrowdError when its header is not ``columns``)."""
    with open(batch_dir / INPUT_NAME, newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        if list(reader.fieldnames or []) != list(columns):
            raise CrowdError(f"{batch_dir / INPUT_NAME}: headers {reader.fieldnames} differ from batch.json's")
        return {row["hit_id"]: row for row in reader}


def created_at(manifest: Mapping[str, Any]) -> datetime:
    """When the batch was made (batch.json ``created_at``), in UTC."""
    return datetime.fromisoformat(manifest["created_at"].replace("Z", "+00:00")).astimezone(timezone.utc)


def fixed_fields(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """The results columns every assignment of the batch shares (its HIT type, reward, times)."""
    settings = manifest["settings"]
    created = created_at(manifest)
    batch_id = manifest["batch_id"]
    return {
        "HITTypeId": mturk_like_id("hittype", batch_id),
        "Title": settings["title"],
        "Description": settings["description"],
        "Keywords": settings["keywords"],
        "Reward": format_reward(float(settings["reward_usd"])),
        "CreationTime": java_date(created),
        "MaxAssignments": int(settings["assignments"]),
        "RequesterAnnotation": SIMULATED_ANNOTATION + batch_id,
        "AssignmentDurationInSeconds": int(settings["assignment_duration_seconds"]),
        "AutoApprovalDelayInSeconds": int(settings["auto_approval_delay_seconds"]),
        "Expiration": java_date(created + timedelta(seconds=int(settings["lifetime_seconds"]))),
        "NumberOfSimilarHITs": "",
        "LifetimeInSeconds": "",
        "AssignmentStatus": "Submitted",
    }


def assignment_row(
    fixed: Mapping[str, Any],
    hit_id: str,
    assignment_id: str,
    worker_id: str,
    approvals: tuple[tuple[int, int], tuple[int, int], tuple[int, int]],
    accept: datetime,
    work: int,
    answers: Mapping[str, str],
    inputs: Mapping[str, str],
) -> dict[str, Any]:
    """One results row: the shared columns, this assignment's worker and times, its answers as
    crowd-form's ``Answer.taskAnswers`` JSON list, and the HIT's ``Input.*`` values."""
    submit = accept + timedelta(seconds=work)
    auto_delay = int(fixed["AutoApprovalDelayInSeconds"])
    lifetime, last30, last7 = approvals
    row = {
        **fixed,
        "HITId": hit_id,
        "AssignmentId": assignment_id,
        "WorkerId": worker_id,
        "AcceptTime": java_date(accept),
        "SubmitTime": java_date(submit),
        "AutoApprovalTime": java_date(submit + timedelta(seconds=auto_delay)),
        "ApprovalTime": "",
        "RejectionTime": "",
        "RequesterFeedback": "",
        "WorkTimeInSeconds": work,
        "LifetimeApprovalRate": format_rate(*lifetime),
        "Last30DaysApprovalRate": format_rate(*last30),
        "Last7DaysApprovalRate": format_rate(*last7),
        f"Answer.{TASK_ANSWERS}": json.dumps([dict(answers)], ensure_ascii=False, separators=(",", ":")),
        "Approve": "",
        "Reject": "",
    }
    row.update({f"Input.{c}": v for c, v in inputs.items()})
    return row


def check_overwrite(path: Path, force: bool) -> None:
    """Refuse to replace a results.csv that is not simulated (people's answers) unless ``force``."""
    if not path.exists() or force:
        return
    try:
        _, rows = read_results_csv(path)
    except Exception:  # noqa: BLE001 - unreadable: treat as foreign
        rows = [{"RequesterAnnotation": ""}]
    if any(not r.get("RequesterAnnotation", "").startswith(SIMULATED_ANNOTATION) for r in rows):
        raise CrowdError(f"{path} holds answers that are not simulated; pass --force to replace it")


def simulate_batch(
    batch_dir: Path,
    ws: Workspace,
    config: CrowdConfig,
    force: bool = False,
    on_hit: Callable[[int, int], None] | None = None,
) -> SimulationSummary:
    """Fill every assignment of the batch at ``batch_dir`` with simulated workers; see the module docstring.

    Args:
        batch_dir: a folder made by ``make-hits``.
        ws: the workspace holding the batch's tasks.
        config: pool size, bad share, seed and writing parameters.
        force: replace a results.csv that holds answers not simulated.
        on_hit: called as ``on_hit(done, total)`` after each HIT (progress bars).
    """
    batch_dir = Path(batch_dir)
    manifest = load_manifest(batch_dir)
    if manifest.get("kind", "write") != "write":
        raise CrowdError(
            f"{batch_dir} is a {manifest['kind']} batch: simulate it with crowd_verify.simulate_verify_batch"
        )
    settings = manifest["settings"]
    assignments = int(settings["assignments"])
    if config.workers < assignments:
        raise CrowdError(
            f"--workers {config.workers}: each HIT needs {assignments} distinct workers; use at least {assignments}"
        )
    check_overwrite(batch_dir / RESULTS_NAME, force)
    columns = manifest["input_columns"]
    inputs = read_inputs(batch_dir, columns)
    task_ids = [u["task_id"] for h in manifest["hits"] for u in h["units"]]
    scenes = load_task_scenes(ws, task_ids)
    personas = make_personas(config)
    weights = np.array([p.productivity for p in personas])
    weights = weights / weights.sum()
    batch_id = manifest["batch_id"]
    batch_no = _batch_number(batch_id)
    created = created_at(manifest)
    example = manifest["example"]["text"]
    min_chars = int(settings["min_answer_chars"])
    max_chars = int(settings["max_answer_chars"])
    duration = int(settings["assignment_duration_seconds"])
    fixed = fixed_fields(manifest)
    clocks = {p.index: created + timedelta(minutes=p.arrival_minutes) for p in personas}
    done_by: dict[int, int] = {}
    sticky: dict[int, dict[str, str]] = {}
    rows = []
    total = len(manifest["hits"])
    for number, hit in enumerate(manifest["hits"], start=1):
        hit_index = int(hit["hit_index"])
        pick_rng = np.random.default_rng([config.seed, 2, batch_no, hit_index])
        chosen = [int(i) for i in pick_rng.choice(len(personas), size=assignments, replace=False, p=weights)]
        for slot, worker in enumerate(chosen, start=1):
            persona = personas[worker]
            rng = np.random.default_rng([config.seed, 3, batch_no, hit_index, slot])
            answers: dict[str, str] = {"batch_id": batch_id, "hit_id": hit["hit_id"]}
            seconds_total = 0.0
            for unit in hit["units"]:
                k = unit["position"]
                scene = scenes[unit["task_id"]]
                if persona.kind == "good":
                    text = good_instruction(scene, persona, rng, min_chars)
                else:
                    text = bad_instruction(
                        persona.kind, scene, persona, rng, example, min_chars, sticky.setdefault(worker, {})
                    )
                seconds = pair_seconds(persona, rng, first=k == 1)
                seconds_total += seconds
                pasted = bool(rng.random() < persona.paste_rate)
                answers.update(
                    {
                        f"task_id_{k}": unit["task_id"],
                        f"instruction_{k}": text[:max_chars],
                        f"seconds_{k}": f"{seconds:.1f}",
                        f"pasted_{k}": "true" if pasted else "false",
                    }
                )
            first_time = worker not in done_by
            if persona.kind == "good":
                overhead = rng.uniform(10, 60) + (rng.uniform(40, 150) if first_time else 0.0)
            else:
                overhead = rng.uniform(1, 6)
            work = int(min(duration - 1, math.ceil(seconds_total + overhead)))
            accept = max(clocks[worker], created) + timedelta(seconds=float(rng.exponential(40.0)) + 1.0)
            accept = accept.replace(microsecond=0)
            clocks[worker] = accept + timedelta(seconds=work)
            done_by[worker] = done_by.get(worker, 0) + 1
            assignment_id = mturk_like_id("assignment", config.seed, batch_id, hit["hit_id"], slot)
            hit_inputs = {c: inputs[hit["hit_id"]][c] for c in columns}
            worker_id, approvals = persona.worker_id, persona.approvals
            rows.append(
                assignment_row(
                    fixed, hit["hit_id"], assignment_id, worker_id, approvals, accept, work, answers, hit_inputs
                )
            )
        if on_hit:
            on_hit(number, total)
    return write_simulation(batch_dir, manifest, config, rows, columns, personas, done_by, BAD_KINDS)


def write_simulation(
    batch_dir: Path,
    manifest: Mapping[str, Any],
    config: CrowdConfig,
    rows: Sequence[Mapping[str, str]],
    columns: Sequence[str],
    pool: Sequence[Any],
    done_by: Mapping[int, int],
    bad_kinds: Sequence[str],
    extra: Mapping[str, Any] | None = None,
) -> SimulationSummary:
    """A filled batch's ``results.csv`` and ``simulated_workers.json`` (``write_workers_file``:
    ``pool`` the personas, ``done_by`` their assignments by index), and its summary."""
    results_path = batch_dir / RESULTS_NAME
    write_results_csv(results_path, rows, columns)
    kinds: dict[str, int] = {}
    for p in pool:
        kinds[p.kind] = kinds.get(p.kind, 0) + 1
    by_kind: dict[str, int] = {}
    for index, count in done_by.items():
        by_kind[pool[index].kind] = by_kind.get(pool[index].kind, 0) + count
    workers_path = batch_dir / WORKERS_NAME
    write_workers_file(workers_path, manifest, config, pool, done_by, kinds, bad_kinds, extra)
    return SimulationSummary(
        batch_id=manifest["batch_id"],
        results=results_path,
        workers_file=workers_path,
        assignments=len(rows),
        workers_used=len(done_by),
        kinds=kinds,
        assignments_by_kind=by_kind,
    )


def write_workers_file(
    path: Path,
    manifest: Mapping[str, Any],
    config: CrowdConfig,
    personas: Sequence[Any],
    done_by: Mapping[int, int],
    kinds: Mapping[str, int],
    bad_kinds: Sequence[str],
    extra: Mapping[str, Any] | None = None,
) -> None:
    """``simulated_workers.json``: every persona (a dataclass with ``worker_id``, ``index``,
    ``kind`` and ``approvals``) with its assignments in the batch, the crowd settings and kinds;
    ``extra`` adds top-level keys."""
    workers = {}
    for p in personas:
        entry = {k: v for k, v in asdict(p).items() if k not in ("worker_id", "approvals")}
        entry = {k: round(v, 4) if isinstance(v, float) else v for k, v in entry.items()}
        entry["assignments"] = int(done_by.get(p.index, 0))
        workers[p.worker_id] = entry
    document = {
        "batch_id": manifest["batch_id"],
        "source": "simulated",
        "requester_annotation": SIMULATED_ANNOTATION + manifest["batch_id"],
        "paragon_version": __version__,
        "settings": asdict(config),
        "kinds": dict(sorted(kinds.items())),
        "bad_kinds": list(bad_kinds),
        **(extra or {}),
        "workers": workers,
    }
    atomic_write_text(path, json.dumps(document, indent=2) + "\n")


def bad_share(workers_file: Path) -> float:
    """Share of the pool in ``simulated_workers.json`` that is not good."""
    data = json.loads(Path(workers_file).read_text(encoding="utf-8"))
    kinds = [w["kind"] for w in data["workers"].values()]
    return sum(k != "good" for k in kinds) / len(kinds)
