"""The words workers read when an answer is not accepted: one polite sentence per pair they can act on.

QC's reasons (``qc_flags.reason``, ``qc_decisions.reasons``) are for the requester: they state the
evidence ("too short: 2 words (at least 4)", "failed gold unit", "worker flagged"). A worker should
never see thresholds, which units were gold, the answer they were compared with, or QC's own terms:
thresholds invite gaming, gold answers leak, and internal terms read as an accusation. So each QC
rule name maps to a fixed sentence saying what to do differently, and a rule this module does not
know (QC may add rules) gets a generic sentence. The rule names are ``paragon_data.config.QC_RULES``
plus ``model_check`` (``qc --with-model``) and ``not_followed`` (no verifier could follow the
instruction, ``paragon_data.verification``).

A message is built from whole sentences and cut to the platform's limit at a sentence boundary,
never inside a word: MTurk's RequesterFeedback takes 1,024 characters.
"""

from __future__ import annotations

import re
from typing import Iterable, Mapping, Sequence

import duckdb

__all__ = [
    "MTURK_FEEDBACK_MAX",
    "RULE_SENTENCES",
    "GENERIC_SENTENCE",
    "NOT_FOLLOWED",
    "VERIFY_SENTENCE",
    "rule_sentence",
    "worker_message",
    "cut_at_sentence",
    "pair_failures",
    "assignment_messages",
]

MTURK_FEEDBACK_MAX = 1024  # characters of an MTurk RequesterFeedback

OPENING = "Thank you for your work on this task."
CLOSING = "If you think we made a mistake, please send us a message and we will look again."
# A verify assignment (people place the object from an instruction) is judged by its placements,
# not by rules on words: one sentence for all of it.
VERIFY_SENTENCE = (
    "Some of the places you chose did not fit their instructions; please read each instruction and click "
    "where it says the object goes, or say that you cannot follow it."
)
NO_PAIR = (
    "Some of your descriptions did not follow the task's instructions; please read them again before the next task."
)

RULE_SENTENCES: Mapping[str, str] = {
    "empty": "the description was empty; please write a sentence saying which object to move and where.",
    "too_short": (
        "the description was very short; please say in a full sentence which object to move and where to put it."
    ),
    "too_long": (
        "the description was longer than needed; please keep to one sentence about the object and its new place."
    ),
    "not_english": "please write the description in plain English.",
    "missing_target": (
        "the description did not say which object was moved; please name the object the robot should pick up."
    ),
    "off_topic": (
        "the description did not seem to be about these two pictures; please name the object that was moved "
        "and say where it was put."
    ),
    "off_topic_semantic": (
        "the description seemed to fit another pair of pictures in this task better than its own; please "
        "describe the object moved in each pair under that pair's pictures."
    ),
    "mentions_unseen": (
        "please describe the scene itself rather than the pictures, because the robot sees only one scene."
    ),
    "duplicate": "the description repeated another one; please write a new description for each pair of pictures.",
    "near_duplicate": (
        "the description was almost the same as another one; please write your own description for each pair."
    ),
    "copy_of_example": (
        "the description repeated the example from the instructions; please describe the pictures you were shown."
    ),
    "too_fast": "please take a little more time to compare both pictures before writing.",
    "failed_gold": (
        "the description did not match where the object was moved; please check both pictures and "
        "describe its new place."
    ),
    "gold_unread": (
        "we could not tell from the description where the object was moved; please name the side or the "
        "object it was put next to."
    ),
    "model_check": (
        "the description may not match where the object ended up; please check its new place in the second picture."
    ),
    "not_followed": (
        "other people could not place the object from the description; please say clearly which object to move "
        "and where it goes."
    ),
}
# QC's reason (for the requester) when no verifier could follow an instruction (rule ``not_followed``).
NOT_FOLLOWED = "people could not follow it"
GENERIC_SENTENCE = (
    "the description did not follow the task's instructions; please read them again and say which "
    "object moved and where."
)

_SENTENCE_END = re.compile(r"(?<=[.!?])\s+")


def rule_sentence(rule: str) -> str:
    """The worker-facing sentence of a QC rule (lower-case start, to follow "Pair 2: "); generic if unknown."""
    return RULE_SENTENCES.get(rule, GENERIC_SENTENCE)


