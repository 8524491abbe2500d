"""Simulated verifiers: fill a verify batch (``make-hits --kind verify``) the way people would.

A verifier sees a before image and another person's instruction, and clicks where the object
should go, or answers "cannot follow" / "several places fit" (docs/hits.md, the verify
contract). ``simulate_verify_batch`` reads the batch folder (``batch.json``, ``input.csv``) and
the tasks' programs, scenes and cameras from the workspace, and writes

* ``BATCH_DIR/results.csv`` in MTurk's batch-results format through ``crowd``'s writer (the same
  columns, ids, times and ``paragon:simulated:<batch_id>`` annotation as a simulated write
  batch), each assignment's answers in ``Answer.taskAnswers``: ``batch_id``, ``hit_id`` and per
  unit k ``click_x_k``, ``click_y_k`` (pixels of the before image at its native ``image_size``,
  origin top-left, one decimal; empty unless placed), ``verdict_k`` (``placed`` |
  ``cannot_follow`` | ``several_fit``), ``reason_k`` (optional free text) and ``seconds_k``;
* ``BATCH_DIR/simulated_workers.json``: every verifier with its kind (``good`` or one of
  ``VERIFIER_BAD_KINDS``), ``"batch_kind": "verify"`` and ``"source": "simulated"``.

**How a good verifier reads an instruction.** Only from what a person could know: the words
against the scene in the image. ``read_instruction`` finds the noun phrases that name the scene's
objects (kinds and their synonyms, ``qc.kind_terms``, with the colour and size words before
them, ``qc.colour_terms``; a one-letter typo in a word that is no English word is read as
meant) and the sides and relations stated before each phrase (the one vocabulary,
``relations.RELATION_WORDS``, with its "right next to", "on top of" and "on its left" rules:
"below and to the left of" is front-left, "northwest of" behind-left, "beside" near). A side
said after a noun picks one of several alike objects, the one farthest that way in the picture,
and states no side of the move ("the block furthest right", "the bowl on the left", "the box at
the top", "the mug closest to you"); "either of the", "one of the", "any of the" and "a" before a
phrase say any object it names will do.
``understood_program`` rebuilds the task's program as the text tells it. A reader attaches to
each clause the phrases that can mean its reference (no parser: a text that names the
reference in no phrase, or with a wrong colour, says nothing of that clause, which is then
dropped, and the click satisfies it only by chance); the clause's relation is read from the
sides stated before those phrases: kept when they are its own, flipped when they are the
opposite (the verifier follows the words, so the click lands wrong), "near" when the text is
vague ("by the bowl"). Each reference is every object its phrase can mean (an under-specified
"the bowl" fits several bowls). The verifier places the object where the understood program
holds, as the generator would (``tasks.feasible_placements``), preferring places where it
plainly holds (chance in proportion to the cubed margin: people put the object well inside
"left of the bowl", not on its edge), projects that point with the scene's stored camera
(``Camera.project``) and misses it by a human pixel error: a Student-t (heavy tail) scaled to
0.8-2.5% of the image width. A text that names no object of the scene, not the moved one, or no
place it can read is answered "cannot follow" (now and then with a guess), as is one whose place
the object already holds; words that fit several objects get "several places fit" at the
verifier's own rate, less often where the words say any will do for every such phrase.

The author's kind in the write batch's ``simulated_workers.json`` is deliberately *not* used:
a verifier cannot know who wrote a text, and ``benchmarks/verify.py`` measures how well
verification separates good writers' instructions from bad ones; a verifier told the answer
would make that measurement circular. Bad writers' texts fail on their words alone (spam names
nothing, off-topic remarks state no place, the pasted example names objects not in the scene,
hasty texts drop the reference).

**Bad verifiers**, a share ``bad_fraction`` of the pool dealt in turn like the write crowd's bad
kinds (``crowd.deal_bad_kinds``): ``random_click`` (anywhere in the image, marked placed),
``always_cannot_follow`` and ``centre_click`` (lazily near the image's centre), all fast.

The pool is the write round's crowd: the same ``[crowd]`` settings give the same WorkerIds
(``crowd.worker_id_for``), as on MTurk, where one pool takes both kinds of HIT. So authors are
excluded as the contract says: a HIT is never given to a worker whose
sha256(batch_id + ':' + worker_id) is in its ``author_hashes``. Everything is drawn from
``numpy`` generators seeded by (seed, stream, ...): the same batch and seed give byte-identical
files. Simulated answers are never human: ingest stores their source as ``simulated``.
"""

from __future__ import annotations

import csv
import hashlib
import math
import re
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Callable, Collection, Mapping, Sequence

import numpy as np

