"""Where a template instruction words each reference and its relation, as token masks.

The generator's grammar (``paragon_data.instructions``) names a reference with the fewest words
that pick it out (``describe``: "silver mug", or "silver mugs" when it is ambiguous) and puts
the clause's relation words just before it ("to the left of the silver mug"). Both are found
again here in the parsed text, so the phrase supervision term (``paragon.losses.phrase_nll``,
docs/model.md, "Phrase supervision") can tell the slot matched to a reference which words are
its object phrase and which its relation phrase.

Per reference r (in ``paragon.batches.reference_targets``' order: clause by clause, candidates in
order):

- its object words: the tokens of the first occurrence of its description, singular or plural,
  that is not the moved object's own description and not inside a longer description ("block"
  in "jenga block");
- its relation words: the tokens of ``RELATION_WORDS`` between the nearest description that
  ends before the clause's first reference (the moved object's, or another reference's; the
  start of the sentence when there is none) and that reference. Both references of "between
  A and B" get the words before A.

A reference whose description is not in the text (an instruction written by a person, a
description the scene does not allow) gets empty masks, and the term skips it.
"""

from __future__ import annotations

import re
from functools import lru_cache
from typing import Sequence

import numpy as np
import torch

from paragon.parsing import Parse
from paragon_data.model_interface import RELATION_PHRASES, ObjectWords, Program, copies_of, describe

# The words of the relation phrasings that say where ("left", "front", "beside"), not the
# function words around them ("to the ... of").
FUNCTION_WORDS = frozenset({"to", "the", "of", "on", "at", "in", "and"})
RELATION_WORDS = (
    frozenset(word for phrases in RELATION_PHRASES.values() for phrase in phrases for word in phrase.split())
    - FUNCTION_WORDS
)

Span = tuple[int, int]  # characters [start, end) of the text


def _occurrences(text: str, phrase: str) -> list[Span]:
    """Character spans of ``phrase`` as whole words in ``text`` (both lower case)."""
    return [m.span() for m in re.finditer(rf"\b{re.escape(phrase)}\b", text)]


def _description_spans(text: str, objects: Sequence[ObjectWords], members: Sequence[int]) -> list[Span]:
    """Where the description of ``members`` occurs, singular or plural, in text order."""
    try:
        description = describe(objects, members)
    except ValueError:
        return []
    spans = _occurrences(text, description.singular.lower()) + _occurrences(text, description.plural.lower())
    return sorted(set(spans))


def _overlaps(a: Span, b: Span) -> bool:
    return a[0] < b[1] and b[0] < a[1]


def _tokens_within(parse: Parse, span: Span) -> list[int]:
    """Indices of the tokens that overlap the character span."""
    return [
        i
        for i, (start, token) in enumerate(zip(parse.offsets, parse.tokens))
        if _overlaps((start, start + len(token)), span)
    ]


def reference_spans(
    text: str, objects: Sequence[ObjectWords], program: Program
) -> list[tuple[Span | None, Span | None]]:
    """(object phrase, relation gap) character spans of each reference, None where not found.

    The relation gap is the stretch of text in which the clause's relation words stand. An
    occurrence inside a longer description ("block" in "jenga block") is not one.
    """
    text = text.lower()
    slots = [candidates for clause in program.clauses for candidates in clause.candidates]
    occurrences = [
        _description_spans(text, objects, members) for members in (copies_of(objects, program.target), *slots)
    ]
    every = {span for spans in occurrences for span in spans}
    inside = {s for s in every if any(o != s and o[0] <= s[0] and s[1] <= o[1] for o in every)}
    target = [s for s in occurrences[0] if s not in inside][:1]
    spans = iter(
        next((s for s in options if s not in inside and not any(_overlaps(s, t) for t in target)), None)
        for options in occurrences[1:]
    )
    found = [[next(spans) for _ in clause.candidates] for clause in program.clauses]
    named = target + [s for clause_spans in found for s in clause_spans if s is not None]
    result: list[tuple[Span | None, Span | None]] = []
    for clause_spans in found:
        first = clause_spans[0]
        gap = None
        if first is not None:
            before = [end for _, end in named if end <= first[0]]
            gap = (max(before, default=0), first[0])
        result += [(span, gap) for span in clause_spans]
    return result


def phrase_masks(parse: Parse, objects: Sequence[ObjectWords], program: Program) -> tuple[np.ndarray, np.ndarray]:
    """``(R, n)`` bool masks of each reference's object words and relation words (module doc)."""
    spans = reference_spans(parse.text, objects, program)
    words = np.zeros((len(spans), len(parse)), dtype=bool)
    relation = np.zeros_like(words)
    lowered = [token.lower() for token in parse.tokens]
    for r, (span, gap) in enumerate(spans):
        if span is not None:
            words[r, _tokens_within(parse, span)] = True
        if gap is not None:
            relation[r, [i for i in _tokens_within(parse, gap) if lowered[i] in RELATION_WORDS]] = True
    return words, relation


@lru_cache(maxsize=1 << 16)
def _example_masks(parse: Parse, objects: tuple[ObjectWords, ...], program: str) -> tuple[np.ndarray, np.ndarray]:
    """:func:`phrase_masks` of one example, kept: every epoch collates the same examples again
    (about 11 ms a batch of 32 otherwise, 40% of ``collate``). Keyed by the values themselves,
    so a new parse of the same example is a new entry, never a stale one."""
    return phrase_masks(parse, objects, Program.from_json(program))


def phrase_targets(
    examples: Sequence[tuple[Parse, tuple[ObjectWords, ...], str] | None], R: int, L: int
) -> dict[str, torch.Tensor]:
    """The batch keys of the phrase supervision term from (parse, objects, program JSON) per
    example: ``ref_words`` and ``rel_words`` (B, R, L) bool, empty past an example's references
    and tokens, and all empty for an example given as None (text not in the grammar's words)."""
    ref_words = torch.zeros(len(examples), R, L, dtype=torch.bool)
    rel_words = torch.zeros_like(ref_words)
    for b, example in enumerate(examples):
        if example is None:
            continue
        parse, objects, program = example
        words, relation = _example_masks(parse, objects, program)
        ref_words[b, : len(words), : len(parse)] = torch.from_numpy(words)
        rel_words[b, : len(words), : len(parse)] = torch.from_numpy(relation)
    return {"ref_words": ref_words, "rel_words": rel_words}
