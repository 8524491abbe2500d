"""Words workers read: one polite, actionable sentence per pair, no thresholds, gold or QC terms, cut at a sentence."""

from __future__ import annotations

import re

import pytest

from paragon_data.config import QC_RULES, QCConfig
from paragon_data.feedback import (
    GENERIC_SENTENCE,
    MTURK_FEEDBACK_MAX,
    RULE_SENTENCES,
    assignment_messages,
    cut_at_sentence,
    rule_sentence,
    worker_message,
)
from paragon_data.qc import run_qc
from paragon_data.verification import NOT_FOLLOWED_RULE
from tests.paragon_data.ingest.helpers import Assignment, seed_workspace
from tests.paragon_data.test_qc import CASES, load

# What a worker must never read: QC's vocabulary, thresholds, gold units, other workers.
INTERNAL = re.compile(
    r"worker flagged|gold|threshold|at least|at most|jaccard|similar\)|\d|%|\bqc\b|quality control|another worker",
    re.IGNORECASE,
)


def test_every_qc_rule_has_its_own_sentence_free_of_internal_terms() -> None:
    rules = [*QC_RULES, "model_check", NOT_FOLLOWED_RULE]
    assert set(RULE_SENTENCES) == set(rules)
    for rule in rules:
        sentence = RULE_SENTENCES[rule]
        assert sentence.endswith(".") and not INTERNAL.search(sentence), rule
        assert "please" in sentence, rule  # polite, and says what to do
    assert rule_sentence("a_rule_added_later") == GENERIC_SENTENCE


def test_message_groups_pairs_and_keeps_the_first_rule_of_each() -> None:
    message = worker_message([(3, "too_short"), (1, "too_short"), (2, "failed_gold"), (2, "too_fast")])
    assert message.startswith("Thank you for your work on this task. ")
    assert "Pairs 1 and 3: The description was very short;" in message
    assert "Pair 2: The description did not match where the object was moved;" in message
    assert "take a little more time" not in message  # pair 2's first rule only
    assert message.endswith("please send us a message and we will look again.")
    assert not INTERNAL.search(re.sub(r"Pairs? [0-9, and]+:", "", message))
    assert "Some of your descriptions" in worker_message([])


@pytest.mark.parametrize("limit", [120, 200, 333, MTURK_FEEDBACK_MAX])
def test_message_is_cut_at_a_sentence_never_inside_a_word(limit: int) -> None:
    failures = [(k, rule) for k, rule in enumerate(sorted(RULE_SENTENCES), start=1)]
    message = worker_message(failures, limit=limit)
    assert 0 < len(message) <= limit
    assert message.endswith("."), message
    whole = worker_message(failures, limit=100_000)
    assert message.split(" ")[-1] in whole.split(" ")


def test_cut_at_sentence_falls_back_to_a_word_boundary() -> None:
    assert cut_at_sentence("One two. Three four.", 12) == "One two."
    assert cut_at_sentence("Averyveryverylongword and more", 25) == "Averyveryverylongword and"
    assert cut_at_sentence("short", 10) == "short"


def test_messages_come_from_the_rules_each_pair_failed(make_workspace, tmp_path) -> None:
    ws = make_workspace()
    seed_workspace(ws)
    answers = [CASES["too_short"][0], CASES["failed_gold"][0], CASES["empty"][1]]
    load(ws, tmp_path, [Assignment("BAD1", "W1", 1, answers)])
    run_qc(ws, QCConfig())
    with ws.connect(read_only=True) as con:
        reasons = con.execute("SELECT reasons FROM qc_decisions WHERE assignment_id = 'BAD1'").fetchone()[0]
        message = assignment_messages(con, ["BAD1"])["BAD1"]
    assert "at least 4" in reasons and "gold" in reasons  # the requester's evidence ...
    assert "Pair 1: The description was very short" in message  # ... and the worker's words
    assert "Pair 2: The description did not match where the object was moved" in message
    assert "Pair 3" not in message and "at least" not in message and "gold" not in message