from paragon_data.camera import TABLE_TOP_Z, Camera
from paragon_data.catalog import KINDS, PALETTE
from paragon_data.config import CrowdConfig, GenerateConfig
from paragon_data.crowd import (
    RESULTS_NAME,
    CrowdError,
    SimulationSummary,
    approval_history,
    assignment_row,
    check_overwrite,
    created_at,
    deal_bad_kinds,
    fixed_fields,
    mturk_like_id,
    read_inputs,
    worker_id_for,
    write_simulation,
)
from paragon_data.hits import INPUT_NAME, load_manifest
from paragon_data.instructions import ObjectWords, plural
from paragon_data.lexicon import dictionary_words
from paragon_data.programs import Clause, Program, program_margin
from paragon_data.qc import colour_terms, kind_terms
from paragon_data.relations import (
    DIRECTIONS,
    INVERTING_WORDS,
    NOT_A_SIDE_AFTER,
    NOT_A_SIDE_BEFORE,
    OPPOSITE_ATOMS,
    RELATION_ATOMS,
    RELATION_WORDS,
    Layout,
)
from paragon_data.tasks import feasible_placements
from paragon_data.verification import load_geometry
from paragon_data.workspace import Workspace

__all__ = [
    "Answer",
    "VERDICTS",
    "VERIFIER_BAD_KINDS",
    "Mention",
    "Reading",
    "VerifyScene",
    "Verifier",
    "answer_fields",
    "answer_unit",
    "author_hash",
    "load_verify_scenes",
    "make_verifiers",
    "read_instruction",
    "simulate_verify_batch",
    "understood_program",
    "unit_seconds",
]

VERDICTS: tuple[str, ...] = ("placed", "cannot_follow", "several_fit")
VERIFIER_BAD_KINDS: tuple[str, ...] = ("random_click", "always_cannot_follow", "centre_click")
MEAN_SECONDS_PER_UNIT = 20.0  # a good verifier: read the sentence, find the objects, click
# Streams of the seeded generators (crowd.py uses 0-3 for the write crowd).
_KINDS_STREAM, _PERSONA_STREAM, _PICK_STREAM, _ANSWER_STREAM = 10, 11, 12, 13
# Where a good verifier places the object: the generator's own sampler, with no minimum margin
# (a person needs the words to hold, not to hold by a margin).
_PLACEMENTS = GenerateConfig(placement_margin=0.0)
_DIRECTION_OF_ATOMS: dict[frozenset[str], str] = {frozenset(RELATION_ATOMS[r]): r for r in DIRECTIONS}
_WORD = re.compile(r"[a-z]+")
# "either of the mugs", "any of the", "one of the", "a mug": the writer says any of them will do, so a
# verifier answers "several places fit" less often (by this factor).
FREE_CHOICE_FACTOR = 0.3
_FREE_ARTICLES = ("a", "an", "either", "any")
_FREE_QUANTIFIERS = ("either", "any", "one")
# How people pick one of several alike objects by where it stands in the image, after its noun:
# "the block on the left (side)", "the box at the top", "the cup furthest right", "the bowl nearest
# the bottom", "the mug closest to you", "the box furthest away". The side is read with the one
# vocabulary (``relations.RELATION_WORDS``: "top" is behind; a superlative states its comparative's
# side, "closest" as "closer": nearer the camera).
_POSITION_PREPOSITIONS = ("on", "at")
_POSITION_FILLERS = ("to", "from", "the")
_VIEWER_WORDS = ("away", "you")  # "furthest away", "closest to you": the superlative's own side
# Every word that names some kind of the catalog: one of them naming nothing in the scene is a
# sign the text is about another picture ("the yellow box").
_CATALOG_KIND_WORDS = frozenset(w for kind in KINDS for w in kind_terms(kind))
# Every colour word of the palette, with the colour it names: a colour no object has is read too
# ("the yellow bowl" where no bowl is yellow names no object).
_COLOUR_WORDS = {t: c.name for c in PALETTE for t in colour_terms(c.name)}
_MODIFIER_SPAN = 3  # words before a noun that may hold its colour and size ("the small red mug")
_SIZE_WORDS = {"small": "small", "little": "small", "tiny": "small", "medium": "medium", "large": "large",
               "big": "large", "huge": "large"}  # fmt: skip

_REASONS: dict[str, tuple[str, ...]] = {
    "no_object": ("which object?", "it doesn't say what to move", "I can't tell which object is meant", ""),
    "no_place": ("it doesn't say where", "no location given", 'says "over there", but where?', ""),
    "not_in_scene": ("there is no {kind} in the picture", "I don't see a {kind}", "no {kind} here", ""),
    "already_there": ("it is already there", "nothing to move, it's already in place", ""),
    "several": ("there are two {kinds}, either works", "more than one {kind}, could be any", "several fit", ""),
    "bad": ("unclear", "", "", "n/a"),
}


