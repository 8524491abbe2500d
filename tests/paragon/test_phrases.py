"""paragon.phrases: each reference's words and its relation's words found in template sentences."""

from __future__ import annotations

import numpy as np
import pytest

from paragon.parsing import parse
from paragon.phrases import phrase_masks, phrase_targets
from paragon_data.instructions import ObjectWords, synthesize
from paragon_data.programs import Clause, Program

SCENE = (
    ObjectWords("mug-red-m", "mug", "red", "medium"),
    ObjectWords("mug-silver-m", "mug", "silver", "medium"),
    ObjectWords("bowl-blue-m", "bowl", "blue", "medium"),
    ObjectWords("plate-white-m", "plate", "white", "medium"),
    ObjectWords("plate-white-m", "plate", "white", "medium"),  # an identical copy: ambiguous
)


def clause(relation: str, *slots: tuple[int, ...]) -> Clause:
    return Clause(relation=relation, refs=tuple(s[0] for s in slots), candidates=tuple(slots))


def words_of(nlp, text: str, program: Program) -> list[tuple[list[str], list[str]]]:
    p = parse(text, nlp)
    objects, relations = phrase_masks(p, SCENE, program)
    return [
        ([p.tokens[i] for i in np.nonzero(o)[0]], [p.tokens[i] for i in np.nonzero(r)[0]])
        for o, r in zip(objects, relations)
    ]


def test_each_reference_gets_its_own_noun_and_relation_words(nlp):
    program = Program(target=0, clauses=(clause("left", (2,)), clause("behind", (1,))))
    found = words_of(nlp, "Put the red mug to the left of the bowl and behind the silver mug.", program)
    assert found == [(["bowl"], ["left"]), (["silver", "mug"], ["behind"])]


def test_relation_first_sentences_and_the_moved_objects_words_are_told_apart(nlp):
    program = Program(target=0, clauses=(clause("front", (2,)), clause("right", (1,))))
    found = words_of(nlp, "In front of the bowl and right of the silver mug, place the red mug.", program)
    assert found == [(["bowl"], ["front"]), (["silver", "mug"], ["right"])]


def test_between_gives_both_references_the_clause_words_and_ambiguity_the_plural(nlp):
    program = Program(target=0, clauses=(clause("between", (2,), (3, 4)),))
    found = words_of(nlp, "Move the red mug between the bowl and one of the plates.", program)
    assert found == [(["bowl"], ["between"]), (["plates"], ["between"])]


def test_a_description_inside_a_longer_one_is_not_its_occurrence(nlp):
    scene = (
        ObjectWords("block-red-m", "block", "red", "medium"),
        ObjectWords("jenga-m", "jenga block", "brown", "medium"),
        ObjectWords("cup-blue-m", "cup", "blue", "medium"),
    )
    program = Program(target=2, clauses=(clause("front-right", (1,)), clause("near", (0,))))
    p = parse("In front and to the right of the jenga block, and beside the block, position the cup.", nlp)
    objects, relations = phrase_masks(p, scene, program)
    words = [
        ([p.tokens[i] for i in np.nonzero(o)[0]], [p.tokens[i] for i in np.nonzero(r)[0]])
        for o, r in zip(objects, relations)
    ]
    assert words == [(["jenga", "block"], ["front", "right"]), (["block"], ["beside"])]
    assert np.nonzero(objects[1])[0].tolist() == [14]  # the second "block", not the one in "jenga block"


def test_a_sentence_without_the_descriptions_gives_empty_masks(nlp):
    program = Program(target=0, clauses=(clause("left", (2,)),))
    assert words_of(nlp, "Shove the cup over there, next to the dish.", program) == [([], [])]


@pytest.mark.parametrize("seed", range(40))
def test_every_generated_sentence_is_found_whole(nlp, seed):
    """Whatever frame, phrasing and order the grammar draws, every reference has words and
    relation words, and no token is both a reference's word and a relation word."""
    rng = np.random.default_rng(seed)
    clauses = [clause("left", (2,)), clause("behind", (1,)), clause("near", (3, 4))]
    program = Program(target=0, clauses=tuple(clauses[: 1 + seed % 3]))
    text = synthesize(SCENE, program, rng)
    p = parse(text, nlp)
    objects, relations = phrase_masks(p, SCENE, program)
    assert objects.any(axis=1).all() and relations.any(axis=1).all(), text
    assert not (objects & relations).any(), text


def test_batch_keys_are_padded_to_the_batch(nlp):
    program = Program(target=0, clauses=(clause("left", (2,)),))
    parses = [parse("Put the red mug left of the bowl.", nlp), parse("Put the red mug next to the bowl, please.", nlp)]
    keys = phrase_targets([(p, SCENE, program.to_json()) for p in parses], R=2, L=12)
    assert keys["ref_words"].shape == keys["rel_words"].shape == (2, 2, 12)
    assert keys["ref_words"][:, 1].sum() == 0 and keys["ref_words"][0, 0].sum() == 1
    assert keys["rel_words"][1, 0].nonzero().flatten().tolist() == [4]  # "next"
