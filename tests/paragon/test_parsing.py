import pytest
import torch

from paragon.configuration_paragon import ParagonConfig
from paragon.parsing import (
    CHILD_TO_HEAD,
    DEP_ID,
    DEP_LABELS,
    HEAD_TO_CHILD,
    POS_ID,
    POS_TAGS,
    ROOT_LOOP,
    UNKNOWN_DEP,
    Parse,
    batch_parses,
    from_doc,
    parse,
    parse_many,
)

SENTENCE = "put the plate to the left of the silver mug"


def test_real_parse_has_verb_root_both_directions_and_root_loop(nlp):
    p = parse(SENTENCE, nlp)
    assert p.tokens[0] == "put" and len(p) == 10
    assert p.roots == [0] and POS_TAGS[p.pos_ids[0]] == "VERB" and DEP_LABELS[p.dep_ids[0]] == "ROOT"
    plate = p.tokens.index("plate")
    assert p.heads[plate] == 0 and DEP_LABELS[p.dep_ids[plate]] == "dobj"
    index, kind = p.edges()
    edges = {(int(s), int(d), int(k)) for s, d, k in zip(index[0], index[1], kind)}
    dobj = DEP_ID["dobj"]
    assert (plate, 0, dobj * 3 + CHILD_TO_HEAD) in edges
    assert (0, plate, dobj * 3 + HEAD_TO_CHILD) in edges
    assert (0, 0, DEP_ID["ROOT"] * 3 + ROOT_LOOP) in edges
    assert index.shape == (2, 2 * (len(p) - 1) + 1)  # both directions per arc, one root loop
    assert all(0 < i < len(POS_TAGS) for i in p.pos_ids)


def test_parse_many_matches_parse_and_round_trips(nlp):
    texts = [SENTENCE, "move teh mug rigth of plate pls"]
    many = parse_many(texts, nlp)
    assert many == [parse(t, nlp) for t in texts]
    assert Parse.from_dict(many[1].to_dict()) == many[1]


def test_unknown_labels_map_to_fixed_ids(nlp):
    doc = nlp("put the mug")
    doc[1].dep_ = "weird"
    doc[1].pos_ = "X"
    p = from_doc(doc)
    assert p.dep_ids[1] == UNKNOWN_DEP and p.pos_ids[1] == POS_ID["X"]


def test_batch_parses_offsets_edges_by_sentence_slot(nlp):
    a, b = parse_many(["put the mug", SENTENCE], nlp)
    out = batch_parses([a, b])
    L = len(b)
    assert out["pos_ids"].shape == (2, L) and out["token_mask"].sum().item() == len(a) + len(b)
    assert not out["token_mask"][0, len(a) :].any()
    ei = out["edge_index"]
    first = ei[:, : 2 * len(a) - 1]
    assert first.max() < len(a)  # sentence 0's nodes are slots 0..len(a)-1
    assert ei[:, 2 * len(a) - 1 :].min() >= L  # sentence 1's nodes start at L
    assert out["edge_type"].shape == (ei.shape[1],) and out["edge_type"].dtype == torch.long


def test_an_empty_text_has_no_tokens_and_batches_beside_others(nlp):
    empty = parse("", nlp)
    assert len(empty) == 0
    a, b = parse_many(["put the mug", SENTENCE], nlp)
    out = batch_parses([a, empty, b])
    assert out["pos_ids"].shape == (3, len(b)) and not out["pos_ids"][1].any()
    assert not out["token_mask"][1].any() and out["token_mask"].sum() == len(a) + len(b)
    assert out["edge_index"].shape[1] == len(a.edges()[1]) + len(b.edges()[1])


def test_a_long_text_is_cut_after_max_tokens_and_says_how_much_it_lost(nlp):
    long = parse("put the mug to the left of the plate and then " * 220 + "stop", nlp)
    cut = long.truncated(32)
    assert len(cut) == 32 and cut.dropped == len(long) - 32 > 2000
    assert cut.tokens == long.tokens[:32] and cut.text == long.text[: cut.offsets[-1] + len(cut.tokens[-1])]
    assert all(h == i or h == long.heads[i] for i, h in enumerate(cut.heads))
    assert batch_parses([cut])["pos_ids"].shape == (1, 32)
    assert Parse.from_dict(cut.to_dict()) == cut
    short = parse(SENTENCE, nlp)
    assert short.truncated(32) is short and short.dropped == 0


def test_max_tokens_must_be_positive():
    assert ParagonConfig().max_tokens == 128
    with pytest.raises(ValueError, match="max_tokens"):
        ParagonConfig(max_tokens=0)