# --- verifiers ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Verifier:
    """One simulated verifier: who they are and how carefully they click."""

    worker_id: str
    index: int
    kind: str  # "good" or one of VERIFIER_BAD_KINDS
    click_error: float  # scale of the click error, a share of the image width
    tail: float  # degrees of freedom of the error's Student-t: the smaller, the heavier the tail
    patience: float  # probability of answering "cannot follow" (not guessing) when the text cannot be followed
    several_rate: float  # probability of "several places fit" when the words fit several objects
    reason_rate: float  # probability of typing a reason with a verdict other than placed
    seconds_per_unit: float  # mean time on one unit
    productivity: float  # relative share of HITs this verifier takes
    arrival_minutes: float  # first arrival after the batch goes up
    approvals: tuple[tuple[int, int], tuple[int, int], tuple[int, int]]  # (approved, total): lifetime, 30 d, 7 d


def make_verifiers(config: CrowdConfig) -> list[Verifier]:
    """The verifier pool of ``config``: the write crowd's WorkerIds, kinds dealt for verifying."""
    kinds = deal_bad_kinds(config, VERIFIER_BAD_KINDS, stream=_KINDS_STREAM)
    pool = []
    for index in range(config.workers):
        rng = np.random.default_rng([config.seed, _PERSONA_STREAM, index])
        kind = kinds.get(index, "good")
        pool.append(
            Verifier(
                worker_id=worker_id_for(config, index),
                index=index,
                kind=kind,
                click_error=float(rng.uniform(0.008, 0.025)),
                tail=float(rng.uniform(2.5, 5.0)),
                patience=float(rng.uniform(0.75, 0.98)),
                several_rate=float(rng.uniform(0.2, 0.6)),
                reason_rate=float(rng.uniform(0.2, 0.8)),
                seconds_per_unit=float(MEAN_SECONDS_PER_UNIT * rng.lognormal(0.0, 0.3)),
                productivity=float(rng.lognormal(0.0, 0.8)),
                arrival_minutes=float(rng.exponential(45.0)),
                approvals=approval_history(rng, kind == "good"),
            )
        )
    return pool


def author_hash(batch_id: str, worker_id: str) -> str:
    """The contract's author hash: sha256 of ``batch_id:worker_id``, hex."""
    return hashlib.sha256(f"{batch_id}:{worker_id}".encode()).hexdigest()


# --- scenes ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VerifyScene:
    """What a verifier is shown of one task, and what scoring it needs: the objects, the
    program behind the move, the layout its relations are judged on and the stored camera."""

    task_id: str
    objects: tuple[ObjectWords, ...]
    program: Program
    layout: Layout
    camera: Camera


def load_verify_scenes(ws: Workspace, task_ids: Sequence[str]) -> dict[str, VerifyScene]:
    """Scenes of ``task_ids`` from the workspace database (CrowdError if any is missing): the
    geometry ingest scores clicks with (``verification.load_geometry``) and the objects' words."""
    with ws.connect(read_only=True) as con:
        geometry = load_geometry(con, list(task_ids))
        objects = con.execute(
            "SELECT t.task_id, o.catalog_id, o.kind, o.colour, o.size FROM tasks t JOIN objects o USING (scene_id) "
            "WHERE t.task_id IN (SELECT unnest(?::VARCHAR[])) ORDER BY t.task_id, o.obj_index",
            [sorted(geometry)],
        ).fetchall()
    missing = sorted(set(task_ids) - set(geometry))
    if missing:
        raise CrowdError(
            f"{len(missing)} task(s) of the batch are not in the workspace {ws.root} (e.g. {missing[0]}); "
            "pass the workspace the batch was made from with -w"
        )
    words: dict[str, list[ObjectWords]] = {}
    for task_id, catalog_id, kind, colour, size in objects:
        words.setdefault(task_id, []).append(ObjectWords(catalog_id=catalog_id, kind=kind, colour=colour, size=size))
    return {
        task_id: VerifyScene(task_id, tuple(words[task_id]), g.program, g.layout, g.camera)
        for task_id, g in geometry.items()
    }


# --- reading an instruction --------------------------------------------------------------------


