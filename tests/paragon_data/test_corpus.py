"""The corpus adapter: real text put onto our pairs by swapping only the object names."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from paragon_data.corpus import DIRECTIONS, adapt, block_names, corpus_path, read_corpus, relation_of, worker_half
from paragon_data.lexicon import dictionary_words
from paragon_data.relations import RELATIONS

CORPUS = corpus_path(Path(__file__).resolve().parents[2])
needs_corpus = pytest.mark.skipif(not CORPUS.exists(), reason=f"the development corpus is not at {CORPUS}")


@pytest.fixture(scope="module")
def corpus() -> list:
    return read_corpus(CORPUS)


def test_directions_are_our_relations() -> None:
    assert set(DIRECTIONS.values()) <= set(RELATIONS)
    assert DIRECTIONS["above"] == "behind" and DIRECTIONS["below-left"] == "front-left"


def test_a_bad_line_is_named(tmp_path) -> None:
    path = tmp_path / "c.jsonl"
    path.write_text('{"id": "a"}\n', encoding="utf-8")
    with pytest.raises(ValueError, match=r"c.jsonl:1: not a corpus line"):
        read_corpus(path)


@needs_corpus
def test_adapted_texts_name_our_objects_and_keep_the_wording(corpus) -> None:
    names = block_names(corpus)
    brands = re.compile(r"\b(" + "|".join(n for n in names["logo"] if len(n) > 3) + r")\b", re.IGNORECASE)
    sample = corpus[::50]
    adapted = [adapt(t, names[t.decoration], "the red mug", "the blue bowl", ["the green block"]) for t in sample]
    named = sum("red mug" in a.lower() for a in adapted)
    left = sum(bool(brands.search(a)) for a, t in zip(adapted, sample) if t.decoration == "logo")
    assert named >= 0.9 * len(sample), named
    assert left <= 0.05 * sum(t.decoration == "logo" for t in sample), left
    # only names change: the words around them are the person's
    name_words = {n for name in names["logo"] for n in name.split()} | {
        "mcdonald",
        "block",
        "blocks",
        "boxes",
        "cubes",
        "number",
    }
    for a, t in zip(adapted, sample):
        kept = set(re.findall(r"[a-z]{5,}", t.text.lower())) & dictionary_words() - name_words  # misspelt names go
        assert kept <= set(re.findall(r"[a-z]{5,}", a.lower())), (t.text, a)


@needs_corpus
def test_halves_are_worker_disjoint(corpus) -> None:
    halves = {t.worker: worker_half(t.worker) for t in corpus}
    assert set(halves.values()) == {"dev", "test"}
    assert 0.3 < sum(h == "dev" for h in halves.values()) / len(halves) < 0.7


@needs_corpus
def test_a_direction_counts_only_where_the_text_names_the_nearest_block(corpus) -> None:
    """A text such as "Move block 2 above block 3" states a relation to block 3: the corpus's direction is from
    the block the moved one ends nearest, which is block 3 only in some of these texts."""
    names = block_names(corpus)
    pattern = re.compile(r"^(?:move|place) block (\d+) (?:directly |just )?(?:above|below) block (\d+)\.?$", re.I)
    said = [(t, m) for t in corpus if t.relation and (m := pattern.match(t.text))]
    to_nearest = [t for t, m in said if m.group(2) == t.nearest]
    to_another = [t for t, m in said if m.group(2) not in (t.nearest, t.moved)]
    assert len(to_nearest) >= 10 and len(to_another) >= 3, (len(to_nearest), len(to_another))
    assert all(relation_of(t, names[t.decoration]) == t.relation for t in to_nearest)
    assert all(relation_of(t, names[t.decoration]) is None for t in to_another)


@needs_corpus
def test_a_mistyped_block_number_becomes_another_object(corpus) -> None:
    """Boards hold blocks 1 to 20: "block 111" is a typo, still a block the person
    names, so the adapter puts another object of the scene there (QC would otherwise see an
    object our scene cannot have, and reject the person's honest text as off-topic)."""
    names = block_names(corpus)
    item = next(t for t in corpus if t.decoration == "digit" and re.search(r"\bblock \d{3,}\b", t.text))
    adapted = adapt(item, names["digit"], "the red mug", "the blue bowl", ["the green block"])
    assert not re.search(r"\d{3,}", adapted) and "the green block" in adapted, adapted
    # a distance after "block" is no name: "2 block widths" stays as written
    spaced = next(t for t in corpus if t.decoration == "digit" and re.search(r"\b\d+ block widths?\b", t.text))
    assert re.search(r"\b\d+ block widths?\b", adapt(spaced, names["digit"], "the red mug", "the blue bowl", []))
