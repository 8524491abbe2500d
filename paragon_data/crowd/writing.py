"""Writing like a person: good instructions from the program and scene (references, relations,
paths, noise, typos), bad workers' answers, and the seconds a pair takes."""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Sequence

import numpy as np

from paragon_data.catalog import colour as palette_colour
from paragon_data.catalog import kind_synonyms
from paragon_data.crowd.personas import Persona
from paragon_data.crowd.phrases import (
    COMPASS_PHRASES,
    COMPASS_SHARE,
    CROWD_RELATION_PHRASES,
    DROPPABLE,
    FRAMES,
    GENERIC_FAST,
    IMAGE_PHRASES,
    IMAGE_WORDS_SHARE,
    NEIGHBOURS,
    OFF_TOPIC,
    PATH_SHARE,
    SPAM_WORDS,
    STEPS,
    THEN,
    TOUCH_PHRASES,
    TOUCH_SHARE,
    VAGUE_RELATIONS,
    VERBS,
)
from paragon_data.crowd.scenes import CrowdError, SceneObject, TaskScene
from paragon_data.instructions import (
    copies_of,
    describe,
    indefinite_article,
    join_phrases,
    plural,
)
from paragon_data.programs import Clause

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
            return f"{_pick(rng, STEPS)} {phrase} {reference}"
        return f"{phrase} {reference}, {_pick(rng, THEN).format(ref=reference)}"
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
    neighbours = NEIGHBOURS.get(word[i].lower(), "")
    return word[:i] + (_pick(rng, neighbours) if neighbours else word[i]) + word[i + 1 :]


def add_noise(text: str, persona: Persona, rng: np.random.Generator, question: bool = False) -> str:
    """Dropped small words, typos, casing and the ending punctuation of this worker."""
    words = []
    for word in text.split(" "):
        if not word:
            continue
        if word.lower() in DROPPABLE and len(words) > 1 and rng.random() < persona.drop_rate:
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
        frame = _pick(rng, FRAMES[style])
        if frame.startswith("{where}") and len(wheres) > 1:
            frame = "{verb} {target} {where}"
        text = frame.format(verb=_pick(rng, VERBS), target=target, where=where)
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
            word = _pick(rng, SPAM_WORDS)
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
        return _pick(rng, OFF_TOPIC)
    if kind == "too_fast":
        target_kind = scene.objects[scene.program.target].kind
        if rng.random() < 0.6:
            quick = Persona(**{**asdict(persona), "style": "terse", "clause_drop": 1.0, "typo_rate": 0.05})
            return good_instruction(scene, quick, rng, min_chars=0)
        other = _pick(rng, [o.kind for o in scene.objects if o.kind != target_kind] or [target_kind])
        return _pick(rng, GENERIC_FAST).format(target=f"the {target_kind}", other=other)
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