@dataclass(frozen=True)
class Mention:
    """One noun phrase of the text that names objects of the scene: the kinds its noun can be,
    the colour and size words just before it ("the small red mug"), and the atoms stated in the
    words that lead up to it from the phrase before ("... and just left of the bowl"; the last
    phrase also takes the words after it: "so the bowl is on its left"), the side it picks one of
    several alike objects by ("the block furthest right") and whether any of them will do ("one
    of the blocks")."""

    kinds: frozenset[str]
    colours: frozenset[str]
    sizes: frozenset[str]
    atoms: frozenset[str] = frozenset()
    pick: str | None = None  # the side the phrase picks its object by ("the block furthest right": right)
    free: bool = False  # the words say any object it names will do ("either of the mugs", "a mug")

    def matches(self, obj: ObjectWords) -> bool:
        """Whether the phrase can mean ``obj``."""
        return (
            obj.kind in self.kinds
            and (not self.colours or obj.colour in self.colours)
            and (not self.sizes or obj.size in self.sizes)
        )


@dataclass(frozen=True)
class Reading:
    """What a verifier takes from an instruction's words, against the scene shown with it.

    Attributes:
        atoms: the sides and relations the text states (``relations.ATOMS``).
        mentions: its noun phrases that name objects of the scene, in order.
        names_target: the text names the moved object (a phrase that can mean it or, when it
            names no object at all, its colour: "the red one").
        foreign: a kind word the text uses that names no object of the scene ("the yellow box").
    """

    atoms: frozenset[str]
    mentions: tuple[Mention, ...]
    names_target: bool
    foreign: str | None


def _one_edit(a: str, b: str) -> bool:
    """Whether ``a`` and ``b`` differ by one substitution, insertion, deletion or swap."""
    if abs(len(a) - len(b)) > 1 or a == b:
        return False
    if len(a) == len(b):
        diff = [i for i, (x, y) in enumerate(zip(a, b)) if x != y]
        return len(diff) == 1 or (len(diff) == 2 and diff[1] == diff[0] + 1 and a[diff[0]] == b[diff[1]])
    short, long = (a, b) if len(a) < len(b) else (b, a)
    return any(long[:i] + long[i + 1 :] == short for i in range(len(long)))


def _as_meant(word: str, vocabulary: Collection[str]) -> str | None:
    """``word`` itself when the vocabulary has it, else the one vocabulary word a one-letter typo
    of it could be (words of 4+ letters that are no English word), else None."""
    if word in vocabulary:
        return word
    if len(word) < 4 or word in dictionary_words():
        return None
    close = [v for v in vocabulary if len(v) >= 4 and _one_edit(word, v)]
    return close[0] if len(close) == 1 else None


def _atoms(words: Sequence[str]) -> frozenset[str]:
    """The atoms the words state, with the vocabulary's rules: "right next to" and "on top of"
    name no side; "on its left" is the reference's side, the opposite of the mover's."""
    atoms: set[str] = set()
    for i, raw in enumerate(words):
        word = _as_meant(raw, RELATION_WORDS)
        if word is None:
            continue
        after = words[i + 1] if i + 1 < len(words) else ""
        before = words[i - 1] if i > 0 else ""
        if after in NOT_A_SIDE_BEFORE.get(word, ()) or before in NOT_A_SIDE_AFTER.get(word, ()):
            continue
        stated = RELATION_WORDS[word]
        if before in INVERTING_WORDS:
            stated = tuple(OPPOSITE_ATOMS.get(a, a) for a in stated)
        atoms.update(stated)
    return frozenset(atoms)


def _side(word: str) -> str | None:
    """The one side (left, right, front, behind) a word of the vocabulary (or a typo of one)
    states, else None."""
    atoms = RELATION_WORDS.get(_as_meant(word, RELATION_WORDS) or "", ())
    return atoms[0] if len(atoms) == 1 and atoms[0] in OPPOSITE_ATOMS else None


def _position(words: Sequence[str], after: int) -> tuple[str | None, int]:
    """The side a noun phrase picks its object by, from the words at ``after`` on (the forms of
    ``_POSITION_PREPOSITIONS``' comment), and how many words say it; (None, 0) when they pick none
    ("the mug on the left of the bowl" says where to put something, not which mug)."""
    w = [*words[after : after + 5], *[""] * 5]
    if w[0] in _POSITION_PREPOSITIONS and w[1] == "the" and (side := _side(w[2])):
        n = 4 if w[3] == "side" else 3
        return (None, 0) if w[n] in ("of", "to") else (side, n)
    own = _side(w[0][:-3] + "er") if w[0].endswith("est") else None
    if own is None:
        return None, 0
    n = 1
    while w[n] in _POSITION_FILLERS and n < 3:
        n += 1
    if side := _side(w[n]):
        return side, n + 1
    return (own, n + 1) if w[n] in _VIEWER_WORDS else (None, 0)


