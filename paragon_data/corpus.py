"""Real crowd-written instructions put onto our pairs, for measuring QC and the simulated crowd.

The development corpus (``shared/corpora/bisk-train-instructions.jsonl``, README beside it) holds
block-moving instructions that MTurk workers wrote for boards whose blocks carry brand logos
("the Coca Cola block") or digits ("block 6"). Its licence is unstated: it is read at run time
from where it lies and never copied into the project.

``adapt`` puts one real text onto one of our pairs by swapping only the object names: the moved
block becomes the pair's target ("the white jenga block"), the block it ends up nearest becomes
the pair's reference, any other block named becomes another object of the scene. Everything
else (the wording, typos, casing, punctuation) is left as the person wrote it, so the adapted
text is genuine human work about our pair.

``DIRECTIONS`` maps the corpus's ``direction_from_nearest`` (board axes: +z "above" is farther
from a viewer in front of the table) to our relations, so a gold unit can get a text that
describes its relation.
"""

from __future__ import annotations

import difflib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from paragon_data.lexicon import dictionary_words

#: The corpus's direction of the moved block from its nearest block, as our relation.
DIRECTIONS: dict[str, str] = {
    "left": "left",
    "right": "right",
    "above": "behind",
    "below": "front",
    "above-left": "behind-left",
    "above-right": "behind-right",
    "below-left": "front-left",
    "below-right": "front-right",
}

# Words the corpus puts before or after a block's name ("block 6", "the Pepsi box", "number 3").
_HEAD = r"(?:blocks?|box(?:es)?|cubes?|squares?|pieces?|logos?)"
# A bare number is a block's name unless a unit follows it ("1 space", "2 block widths").
_UNITS = (
    r"spaces?|blocks?\s+(?:width|length|space|over|down|up|left|right)s?|columns?|rows?|inch(?:es)?|units?|"
    r"squares?|steps?|times?|cubes?\s+(?:width|length)s?|widths?|lengths?|block-widths?|%|percent|and\s+a\s+half"
)
_ALIASES = {"coke": "coca cola"}
# "block 111" on a board of blocks 1-20: a number after "block" that names no block, unless a
# unit follows it ("block 2 spaces").
_UNKNOWN_NUMBER = rf"(?:the\s+)?\b{_HEAD}\s+(?:(?:number|no\.?|#)\s*)?(?<![\w.])\d+(?![\w%]|\.\d)(?!\s*(?:{_UNITS})\b)"
_NUMBER_WORDS = (
    "zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten", "eleven", "twelve",
    "thirteen", "fourteen", "fifteen", "sixteen", "seventeen", "eighteen", "nineteen", "twenty",
)  # fmt: skip


@dataclass(frozen=True)
class CorpusText:
    """One real instruction of the corpus.

    Attributes:
        id: the corpus's id of the text.
        text: verbatim, typos kept.
        worker: the salted hash of the writer's WorkerId (stable per person).
        decoration: ``logo`` (blocks named by brand) or ``digit`` (by number).
        moved: the name of the block the text moves.
        nearest: the block it ends nearest.
        relation: our relation for its direction from ``nearest`` (``DIRECTIONS``), or None.
    """

    id: str
    text: str
    worker: str
    decoration: str
    moved: str
    nearest: str
    relation: str | None


def read_corpus(path: Path) -> list[CorpusText]:
    """Every line of a corpus file in the format of the README beside it.

    Raises:
        ValueError: a line that is not a JSON object with the corpus's fields (its line number said).
    """
    out = []
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                out.append(
                    CorpusText(
                        id=str(row["id"]),
                        text=str(row["text"]),
                        worker=str(row["worker"]),
                        decoration=str(row["decoration"]),
                        moved=str(row["moved_block"]),
                        nearest=str(row["nearest_block_after"]),
                        relation=DIRECTIONS.get(str(row["direction_from_nearest"])),
                    )
                )
            except (ValueError, KeyError, TypeError) as error:
                raise ValueError(f"{path}:{number}: not a corpus line ({error})") from error
    return out


def block_names(texts: Sequence[CorpusText]) -> dict[str, list[str]]:
    """Every block name of each decoration, as the corpus's own fields give them."""
    names: dict[str, set[str]] = {}
    for t in texts:
        names.setdefault(t.decoration, set()).update((t.moved, t.nearest))
    return {d: sorted(n, key=lambda s: (-len(s), s)) for d, n in names.items()}


def _name_regex(name: str, decoration: str, bare: bool) -> str:
    """A regex for one block's name as people write it, with the words around it.

    Logos: the words of the brand joined by nothing, spaces or hyphens, an optional possessive,
    or only the first or last word of a two-word brand ("Mercedes", "Artois"; a misspelt first
    word goes with it: "Stellois Artois"). Digits: the
    number after "block"/"number", or (``bare``) alone when no unit word follows.
    """
    if decoration == "digit":
        before = rf"(?:(?:the\s+)?{_HEAD}\s+(?:(?:number|no\.?|#)\s*)?|(?:the\s+)?(?:number|no\.?|#)\s*)"
        after = rf"(?:\s+{_HEAD}(?!\s+(?:width|length)))?"
        number = rf"(?<![\w.]){re.escape(name)}(?:'?s\b)?(?![\w%]|\.\d)"
        spelled = _NUMBER_WORDS[int(name)] if name.isdigit() and int(name) < len(_NUMBER_WORDS) else name
        core = rf"{before}(?:{number}|\b{spelled}\b){after}|\bthe\s+{number}(?:\s+{_HEAD}\b)?"
        if bare:
            core = rf"(?:{core}|(?:the\s+)?(?:{number}|\b{spelled}\b)(?!\s*(?:{_UNITS})\b){after})"
        return core
    words = [re.escape(w).replace("s", "'?s", 1) if w == "mcdonalds" else re.escape(w) for w in name.split()]
    full = r"[\s\-]*".join(words)
    parts = [w for w in (words[0], words[-1]) if len(words) > 1 and len(w) > 3 and w != "king"]
    brand = "(?:" + "|".join([full, *parts]) + ")" if parts else full
    return rf"(?:the\s+)?(?:{_HEAD}\s+)?\b{brand}\b(?:'s)?(?:\s+{_HEAD}\b)?"


