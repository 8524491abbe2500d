"""Template instructions: one English sentence for a placement program.

A small grammar turns a scene's objects and a ``programs.Program`` into an imperative sentence
such as "Put the mug to the left of the bowl and behind the red plate." Every sentence it makes
has the source "template" (the caller stores that beside the text).

Pieces, each a module-level table so that other code (a simulated crowd, QC) can reuse them:

* ``RELATION_PHRASES``: the ways of saying each relation, as words that precede the reference
  ("to the left of" + "the bowl"). "between" takes two references joined by "and".
* ``VERBS``: single placement verbs ("put", "place", ...), usable in every frame.
* ``TWO_STEP_VERBS``: pick-and-place phrases ("pick up {target} and put it").
* ``SO_THAT_PHRASES``, ``ALSO_PHRASES``: the links of the "so that it is ..." and
  "..., keeping it ..." frames.
* ``AMBIGUOUS_FORMS``: how a reference matching several identical objects is worded.

Referring expressions carry only the attributes needed to tell an object apart: "the mug" when
it is the only mug, "the silver mug" when other mugs exist but no other silver one, "the small
red block" when size is needed too. Identical copies (same kind, colour and size) cannot be told
apart by words, so a reference slot whose clause lists several candidates is worded as
ambiguous ("a silver mug", "one of the silver mugs"), never with "the". The target is always
described definitely; a target with identical copies is an error.

Every choice is drawn from the ``numpy`` generator passed in, so the same generator state gives
the same sentence.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from paragon_data.programs import Clause, Program
from paragon_data.relations import RELATIONS

SOURCE = "template"

# Words that precede the reference expression; for "between": "<phrase> A and B".
RELATION_PHRASES: dict[str, tuple[str, ...]] = {
    "left": ("to the left of", "left of", "on the left side of"),
    "right": ("to the right of", "right of", "on the right side of"),
    "front": ("in front of",),
    "behind": ("behind", "at the back of", "on the far side of"),
    "front-left": (
        "in front of and to the left of",
        "to the front left of",
        "in front and to the left of",
        "to the left of and in front of",
    ),
    "front-right": (
        "in front of and to the right of",
        "to the front right of",
        "in front and to the right of",
        "to the right of and in front of",
    ),
    "behind-left": (
        "behind and to the left of",
        "to the back left of",
        "behind and left of",
        "to the left of and behind",
    ),
    "behind-right": (
        "behind and to the right of",
        "to the back right of",
        "behind and right of",
        "to the right of and behind",
    ),
    "near": ("near", "next to", "close to", "beside"),
    "between": ("between", "in between"),
}
assert set(RELATION_PHRASES) == set(RELATIONS), "every relation needs phrasings"

# Imperative placement verbs: "<verb> the mug <where>" and "<where>, <verb> the mug".
VERBS: tuple[str, ...] = ("put", "place", "move", "set", "position")

# Pick-and-place phrases: "<phrase with the target> <where>".
TWO_STEP_VERBS: tuple[str, ...] = (
    "pick up {target} and put it",
    "pick up {target} and place it",
    "grab {target} and place it",
    "grab {target} and put it",
    "take {target} and set it",
    "take {target} and put it",
)

# "<verb> the mug <link> <where>".
SO_THAT_PHRASES: tuple[str, ...] = ("so that it is", "so it is", "so that it ends up")

# "<verb> the mug <first where>, <link> <other wheres>" (compositions only).
ALSO_PHRASES: tuple[str, ...] = ("keeping it", "making sure it is also", "so that it is also")

# A reference that matches several identical objects; {one}/{many} are the singular/plural
# noun phrase without article, {count} the number of copies in words.
AMBIGUOUS_FORMS: tuple[str, ...] = ("{a} {one}", "one of the {many}", "any of the {many}")
AMBIGUOUS_FORMS_FOR_TWO: tuple[str, ...] = ("either of the {many}", "one of the two {many}")

# Probability of a leading "Please" on frames that start with a verb.
PLEASE_PROBABILITY = 0.15

_NUMBER_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")
_IRREGULAR_PLURALS = {"knife": "knives", "leaf": "leaves", "shelf": "shelves", "mouse": "mice", "die": "dice"}
_INVARIANT_PLURALS = ("scissors", "pliers", "glasses", "tongs", "headphones")


class ObjectLike(Protocol):
    """What this module reads from a ``catalog.ObjectSpec``."""

    @property
    def catalog_id(self) -> str: ...
    @property
    def kind(self) -> str: ...
    @property
    def colour(self) -> str: ...
    @property
    def size(self) -> str: ...


@dataclass(frozen=True)
class ObjectWords:
    """An ``ObjectLike`` as the ``objects`` table stores it: for code that reads a scene back
    from the workspace instead of from the catalog (the simulated crowd, the phrase targets)."""

    catalog_id: str
    kind: str
    colour: str
    size: str


@dataclass(frozen=True)
class Description:
    """The words naming a set of objects, without article.

    Attributes:
        singular: e.g. "small red block".
        plural: e.g. "small red blocks".
        matches: every object index these words describe.
    """

    singular: str
    plural: str
    matches: tuple[int, ...]


# --- words -----------------------------------------------------------------------------------


def _clean(word: str) -> str:
    return " ".join(str(word).replace("_", " ").split())


def plural(noun: str) -> str:
    """English plural of a (possibly multi-word) noun: "mug" -> "mugs", "can of soup" -> "cans of soup"."""
    noun = _clean(noun)
    if " of " in noun:
        head, tail = noun.split(" of ", 1)
        return f"{plural(head)} of {tail}"
    words = noun.split(" ")
    last = words[-1]
    lower = last.lower()
    if lower in _IRREGULAR_PLURALS:
        last = _IRREGULAR_PLURALS[lower]
    elif lower in _INVARIANT_PLURALS:
        pass
    elif lower.endswith(("s", "x", "z", "ch", "sh")):
        last += "es"
    elif lower.endswith("y") and len(lower) > 1 and lower[-2] not in "aeiou":
        last = last[:-1] + "ies"
    else:
        last += "s"
    return " ".join(words[:-1] + [last])


def indefinite_article(phrase: str) -> str:
    """The article "a" or "an" for the phrase that follows it (by spelling, with common exceptions)."""
    word = phrase.lower()
    if word.startswith(("uni", "use", "usu", "eu", "one")):
        return "a"
    return "an" if word[:1] in ("a", "e", "i", "o", "u") else "a"


def join_phrases(phrases: Sequence[str], oxford_comma: bool = False) -> str:
    """Join phrases as "A", "A and B", or "A, B and C" (with ``oxford_comma``: "A, B, and C").

    A comma always comes before the last "and" when a phrase holds an "and" of its own
    ("between the cup and the bowl, and behind the plate"), so the coordination stays readable.
    """
    phrases = list(phrases)
    if len(phrases) <= 1:
        return "".join(phrases)
    forced = any(" and " in p for p in phrases)
    comma = "," if forced or (oxford_comma and len(phrases) > 2) else ""
    return f"{', '.join(phrases[:-1])}{comma} and {phrases[-1]}"


def _capitalise(text: str) -> str:
    return text[:1].upper() + text[1:]


def _pick(rng: np.random.Generator, options: Sequence[str]) -> str:
    return options[int(rng.integers(len(options)))]


# --- referring expressions -------------------------------------------------------------------

# Attribute sets tried in order, fewest words first; the phrase orders them size, colour, kind.
_ATTRIBUTE_SETS: tuple[tuple[str, ...], ...] = ((), ("colour",), ("size", "colour"))


def _matches(objects: Sequence[ObjectLike], index: int, attributes: tuple[str, ...]) -> tuple[int, ...]:
    """Every object that "kind + attributes of objects[index]" describes."""
    ref = objects[index]
    keys = ("kind",) + attributes
    return tuple(i for i, o in enumerate(objects) if all(getattr(o, k) == getattr(ref, k) for k in keys))


def _words(obj: ObjectLike, attributes: tuple[str, ...]) -> tuple[str, str]:
    kind = _clean(obj.kind)
    modifiers = [_clean(getattr(obj, a)) for a in ("size", "colour") if a in attributes]
    modifiers = [m for m in modifiers if m]
    prefix = " ".join(modifiers)
    singular = f"{prefix} {kind}".strip()
    return singular, f"{prefix} {plural(kind)}".strip()


def describe(objects: Sequence[ObjectLike], members: Sequence[int]) -> Description:
    """The fewest words that describe exactly ``members`` (one object, or identical copies).

    Raises:
        ValueError: no combination of kind, colour and size picks out exactly those objects
            (e.g. one of two identical copies, or objects of different kinds).
    """
    wanted = tuple(sorted(set(int(m) for m in members)))
    if not wanted:
        raise ValueError("cannot describe an empty set of objects")
    first = wanted[0]
    for attributes in _ATTRIBUTE_SETS:
        if any(a and not _clean(getattr(objects[first], a)) for a in attributes):
            continue  # an attribute with no value gives no words
        if _matches(objects, first, attributes) == wanted:
            singular, many = _words(objects[first], attributes)
            return Description(singular=singular, plural=many, matches=wanted)
    names = ", ".join(f"{i}:{objects[i].catalog_id}" for i in wanted)
    raise ValueError(f"objects [{names}] cannot be described apart from the rest of the scene by kind, colour and size")


def copies_of(objects: Sequence[ObjectLike], index: int) -> tuple[int, ...]:
    """``index`` and every object indistinguishable from it (same catalog entry, or same words)."""
    ref = objects[index]
    return tuple(
        i
        for i, o in enumerate(objects)
        if o.catalog_id == ref.catalog_id or (o.kind, o.colour, o.size) == (ref.kind, ref.colour, ref.size)
    )


def _ambiguous(description: Description, rng: np.random.Generator | None) -> str:
    """Wording for a reference that several identical objects match; never with "the" alone."""
    forms = AMBIGUOUS_FORMS + (AMBIGUOUS_FORMS_FOR_TWO if len(description.matches) == 2 else ())
    form = forms[0] if rng is None else _pick(rng, forms)
    return form.format(a=indefinite_article(description.singular), one=description.singular, many=description.plural)


def referring_expression(objects: Sequence[ObjectLike], index: int, definite: bool = True) -> str:
    """A noun phrase naming ``objects[index]`` with only the attributes needed.

    "the mug" when it is the only mug; "the silver mug" when it is the only silver one among
    several mugs; "the small red block" when size is needed too. An object with identical copies
    cannot be singled out, so it gets the indefinite "a silver mug" whatever ``definite`` says;
    ``definite=False`` asks for the indefinite article even for a unique object ("a mug").
    """
    description = describe(objects, copies_of(objects, index))
    if definite and len(description.matches) == 1:
        return f"the {description.singular}"
    return f"{indefinite_article(description.singular)} {description.singular}"


def reference_expression(
    objects: Sequence[ObjectLike], candidates: Sequence[int], rng: np.random.Generator | None = None
) -> str:
    """A noun phrase for one reference slot of a clause, from its candidate objects.

    One candidate: definite ("the bowl"). Several (identical copies): ambiguous, drawn from
    ``AMBIGUOUS_FORMS`` ("a silver mug", "one of the silver mugs").
    """
    description = describe(objects, candidates)
    if len(description.matches) == 1:
        return f"the {description.singular}"
    return _ambiguous(description, rng)


def target_expression(objects: Sequence[ObjectLike], index: int) -> str:
    """The definite noun phrase for the object to move; it must be unique in the scene."""
    copies = copies_of(objects, index)
    if len(copies) > 1:
        raise ValueError(f"target {index} ({objects[index].catalog_id}) has identical copies {copies}: not unique")
    return referring_expression(objects, index, definite=True)


# --- clauses and sentences -------------------------------------------------------------------


def _between_references(objects: Sequence[ObjectLike], clause: Clause, rng: np.random.Generator) -> str:
    """The references of a "between" clause: "A and B", or "the two silver mugs" when both slots are copies."""
    first, second = (tuple(sorted(set(s))) for s in clause.candidates)
    if first == second and len(first) > 1:
        description = describe(objects, first)
        if len(first) == 2:  # both copies are used: the pair itself is not ambiguous
            return f"the two {description.plural}"
        return f"two of the {description.plural}"
    return f"{reference_expression(objects, first, rng)} and {reference_expression(objects, second, rng)}"


def clause_phrase(objects: Sequence[ObjectLike], clause: Clause, rng: np.random.Generator) -> str:
    """Where a clause puts the target: "to the left of the bowl", "between the cup and a plate"."""
    phrase = _pick(rng, RELATION_PHRASES[clause.relation])
    if clause.relation == "between":
        return f"{phrase} {_between_references(objects, clause, rng)}"
    return f"{phrase} {reference_expression(objects, clause.candidates[0], rng)}"


def _verb_first(target: str, wheres: list[str], rng: np.random.Generator, oxford: bool) -> str:
    """Verb first: "Put the mug to the left of the bowl and behind the plate."."""
    return f"{_pick(rng, VERBS)} {target} {join_phrases(wheres, oxford)}"


def _two_step(target: str, wheres: list[str], rng: np.random.Generator, oxford: bool) -> str:
    """Pick and place: "Pick up the mug and put it to the left of the bowl."."""
    return f"{_pick(rng, TWO_STEP_VERBS).format(target=target)} {join_phrases(wheres, oxford)}"


def _relation_first(target: str, wheres: list[str], rng: np.random.Generator, oxford: bool) -> str:
    """Relation first: "To the left of the bowl and behind the plate, place the mug."."""
    return f"{join_phrases(wheres, oxford)}, {_pick(rng, VERBS)} {target}"


def _so_that(target: str, wheres: list[str], rng: np.random.Generator, oxford: bool) -> str:
    """Result clause: "Move the mug so that it is to the left of the bowl."."""
    verb = _pick(rng, tuple(v for v in VERBS if v != "set"))
    return f"{verb} {target} {_pick(rng, SO_THAT_PHRASES)} {join_phrases(wheres, oxford)}"


def _also(target: str, wheres: list[str], rng: np.random.Generator, oxford: bool) -> str:
    """One clause, then the rest: "Put the mug left of the bowl, keeping it behind the plate." (2-3 clauses)."""
    return f"{_pick(rng, VERBS)} {target} {wheres[0]}, {_pick(rng, ALSO_PHRASES)} {join_phrases(wheres[1:], oxford)}"


# (frame, may start with "Please", needs at least two clauses)
_FRAMES = (
    (_verb_first, True, False),
    (_two_step, True, False),
    (_relation_first, False, False),
    (_so_that, True, False),
    (_also, True, True),
)


def synthesize(objects: Sequence[ObjectLike], program: Program, rng: np.random.Generator) -> str:
    """One English instruction for ``program`` in the scene ``objects``.

    Draws the clause order, each clause's phrasing and reference wording, the sentence frame
    (verb first, pick-and-place, relation first, "so that", "..., keeping it ...") and the verb
    from ``rng``. The result starts with a capital letter and ends with a period.

    Raises:
        ValueError: the target has identical copies, or a clause's candidates are not exactly
            the objects some description picks out.
    """
    target = target_expression(objects, program.target)
    order = rng.permutation(len(program.clauses))
    wheres = [clause_phrase(objects, program.clauses[int(i)], rng) for i in order]
    frames = [f for f in _FRAMES if len(wheres) >= 2 or not f[2]]
    frame, may_please, _ = frames[int(rng.integers(len(frames)))]
    oxford = bool(rng.random() < 0.5)
    text = frame(target, wheres, rng, oxford)
    if may_please and rng.random() < PLEASE_PROBABILITY:
        text = f"please {text}"
    return _capitalise(text) + "."