def _free(words: Sequence[str], start: int) -> bool:
    """Whether the words before the noun at ``start`` say any object it names will do: "a (red)
    mug", "either mug", "one of the (two) mugs", "either of the", "any of the"."""
    j = start
    while j > 0 and (words[j - 1] in _COLOUR_WORDS or words[j - 1] in _SIZE_WORDS or words[j - 1] == "two"):
        j -= 1
    before = list(words[max(0, j - 3) : j])
    return (before[-1] if before else "") in _FREE_ARTICLES or (
        len(before) == 3 and before[0] in _FREE_QUANTIFIERS and before[1:] == ["of", "the"]
    )


def _mentions(words: Sequence[str], objects: Sequence[ObjectWords]) -> tuple[list[Mention], list[str]]:
    """The noun phrases naming the scene's kinds: a run of kind words ("lego brick"), the colour
    and size words among the ``_MODIFIER_SPAN`` words before it, the side it picks its object by
    (words that then state no side of the move), whether any will do, the atoms leading up to it;
    and the words with those that pick an object blanked."""
    kind_words = {kind: set(kind_terms(kind)) for kind in {o.kind for o in objects}}
    vocabulary = {w for terms in kind_words.values() for w in terms}
    meant = [_as_meant(w, vocabulary) for w in words]
    spans = []
    i = 0
    while i < len(words):
        end = i
        while meant[i] is not None and end + 1 < len(words) and meant[end + 1] is not None:
            end += 1
        if meant[i] is not None:
            spans.append((i, end))
        i = end + 1
    picks = [_position(words, end + 1) for _, end in spans]
    plain = list(words)  # the words with those that pick an object blanked: they state no side
    for (_, end), (_, length) in zip(spans, picks):
        plain[end + 1 : end + 1 + length] = [""] * length
    mentions = []
    for n, (start, end) in enumerate(spans):
        run = set(meant[start : end + 1])
        kinds = {k for k, terms in kind_words.items() if run & terms}
        whole = {k for k in kinds if set(k.split()) <= run}  # "the block" is the block, not the jenga block
        kinds = whole or {k for k in kinds if all(w in kind_words[k] for w in run)} or kinds
        before = words[max(0, start - _MODIFIER_SPAN) : start]
        colours = {_COLOUR_WORDS[m] for w in before if (m := _as_meant(w, _COLOUR_WORDS))}
        sizes = {_SIZE_WORDS[w] for w in before if w in _SIZE_WORDS}
        lead = plain[spans[n - 1][1] + 1 if n else 0 : start]
        if n == len(spans) - 1:
            lead = [*lead, "", *plain[end + 1 :]]
        words_of = (frozenset(kinds), frozenset(colours), frozenset(sizes))
        mentions.append(Mention(*words_of, atoms=_atoms(lead), pick=picks[n][0], free=_free(words, start)))
    return mentions, plain


def read_instruction(text: str, scene: VerifyScene) -> Reading:
    """What the words of ``text`` say about ``scene`` (module docstring)."""
    words = _WORD.findall(text.lower())
    objects = scene.objects
    found, plain = _mentions(words, objects)
    mentions = tuple(found)
    target = objects[scene.program.target]
    colours = set(colour_terms(target.colour))
    names_target = any(m.matches(target) for m in mentions) or (not mentions and bool(colours & set(words)))
    scene_words = {w for o in objects for w in kind_terms(o.kind)}
    foreign = next((w for w in words if w in _CATALOG_KIND_WORDS and w not in scene_words), None)
    return Reading(_atoms(plain), mentions, names_target, foreign)


def _phrases(slot: Sequence[int], reading: Reading, scene: VerifyScene) -> list[Mention]:
    """The phrases a reader attaches to one reference: those that can mean it (a text that names
    it in no phrase, with a wrong colour, or picks another of its kind, says nothing of it)."""
    return [m for m in reading.mentions if set(_can_mean(m, scene)) & set(slot)]


def _can_mean(phrase: Mention, scene: VerifyScene) -> tuple[int, ...]:
    """Every object but the moved one that ``phrase`` can mean: of several, the one farthest to
    the side it picks by ("the block furthest right")."""
    others = [i for i in range(len(scene.objects)) if i != scene.program.target]
    candidates = tuple(i for i in others if phrase.matches(scene.objects[i]))
    if phrase.pick is None or len(candidates) < 2:
        return candidates
    viewer = scene.layout.frame.to_viewer(scene.layout.centres[list(candidates)])
    return (candidates[int(np.argmax(viewer @ np.array(DIRECTIONS[phrase.pick])))],)


def _meant(phrases: Sequence[Mention], scene: VerifyScene) -> tuple[tuple[int, ...], bool]:
    """The objects the most specific of ``phrases`` can mean, and whether it says any will do."""
    return min(((_can_mean(m, scene), m.free) for m in phrases), key=lambda meant: len(meant[0]))