def _respell(text: str, names: Sequence[str]) -> str:
    """``text`` with misspelt brand words spelt as the corpus's names ("Mercedez" -> "mercedes",
    "Coke" -> "coca cola"), so that ``adapt`` finds them: a word of 4+ letters that is no other
    name's word and is at least 80% similar (difflib's ratio) to one."""
    words = sorted({w for n in names for w in n.split() if len(w) >= 3 and not w.isdigit()})
    if not words:
        return text

    def fix(match: re.Match) -> str:
        word, head = match.group(1), match.group(2)
        lower = word.lower()
        if lower in _ALIASES and any(_ALIASES[lower] == n for n in names):
            return _ALIASES[lower] + head
        if lower in words:
            return word + head
        best = max(words, key=lambda w: difflib.SequenceMatcher(None, lower, w).ratio())
        # before "block"/"logo" a word that is no English word can only be a name
        known = head.strip() and lower not in dictionary_words()
        close = difflib.SequenceMatcher(None, lower, best).ratio() >= 0.8
        return best + head if close or known else word + head

    text = re.sub(rf"\b([A-Za-z]{{3,}})(\s+{_HEAD}\b|)", fix, text)
    # a misspelt first word of a two-word name before its right last word ("Stellois Artois")
    for first, last in (n.split() for n in names if len(n.split()) == 2):

        def first_word(match: re.Match, first: str = first) -> str:
            word = match.group(1)
            return match.group(0) if word.lower() in dictionary_words() else first + match.group(0)[len(word) :]

        text = re.sub(rf"\b([A-Za-z]+)\s+{last}\b", first_word, text, flags=re.IGNORECASE)
    return text


def adapt(item: CorpusText, names: Sequence[str], target: str, reference: str, others: Sequence[str]) -> str:
    """``item``'s text with the blocks named as our objects (see the module docstring).

    Args:
        item: the real text.
        names: every block name of the item's decoration (``block_names``).
        target: the noun phrase of the pair's target, with its article ("the white jenga block").
        reference: the noun phrase of the pair's reference.
        others: noun phrases of other objects of the scene, for any other block the text names
            (dealt in turn; the reference again when there are none).
    """
    spare = list(others) or [reference]
    source = _respell(item.text, names) if item.decoration == "logo" else item.text
    given: dict[str, str] = {item.moved: target, item.nearest: reference}
    order = [item.moved, item.nearest] + [n for n in names if n not in (item.moved, item.nearest)]
    patterns = [
        (n, re.compile(_name_regex(n, item.decoration, bare=n in given), re.IGNORECASE)) for n in dict.fromkeys(order)
    ]
    if item.decoration == "digit":  # a mistyped number is still a block ("above block 111"): another object
        patterns.append((None, re.compile(_UNKNOWN_NUMBER, re.IGNORECASE)))
    spans: list[tuple[int, int, str]] = []
    taken = [False] * len(source)
    for key, pattern in patterns:
        for match in pattern.finditer(source):
            if any(taken[match.start() : match.end()]):
                continue
            name = key if key is not None else match.group(0).lower()
            if name not in given:
                given[name] = spare[len(given) % len(spare)]
            phrase = given[name] + ("'s" if match.group(0).lower().endswith("'s") else "")
            spans.append((match.start(), match.end(), phrase))
            taken[match.start() : match.end()] = [True] * (match.end() - match.start())
    text = source
    for start, end, phrase in sorted(spans, reverse=True):
        if start == 0 or re.search(r"[.!?]\s*$", text[:start]):
            phrase = phrase[:1].upper() + phrase[1:]
        text = text[:start] + phrase + text[end:]
    return text


def relation_of(item: CorpusText, names: Sequence[str]) -> str | None:
    """The relation ``item``'s text states to the block it ends nearest, as ours, or None.

    The corpus's direction (``item.relation``) is measured from the nearest block in the final
    state, whatever the text says; a text that places the block against another one ("left of
    block 3" where block 9 ends nearest) states nothing about the nearest block, and on a pair
    of that direction it would look wrong. So the direction
    counts only when the text names the nearest block (``adapt`` swaps it for the reference).
    """
    marker = "\x00reference\x00"
    return item.relation if marker in adapt(item, names, "\x00target\x00", marker, ["\x00other\x00"]) else None


def corpus_path(root: Path) -> Path:
    """Where the development corpus lies for a checkout at ``root`` (``../shared/corpora``)."""
    return Path(root).resolve().parent / "shared" / "corpora" / "bisk-train-instructions.jsonl"


def worker_half(worker: str) -> str:
    """``dev`` or ``test``: a fixed, worker-disjoint halving of the corpus (by the worker's hash),
    so thresholds tuned on one half are measured on the other."""
    return "dev" if int(worker[-4:], 16) % 2 == 0 else "test"