def _pairs_label(positions: Sequence[int]) -> str:
    if len(positions) == 1:
        return f"Pair {positions[0]}"
    return "Pairs " + ", ".join(str(p) for p in positions[:-1]) + f" and {positions[-1]}"


def cut_at_sentence(text: str, limit: int) -> str:
    """``text`` cut to at most ``limit`` characters at the end of a sentence (at a word if no sentence fits)."""
    if len(text) <= limit:
        return text
    kept = ""
    for sentence in _SENTENCE_END.split(text):
        candidate = f"{kept} {sentence}" if kept else sentence
        if len(candidate) > limit:
            break
        kept = candidate
    if kept:
        return kept
    words = text[: limit + 1].rsplit(" ", 1)[0]
    return words if len(words) <= limit else ""


def worker_message(failures: Iterable[tuple[int, str]], limit: int = MTURK_FEEDBACK_MAX) -> str:
    """The message for one assignment or submission from its (pair position, rule) failures.

    Each pair gets the sentence of its first rule in ``failures`` (pass them most important
    first); pairs with the same sentence share it ("Pairs 1 and 3: ..."). The opening and closing
    sentences frame it; whole pair sentences are dropped from the end to fit ``limit``.
    """
    first: dict[int, str] = {}
    for position, rule in failures:
        first.setdefault(int(position), rule_sentence(rule))
    by_sentence: dict[str, list[int]] = {}
    for position in sorted(first):
        by_sentence.setdefault(first[position], []).append(position)
    body = [f"{_pairs_label(pairs)}: {sentence[0].upper()}{sentence[1:]}" for sentence, pairs in by_sentence.items()]
    body = body or [NO_PAIR]
    budget = limit - len(OPENING) - len(CLOSING) - 2
    kept: list[str] = []
    for sentence in body:
        if len(" ".join([*kept, sentence])) > budget:
            break
        kept.append(sentence)
    if not kept:
        return cut_at_sentence(" ".join([OPENING, body[0], CLOSING]), limit)
    return " ".join([OPENING, *kept, CLOSING])


def pair_failures(con: duckdb.DuckDBPyConnection, assignment_ids: Sequence[str]) -> dict[str, list[tuple[int, str]]]:
    """Per assignment, its latest QC run's (pair position, rule) failures: reject-level first, then by
    pair, and within a pair in the order of ``RULE_SENTENCES`` (the sentence a worker can act on most
    directly first: "very short" before "not about these pictures")."""
    if not assignment_ids:
        return {}
    rows = con.execute(
        """SELECT f.assignment_id, a.position, f.rule
           FROM qc_flags f JOIN answers a USING (answer_id)
                JOIN (SELECT DISTINCT unnest(?::VARCHAR[]) AS wanted) w ON w.wanted = f.assignment_id
           ORDER BY f.assignment_id, CASE f.action WHEN 'reject' THEN 0 ELSE 1 END, a.position,
                    coalesce(list_position(?::VARCHAR[], f.rule), 1000), f.rule""",
        [list(assignment_ids), list(RULE_SENTENCES)],
    ).fetchall()
    found: dict[str, list[tuple[int, str]]] = {aid: [] for aid in assignment_ids}
    for assignment_id, position, rule in rows:
        found[assignment_id].append((position, rule))
    return found


def assignment_messages(
    con: duckdb.DuckDBPyConnection, assignment_ids: Sequence[str], limit: int = MTURK_FEEDBACK_MAX
) -> dict[str, str]:
    """The worker-facing message of each assignment, from the rules its pairs failed in the latest
    QC run; a verify assignment's is ``VERIFY_SENTENCE``."""
    verify = {
        aid
        for (aid,) in con.execute(
            """SELECT a.assignment_id FROM assignments a JOIN hit_batches b ON b.batch_id = a.batch_id
               WHERE b.kind = 'verify' AND a.assignment_id IN (SELECT unnest(?::VARCHAR[]))""",
            [list(assignment_ids)],
        ).fetchall()
    }
    messages = {aid: worker_message(failures, limit) for aid, failures in pair_failures(con, assignment_ids).items()}
    return messages | {aid: cut_at_sentence(" ".join([OPENING, VERIFY_SENTENCE, CLOSING]), limit) for aid in verify}