def _understood_relation(relation: str, atoms: frozenset[str]) -> str | None:
    """The relation the stated atoms give for a clause of ``relation``: itself when its atoms
    are stated; for a side, the opposite side when that is what is stated, one half of a
    diagonal, or "near" when only nearness is stated; None when the text says nothing of it."""
    needed = RELATION_ATOMS[relation]
    if set(needed) <= atoms:
        return relation
    if relation in DIRECTIONS:
        read = [a if a in atoms else OPPOSITE_ATOMS[a] for a in needed if a in atoms or OPPOSITE_ATOMS[a] in atoms]
        if read:
            return _DIRECTION_OF_ATOMS[frozenset(read)]
    return "near" if "near" in atoms else None


def understood_program(reading: Reading, scene: VerifyScene) -> Program | None:
    """The task's program as the text tells it (module docstring); None when it tells no clause.
    A clause's relation is read from the atoms leading up to its references' phrases (the whole
    text's when those state none: "left of the bowl and the plate")."""
    return _understood(reading, scene)[0]


def _understood(reading: Reading, scene: VerifyScene) -> tuple[Program | None, bool]:
    """``understood_program``, and whether the text says any object will do for every reference
    that can mean several ("either of the mugs")."""
    clauses = []
    free = True
    for clause in scene.program.clauses:
        phrases = [_phrases(slot, reading, scene) for slot in clause.candidates]
        if not phrases[0]:
            continue
        atoms = frozenset().union(*(m.atoms for slot in phrases for m in slot)) or reading.atoms
        relation = _understood_relation(clause.relation, atoms)
        if relation == "between" and not phrases[1]:
            relation = "near" if "near" in atoms else None
        if relation is None:
            continue
        meant = [_meant(p, scene) for p in (phrases if relation == "between" else phrases[:1])]
        kept = tuple(slot for slot, _ in meant)
        free = free and all(any_will_do or len(slot) < 2 for slot, any_will_do in meant)
        clauses.append(Clause(relation=relation, refs=tuple(s[0] for s in kept), candidates=kept))
    return (Program(target=scene.program.target, clauses=tuple(clauses)) if clauses else None), free


# --- answering ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Answer:
    """One verifier's answer to one unit: the verdict, the click (pixels) when placed, a reason."""

    verdict: str
    click: tuple[float, float] | None
    reason: str


def _pick(rng: np.random.Generator, options: Sequence[str]) -> str:
    return options[int(rng.integers(len(options)))]


def _reason(verifier: Verifier, rng: np.random.Generator, why: str, kind: str = "") -> str:
    if rng.random() >= verifier.reason_rate:
        return ""
    return _pick(rng, _REASONS[why]).format(kind=kind, kinds=plural(kind))


def _pixel(scene: VerifyScene, point: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Where a table point ``(2,)`` appears in the before image at its native ``image_size``."""
    uv = scene.camera.project(np.array([[point[0], point[1], TABLE_TOP_Z]]))[0]
    return uv * np.array([image_size[0] / scene.camera.width, image_size[1] / scene.camera.height])


def _miss(verifier: Verifier, rng: np.random.Generator, uv: np.ndarray, image_size: tuple[int, int]) -> tuple:
    """A human click aimed at ``uv``: a heavy-tailed error, kept inside the image."""
    error = verifier.click_error * image_size[0] * rng.standard_t(verifier.tail, size=2)
    u, v = np.clip(uv + error, 0.0, np.array(image_size, float) - 0.1)
    return float(u), float(v)


def _placement(rng: np.random.Generator, program: Program, scene: VerifyScene) -> np.ndarray | None:
    """A place where ``program`` holds, the plainer the likelier (chance in proportion to the
    cubed margin); None where the generator's sampler finds none (or the object is already there)."""
    points = feasible_placements(rng, program, scene.layout, _PLACEMENTS)
    if not len(points):
        return None
    margins = program_margin(program, points, scene.layout) ** 3 + 1e-12
    return points[int(rng.choice(len(points), p=margins / margins.sum()))]


def _good_answer(
    verifier: Verifier, rng: np.random.Generator, text: str, scene: VerifyScene, image_size: tuple[int, int]
) -> Answer:
    reading = read_instruction(text, scene)
    program, free = _understood(reading, scene) if reading.names_target else (None, False)
    if program is None:
        if rng.random() < verifier.patience:
            why = "not_in_scene" if reading.foreign else ("no_object" if not reading.names_target else "no_place")
            return Answer("cannot_follow", None, _reason(verifier, rng, why, reading.foreign or ""))
        guess = scene.layout.centres[int(rng.integers(len(scene.objects)))] + rng.normal(0.0, 0.1, size=2)
        return Answer("placed", _miss(verifier, rng, _pixel(scene, guess, image_size), image_size), "")
    several = [c for c in program.clauses if any(len(slot) > 1 for slot in c.candidates)]
    rate = verifier.several_rate * (FREE_CHOICE_FACTOR if free else 1.0)
    if several and rng.random() < rate:
        kind = scene.objects[several[0].candidates[0][0]].kind
        return Answer("several_fit", None, _reason(verifier, rng, "several", kind))
    point = _placement(rng, program, scene)
    if point is None:
        return Answer("cannot_follow", None, _reason(verifier, rng, "already_there"))
    return Answer("placed", _miss(verifier, rng, _pixel(scene, point, image_size), image_size), "")


def answer_unit(
    verifier: Verifier, rng: np.random.Generator, text: str, scene: VerifyScene, image_size: tuple[int, int]
) -> Answer:
    """What ``verifier`` answers for ``text`` shown with ``scene``'s before image."""
    if verifier.kind == "good":
        return _good_answer(verifier, rng, text, scene, image_size)
    if verifier.kind == "always_cannot_follow":
        return Answer("cannot_follow", None, _reason(verifier, rng, "bad"))
    if verifier.kind == "random_click":
        u, v = rng.uniform(0.0, 1.0, size=2) * (np.array(image_size, float) - 0.1)
        return Answer("placed", (float(u), float(v)), "")
    if verifier.kind == "centre_click":
        centre = np.array(image_size, float) / 2.0
        u, v = centre + rng.normal(0.0, 0.01 * image_size[0], size=2)
        return Answer("placed", (float(u), float(v)), "")
    raise CrowdError(f"unknown verifier kind {verifier.kind!r}")


def unit_seconds(verifier: Verifier, rng: np.random.Generator, first: bool) -> float:
    """Seconds the verifier spends on one unit (the HIT's ``seconds_k``)."""
    if verifier.kind == "good":
        seconds = verifier.seconds_per_unit * rng.lognormal(0.0, 0.4) * (1.3 if first else 1.0)
        return float(np.clip(seconds, 4.0, 300.0))
    return float(rng.uniform(1.0, 5.0))


def answer_fields(k: int, answer: Answer, seconds: float) -> dict[str, str]:
    """Unit k's answer fields as the verify HIT writes them (the contract's names and formats)."""
    x, y = (f"{c:.1f}" for c in answer.click) if answer.click else ("", "")
    return {
        f"click_x_{k}": x,
        f"click_y_{k}": y,
        f"verdict_{k}": answer.verdict,
        f"reason_{k}": answer.reason,
        f"seconds_{k}": f"{seconds:.1f}",
    }


# --- the batch ---------------------------------------------------------------------------------


def _input_columns(batch_dir: Path, manifest: Mapping[str, Any]) -> list[str]:
    """The batch's input columns: batch.json's ``input_columns``, else input.csv's header."""
    if "input_columns" in manifest:
        return list(manifest["input_columns"])
    with open(batch_dir / INPUT_NAME, newline="", encoding="utf-8") as handle:
        return next(csv.reader(handle), [])


def _image_size(unit: Mapping[str, Any], scene: VerifyScene) -> tuple[int, int]:
    size = unit.get("image_size") or (scene.camera.width, scene.camera.height)
    return int(size[0]), int(size[1])


_SETTINGS = ("assignments", "assignment_duration_seconds", "auto_approval_delay_seconds", "lifetime_seconds",
             "title", "description", "keywords", "reward_usd")  # fmt: skip


def _check_manifest(batch_dir: Path, manifest: Mapping[str, Any]) -> None:
    """CrowdError naming the first field a verify batch.json lacks (what simulation reads)."""
    where = batch_dir / "batch.json"
    for key in ("batch_id", "created_at", "settings", "hits"):
        if key not in manifest:
            raise CrowdError(f"{where}: no {key!r}; is this a batch made by make-hits --kind verify?")
    missing = [key for key in _SETTINGS if key not in manifest["settings"]]
    if missing:
        raise CrowdError(f"{where}: settings lack {', '.join(missing)}")
    for n, hit in enumerate(manifest["hits"], start=1):
        for key in ("hit_id", "hit_index", "units"):
            if key not in hit:
                raise CrowdError(f"{where}: HIT {n} has no {key!r}")
        for unit in hit["units"]:
            for key in ("position", "task_id", "text"):
                if key not in unit:
                    raise CrowdError(f"{where}: a unit of HIT {hit['hit_id']} has no {key!r}")


def _eligible(pool: Sequence[Verifier], batch_id: str, hit: Mapping[str, Any]) -> list[Verifier]:
    """The verifiers who may take ``hit``: none whose hash is in its ``author_hashes`` (as the
    MTurk page checks) nor who is named as a unit's ``author_worker_id``."""
    hashes = set(hit.get("author_hashes", ()))
    authors = {u.get("author_worker_id") for u in hit["units"]}
    return [v for v in pool if v.worker_id not in authors and author_hash(batch_id, v.worker_id) not in hashes]


def simulate_verify_batch(
    batch_dir: Path,
    ws: Workspace,
    config: CrowdConfig,
    force: bool = False,
    on_hit: Callable[[int, int], None] | None = None,
) -> SimulationSummary:
    """Fill every assignment of the verify batch at ``batch_dir`` with simulated verifiers; see
    the module docstring. Arguments as ``crowd.simulate_batch``."""
    batch_dir = Path(batch_dir)
    manifest = load_manifest(batch_dir)
    if manifest.get("kind") != "verify":
        raise CrowdError(f"{batch_dir} is not a verify batch (batch.json kind is {manifest.get('kind', 'write')!r})")
    _check_manifest(batch_dir, manifest)
    settings = manifest["settings"]
    assignments = int(settings["assignments"])
    check_overwrite(batch_dir / RESULTS_NAME, force)
    columns = _input_columns(batch_dir, manifest)
    inputs = read_inputs(batch_dir, columns)
    scenes = load_verify_scenes(ws, [u["task_id"] for h in manifest["hits"] for u in h["units"]])
    pool = make_verifiers(config)
    batch_id = manifest["batch_id"]
    batch_no = int(hashlib.sha256(batch_id.encode()).hexdigest()[:8], 16)
    created = created_at(manifest)
    duration = int(settings["assignment_duration_seconds"])
    fixed = fixed_fields(manifest)
    clocks = {v.index: created + timedelta(minutes=v.arrival_minutes) for v in pool}
    done_by: dict[int, int] = {}
    rows = []
    for number, hit in enumerate(manifest["hits"], start=1):
        hit_index = int(hit["hit_index"])
        eligible = _eligible(pool, batch_id, hit)
        if len(eligible) < assignments:
            raise CrowdError(
                f"HIT {hit['hit_id']} needs {assignments} verifiers who did not write its instructions, but only "
                f"{len(eligible)} of the {config.workers} simulated workers are eligible; use more --workers"
            )
        weights = np.array([v.productivity for v in eligible])
        pick_rng = np.random.default_rng([config.seed, _PICK_STREAM, batch_no, hit_index])
        chosen = pick_rng.choice(len(eligible), size=assignments, replace=False, p=weights / weights.sum())
        for slot, pick in enumerate(chosen, start=1):
            verifier = eligible[int(pick)]
            rng = np.random.default_rng([config.seed, _ANSWER_STREAM, batch_no, hit_index, slot])
            answers: dict[str, str] = {"batch_id": batch_id, "hit_id": hit["hit_id"]}
            seconds_total = 0.0
            for unit in hit["units"]:
                scene = scenes[unit["task_id"]]
                answer = answer_unit(verifier, rng, unit["text"], scene, _image_size(unit, scene))
                seconds = unit_seconds(verifier, rng, first=unit["position"] == 1)
                seconds_total += seconds
                answers.update(answer_fields(int(unit["position"]), answer, seconds))
            first_time = verifier.index not in done_by
            if verifier.kind == "good":
                overhead = rng.uniform(10, 40) + (rng.uniform(30, 90) if first_time else 0.0)
            else:
                overhead = rng.uniform(1, 6)
            work = int(min(duration - 1, math.ceil(seconds_total + overhead)))
            accept = max(clocks[verifier.index], created) + timedelta(seconds=float(rng.exponential(40.0)) + 1.0)
            accept = accept.replace(microsecond=0)
            clocks[verifier.index] = accept + timedelta(seconds=work)
            done_by[verifier.index] = done_by.get(verifier.index, 0) + 1
            assignment_id = mturk_like_id("assignment", config.seed, batch_id, hit["hit_id"], slot)
            hit_inputs = {c: inputs[hit["hit_id"]][c] for c in columns}
            rows.append(
                assignment_row(
                    fixed, hit["hit_id"], assignment_id, verifier.worker_id, verifier.approvals, accept, work,
                    answers, hit_inputs,
                )
            )  # fmt: skip
        if on_hit:
            on_hit(number, len(manifest["hits"]))
    extra = {"batch_kind": "verify", "source_batches": list(manifest.get("source_batches", []))}
    return write_simulation(batch_dir, manifest, config, rows, columns, pool, done_by, VERIFIER_BAD_KINDS, extra)
