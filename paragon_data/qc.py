"""Quality control of collected instructions: named rules, worker statistics, decisions.

``run_qc`` evaluates every rule of ``[qc]`` (``QCConfig``) on every answer in one pass of SQL
over the workspace (no Python loop over answers), then

1. **flags** (``qc_flags``): one row per (answer, failed rule) with the rule's action (``reject``
   or ``review``) and a reason a person can read;
2. **worker statistics** (``qc_workers``): answers, failure rate (share of answers failing a
   reject rule), median seconds per pair, gold agreement; a worker is *flagged* for a high failure
   rate, low accuracy (gold units and peers) or implausibly fast work, and every answer of a
   flagged worker goes to review at least;
3. **decisions** per answer (``qc_answer_decisions``) and per assignment (``qc_decisions``): an
   answer is rejected by any reject-level failure, sent to review by a review-level one or a
   flagged worker, approved otherwise. An assignment is rejected when at least
   ``assignment_reject_share`` of its answers are (every answer of a rejected assignment is
   rejected too), reviewed when any answer is not approved, a pair was quarantined or nothing
   could be mapped, approved otherwise. A person's decision in ``qc_overrides`` wins.

Each run is recorded in ``qc_runs`` (with its config) and its assignment decisions in
``qc_decision_history``; re-running after a config change replaces the current tables.

Rules (``paragon_data.config.QC_RULES``; thresholds in ``QCConfig``):

``empty``           no letters or digits (or a placeholder such as ``{}``, ``n/a``)
``too_short``       fewer than ``min_words`` words
``too_long``        more than ``max_words`` words
``not_english``     a cheap heuristic: under ``min_ascii_letter_share`` of the letters are a-z,
                    or under ``min_common_word_share`` of the words are in ``ENGLISH_WORDS``
                    (function words, placement verbs and relations, the catalog's kinds and
                    colours); gibberish, other scripts and other languages fail it
``missing_target``  names the moved object by none of its kind, the kind's synonyms (and their
                    words and plurals) or its colour and the colour's synonyms
                    (``paragon_data.catalog``), allowing one typo only in a word of 4+ letters
                    that is no English word ("mugg" names a mug; "block" never names black)
``off_topic``       not about this pair: names no object of its scene, names an object the scene
                    cannot have (a numbered or brand-named block: "block 6", "the Heineken
                    block"), describes another pair of the same HIT (names that pair's target
                    and not its own), or says nothing about where the object goes (no word of
                    the relation vocabulary, ``relations.RELATION_WORDS`` / ``PLACE_WORDS``)
``off_topic_semantic`` (with ``semantic`` on) names not its moved object (as ``missing_target``)
                    and fits another pair of its HIT better than its own: its sentence
                    embedding's similarity to that pair's template instruction exceeds its own
                    task's by ``semantic_margin`` (``paragon_data.semantic``); people word
                    relations unlike the templates, so a text naming its object is not judged so
``mentions_unseen`` uses a word for what the robot cannot see (``unseen_words``: "image",
                    "picture" ...; "before"/"after" are order words people use and are not in it)
``duplicate``       the same normalised text (lower case, punctuation and spaces folded) as an
                    earlier answer by the same worker for a task it cannot also describe
                    (another target kind or colour, or other relations: copy-paste across
                    pairs), or by another worker when the text is long
                    (``duplicate_same_task_min_words``) and unusual (at least
                    ``duplicate_min_unusual_words`` words, repeats counted, outside the common English words):
                    independent people write the same short formulaic sentence
``near_duplicate``  word-set Jaccard >= ``near_duplicate_jaccard`` with an earlier answer by
                    another worker for the same task, for long, unusual texts as above
``copy_of_example`` the HIT's worked example (or one of its bad examples, batch.json "example")
                    again: word-set Jaccard >= ``copy_example_jaccard``
``too_fast``        ``seconds_k`` (or WorkTimeInSeconds / pairs) under ``min_seconds_per_pair``
``failed_gold``     a gold unit whose answer contradicts the unit's relation, judged by meaning
                    with the relation vocabulary (``relations.RELATION_ATOMS``): it states the
                    opposite of a side the relation needs ("right" for left, "above" for in
                    front) and not that side; "its left" is read from the reference's side
``gold_unread``     a gold unit whose answer states no side the relation needs and none opposite:
                    the vocabulary cannot read it, so a person should

Workers are judged by evidence (``_worker_evidence``): a beta-binomial posterior (uniform prior)
of each worker's accuracy, from their gold units (passed against failed; unread units count for
neither) and their agreement with peers (answers to one-reference tasks that the other workers
on the task agree with, against those that ``PEER_MAJORITY`` or more of them contradict, by the
side stated and the objects named: ``qc_peer``), and of their share of reject-level answers; a
worker is flagged only when the posterior probability of being below
``worker_min_gold_agreement`` (with a gold unit missed: peers never flag alone) or above
``worker_max_failure_rate`` exceeds ``worker_confidence``, and the reason states the counts and
the probability.

"Earlier" is by SubmitTime, then answer id: the first writer of a text is never the copier.

The verification round (``paragon_data.verification``, docs/qc.md "How verification feeds QC"):
an instruction most of its counted verifiers followed has its wording failures
(``verification.WAIVABLE_RULES``) waived; one that every one of them failed gets the review-level
``not_followed``; the worker evidence adds a verifier's verify gold record and how often a
writer's instructions are followed; verify assignments are decided by
``verification.assignment_decision_sql``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import duckdb

from paragon_data import scratch, verification
from paragon_data.catalog import KINDS, PALETTE
from paragon_data.config import QCConfig, as_dict
from paragon_data.instructions import plural
from paragon_data.lexicon import common_words, dictionary_words
from paragon_data.relations import (
    COPULA_WINDOW,
    COPULAS,
    INVERTING_WORDS,
    NOT_A_SIDE_AFTER,
    NOT_A_SIDE_BEFORE,
    OPPOSITE_ATOMS,
    ORDINAL_WORDS,
    PATH_WORDS,
    PLACE_WORDS,
    RELATION_ATOMS,
    RELATION_WORDS,
)
from paragon_data.workspace import Workspace, WorkspaceError, table_exists

__all__ = ["QCResult", "run_qc", "ENGLISH_WORDS", "target_terms", "batch_examples", "normalise"]

# Words of a kind's synonyms that do not name the object on their own ("coffee" of "coffee mug").
_MODIFIERS = frozenset({"coffee", "rubber", "dinner", "traffic", "piece", "plush"})

_FUNCTION_WORDS = """
a an the this that these those it its it's them they one ones some any each other another all both either
to of in on at by for from with into onto over under near next behind front left right back side between
and or but so then than as if is are be been being was were will would can could should must may might do
does did done not no yes there here where which who what when how please just also very more most less
up down out off away around across along toward towards beside besides above below middle center centre
put place move set position pick grab take bring slide push drop leave make keep go get lift
i you we my your our me us he she his her him
""".split()
_PLACEMENT_WORDS = """
table top end ends edge corner space spot area closer nearer farther further far close slightly little bit
between among directly right-hand left-hand object objects item items thing things small big large medium
tall short round square long tiny huge other first second third last same two three four
""".split()


def _catalog_words() -> set[str]:
    words: set[str] = set()
    for info in KINDS.values():
        for phrase in (info.kind, info.plural, *info.synonyms):
            words.update(phrase.lower().split())
            words.update(plural(phrase).lower().split())
    for colour in PALETTE:
        words.add(colour.name)
        words.update(colour.synonyms)
    return words


#: The word list of ``not_english``: function words, placement words, the relation vocabulary,
#: the catalog's kinds and colours.
ENGLISH_WORDS: frozenset[str] = (
    frozenset(_FUNCTION_WORDS)
    | frozenset(_PLACEMENT_WORDS)
    | frozenset(RELATION_WORDS)
    | frozenset(PLACE_WORDS + ORDINAL_WORDS + PATH_WORDS)
    | frozenset(_catalog_words())
)

# Words that name no object but may stand beside a label ("number 6", "piece 3"), with the
# catalog's words, for the labels of ``off_topic``.
_LABEL_HEADS = ("number", "no", "piece", "object", "item", "logo", "square")
# Words after "block 2" that make the number a distance, not a name ("2 inches").
_UNITS = (
    "inch", "inches", "cm", "centimeters", "centimetres", "mm", "feet", "foot", "ft", "space", "spaces", "unit",
    "units", "step", "steps", "square", "squares", "times", "width", "widths", "length", "lengths", "percent",
    "row", "rows", "column", "columns", "block", "blocks", "brick", "bricks", "cube", "cubes", "height", "heights",
    "spot", "spots", "place", "places", "position", "positions", "more", "half", "quarter", "third", "thirds",
)  # fmt: skip


def normalise(text: str) -> str:
    """What duplicate checks compare (the SQL ``_norm`` below does the same): lower case,
    runs of anything but letters and digits folded into one space."""
    import re

    return " ".join(re.sub(r"[^\w]|_", " ", text.lower()).split())


def kind_terms(kind: str) -> list[str]:
    """Single words that name an object of ``kind``: its words, its synonyms', their plurals."""
    terms: set[str] = set()
    info = KINDS.get(kind)
    for phrase in (kind, *(info.synonyms if info else ())):
        for form in (phrase, plural(phrase)):
            terms.update(w for w in form.lower().split() if w not in _MODIFIERS)
    return sorted(terms)


def colour_terms(colour: str) -> list[str]:
    """Single words that name ``colour``: its name and the palette's synonyms."""
    terms = {colour.lower()}
    for c in PALETTE:
        if c.name == colour:
            terms.update(s.lower() for s in c.synonyms)
    return sorted(terms)


def target_terms(kind: str, colour: str) -> list[str]:
    """Single words that name an object of ``kind`` and ``colour`` (see ``missing_target``)."""
    return sorted(set(kind_terms(kind)) | set(colour_terms(colour)))


def _regex_words(words: list[str]) -> str:
    """A regex alternation of ``words``, longest first (so "blocks" wins over "block")."""
    import re

    return "|".join(re.escape(w) for w in sorted(set(words), key=lambda w: (-len(w), w)))


def batch_examples(con: duckdb.DuckDBPyConnection, workspace: Workspace) -> list[tuple[str, str]]:
    """(batch_id, text) of every batch's worked example and bad examples.

    Read from the batch folder's ``batch.json`` ("example": {"text", "bad": [{"text"}]}); a batch
    whose manifest is gone falls back to ``paragon_data.hits.EXAMPLE``, the example every HIT shows.
    """
    if not table_exists(con, "hit_batches"):
        return []
    out: list[tuple[str, str]] = []
    fallback: dict[str, Any] | None = None
    for batch_id, folder, settings in con.execute("SELECT batch_id, folder, settings FROM hit_batches").fetchall():
        example = None
        try:
            example = json.loads(settings or "{}").get("example")
        except (TypeError, ValueError):
            example = None
        if example is None and folder:
            try:  # a folder path from the database never leads outside the workspace
                manifest = workspace.resolve(Path(folder) / "batch.json")
                example = json.loads(manifest.read_text(encoding="utf-8")).get("example")
            except (OSError, ValueError, WorkspaceError):
                example = None
        if example is None:
            if fallback is None:
                try:
                    from paragon_data.hits import EXAMPLE

                    fallback = EXAMPLE
                except ImportError:
                    fallback = {}
            example = fallback
        texts = [example.get("text")] if isinstance(example, dict) else [example]
        if isinstance(example, dict):
            texts += [b.get("text") if isinstance(b, dict) else b for b in example.get("bad", [])]
        out += [(batch_id, t) for t in texts if isinstance(t, str) and t.strip()]
    return out


@dataclass
class QCResult:
    """What one QC run decided."""

    run_id: int
    n_answers: int
    n_assignments: int
    n_approve: int
    n_reject: int
    n_review: int
    n_workers_flagged: int
    seconds: float
    flags: dict[str, int]  # failures per rule
    model_checkpoint: str | None = None
    n_model_checked: int = 0  # answers the model check ran on (``qc_model_checks`` rows)
    n_model_unrun: int = 0  # answers it could not run on (no text to read)
    n_model_below: int = 0  # checked answers whose success is under MODEL_CHECK_PASS (some waived by verification)
    n_semantic_checked: int = 0  # answers off_topic_semantic compared (``semantic`` on)
    # the verification round (``paragon_data.verification.verification_counts``)
    verification: dict[str, int] = field(default_factory=dict)


def _list(values: list[str] | tuple[str, ...]) -> str:
    return "[" + ", ".join("'" + v.replace("'", "''") + "'" for v in values) + "]::VARCHAR[]"


def _words_table(con: duckdb.DuckDBPyConnection, name: str, rows: list[tuple], columns: str) -> None:
    """The temporary table ``name`` (``columns``) holding ``rows``, in one statement: each column
    goes in as one list parameter (``executemany`` costs a statement per row)."""
    con.execute(f"CREATE OR REPLACE TEMP TABLE {name} ({columns})")
    if rows:
        lists = [list(column) for column in zip(*rows)]
        con.execute(f"INSERT INTO {name} SELECT {', '.join('unnest(?)' for _ in lists)}", lists)


# Peers who must contradict an answer, and outnumber those who agree with it, before it counts
# against its writer: with one peer, which of the two is wrong is unknown.
PEER_MAJORITY = 2
MODEL_CHECK_PASS = 0.5  # success (weight of satisfying particles) from which an answer passes the model check

# Model execution check: (workspace, checkpoint, answers [(answer_id, task_id, text)]) -> {answer_id: success}
ModelCheck = Callable[[Workspace, str, list[tuple[str, str, str]]], dict[str, float]]


def run_qc(
    workspace: Workspace,
    config: QCConfig,
    model_checkpoint: str | None = None,
    model_check: ModelCheck | None = None,
    on_semantic: Callable[[int, int], None] | None = None,
) -> QCResult:
    """Run every rule, the worker statistics and the decisions; replace the current QC tables.

    With ``config.semantic`` the answers are embedded first (``paragon_data.semantic``; only texts
    the workspace cache lacks, ``on_semantic(done, total)`` after each batch)."""
    started = time.perf_counter()
    now = datetime.now(timezone.utc).replace(tzinfo=None)
    rules = config.active_rules
    model_scores: dict[str, float] = {}
    n_unrun = 0
    if model_checkpoint is not None and model_check is not None:
        # The model runs before QC opens the database for writing: no write lock is held while it works.
        with workspace.connect(read_only=True) as con:
            pending = con.execute(
                "SELECT answer_id, task_id, coalesce(text, '') FROM answers ORDER BY answer_id"
            ).fetchall()
        model_scores = model_check(workspace, model_checkpoint, pending)
        n_unrun = len(pending) - len(model_scores)
    with_model = model_checkpoint is not None
    semantic = _semantic_rows(workspace, config, on_semantic)
    with workspace.connect() as con:
        examples = batch_examples(con, workspace)
        targets = con.execute("SELECT DISTINCT kind, colour FROM objects").fetchall()
        try:
            # The rules work on temporary and scratch tables only; the transaction covers what is stored.
            _prepare(con, config, examples, targets, model_scores, semantic)
            verification.prepare_qc(con, config.verify_min_verifications, _unreliable_verifier(config))
            verified = verification.verification_counts(con)
            _evaluate(con, config)
            _failures(con, config, rules, with_model)
            con.execute("BEGIN TRANSACTION")
            run_id = con.execute("SELECT coalesce(max(run_id), 0) + 1 FROM qc_runs").fetchone()[0]
            flags = _flags(con, run_id)
            if with_model:
                _store_model_checks(con, run_id, model_checkpoint)
                flags.setdefault("model_check", 0)
            _workers(con, config, run_id)
            result = _decide(con, config, run_id, now)
            seconds = time.perf_counter() - started
            con.execute(
                "INSERT INTO qc_runs VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    run_id,
                    now,
                    seconds,
                    json.dumps(as_dict(config)),
                    model_checkpoint,
                    result["n_answers"],
                    result["n_assignments"],
                    result["approve"],
                    result["reject"],
                    result["review"],
                    result["flagged"],
                ],
            )
            con.execute("COMMIT")
        except BaseException:
            try:
                con.execute("ROLLBACK")
            except duckdb.Error:  # the failure came before the transaction began
                pass
            raise
        finally:
            for table in (
                "qc_terms", "qc_rel_words", "qc_rel_need", "qc_common", "qc_dict",
                "qc_unseen", "qc_example_words", "qc_model_scores", "qc_worker_evidence", "qc_semantic",
                *verification.QC_TABLES,
            ):  # fmt: skip
                con.execute(f"DROP TABLE IF EXISTS temp.{table}")
            con.execute("DROP VIEW IF EXISTS temp.qc_eval")
            scratch.drop(
                con, "qc_order", "qc_base", "qc_tokens", "qc_tok", "qc_seen", "qc_named", "qc_rel", "qc_dup",
                "qc_words", "qc_near", "qc_example", "qc_failed", "qc_pre", "qc_stated", "qc_peer",
            )  # fmt: skip
    return QCResult(
        run_id=run_id,
        n_answers=result["n_answers"],
        n_assignments=result["n_assignments"],
        n_approve=result["approve"],
        n_reject=result["reject"],
        n_review=result["review"],
        n_workers_flagged=result["flagged"],
        seconds=round(time.perf_counter() - started, 3),
        flags=flags,
        model_checkpoint=model_checkpoint,
        n_model_checked=len(model_scores),
        n_model_unrun=n_unrun,
        n_model_below=sum(1 for v in model_scores.values() if v < MODEL_CHECK_PASS),
        n_semantic_checked=sum(1 for r in semantic if r[1] is not None and r[2] is not None),
        verification=verified,
    )


def _semantic_rows(
    workspace: Workspace, config: QCConfig, on_progress: Callable[[int, int], None] | None
) -> list[tuple[str, float | None, float | None, int | None]]:
    """(answer_id, own, other, other_position) of the semantic check, or none when it is off.
    Computed before QC opens the database for writing: no write lock is held while it encodes."""
    if not config.semantic or "off_topic_semantic" not in config.active_rules:
        return []
    from paragon_data.semantic import semantic_scores

    scores = semantic_scores(workspace, on_progress=on_progress)
    return [(s.answer_id, s.own, s.other, s.other_position) for s in scores]


def _prepare(
    con: duckdb.DuckDBPyConnection,
    config: QCConfig,
    examples: list,
    targets: list,
    model_scores: dict[str, float],
    semantic: list[tuple[str, float | None, float | None, int | None]],
) -> None:
    """Small word tables the rules join against, the model execution check's scores and the
    semantic check's similarities."""
    _words_table(
        con,
        "qc_terms",
        [(kind, colour, term, False) for kind, colour in targets for term in kind_terms(kind)]
        + [(kind, colour, term, True) for kind, colour in targets for term in colour_terms(colour)],
        "kind VARCHAR, colour VARCHAR, term VARCHAR, colour_word BOOLEAN",
    )
    _words_table(
        con,
        "qc_example_words",
        sorted({(b, i, w) for i, (b, t) in enumerate(examples) for w in normalise(t).split()}),
        "batch_id VARCHAR, example INTEGER, token VARCHAR",
    )
    _words_table(con, "qc_rel_words", sorted((w, a) for w, atoms in RELATION_WORDS.items() for a in atoms),
                 "word VARCHAR, atom VARCHAR")  # fmt: skip
    _words_table(con, "qc_rel_need", sorted((r, a) for r, atoms in RELATION_ATOMS.items() for a in atoms),
                 "relation VARCHAR, atom VARCHAR")  # fmt: skip
    # One table of the word lists the per-answer statistics count, so that they take one join:
    # the English list (not_english), ordinary words (too common for a text to be unusual for
    # using them) and words that say where an object goes.
    place, ordinary = set(RELATION_WORDS) | set(PLACE_WORDS), common_words() | ENGLISH_WORDS
    _words_table(
        con,
        "qc_common",
        [(w, w in ENGLISH_WORDS, w in place) for w in sorted(ordinary | place)],
        "word VARCHAR, english BOOLEAN, place BOOLEAN",
    )
    # Words no typo can come from: a real word is what its writer meant.
    _words_table(con, "qc_dict", [(w,) for w in sorted(dictionary_words() | ENGLISH_WORDS)], "word VARCHAR")
    _words_table(con, "qc_unseen", [(w.lower(),) for w in config.unseen_words], "word VARCHAR")
    _words_table(con, "qc_model_scores", sorted(model_scores.items()), "answer_id VARCHAR, success DOUBLE")
    _words_table(
        con, "qc_semantic", semantic, "answer_id VARCHAR, sem_own DOUBLE, sem_other DOUBLE, sem_position INTEGER"
    )


def _shared(a: str, b: str) -> str:
    """SQL: how many words of the list ``a`` are in the list ``b`` (both without repeats).

    A filter with ``list_contains`` is about three times faster than ``len(list_intersect(a, b))``
    on word lists this short.
    """
    return f"len(list_filter({a}, lambda w: list_contains({b}, w)))"


def _first_other(name: str, group: tuple[str, ...], attr: str) -> str:
    """SQL CTEs over ``k`` (``name_sub`` is a step): ``name_1`` holds each ``group``'s earliest
    answer ``f1`` and its ``attr`` ``a1``, ``name_2`` its earliest answer ``f2`` whose attr is not ``a1``.

    The first earlier answer whose attr differs from an answer's is then ``f1`` when its attr is
    not ``a1``, else ``f2``: hash aggregates instead of a running window, so no sort of the
    answers. NULL attrs take no part.
    """
    keys = ", ".join(group)
    on = " AND ".join(f"s.{g} = o.{g}" for g in group)
    return f"""{name}_sub AS (
                   SELECT {keys}, {attr}, min(aid) AS first FROM k WHERE {attr} IS NOT NULL GROUP BY ALL
               ), {name}_1 AS (
                   SELECT {keys}, arg_min({attr}, first) AS a1, min(first) AS f1 FROM {name}_sub GROUP BY ALL
               ), {name}_2 AS (
                   SELECT {", ".join("s." + g for g in group)}, min(s.first) AS f2
                   FROM {name}_sub s JOIN {name}_1 o ON {on} WHERE s.{attr} <> o.a1 GROUP BY ALL
               )"""


def _evaluate(con: duckdb.DuckDBPyConnection, config: QCConfig) -> None:
    """``qc_eval`` (a view): one row per answer with what every rule needs and whether it fails.

    Built from narrow temporary tables keyed by ``aid``, the answer's place in "earlier" order
    (SubmitTime, then answer id): ``qc_base`` reads each text once (normal form, words, letter
    counts), the later tables carry integers, hashes and word lists only, and joins run on
    ``aid``. Equal texts, tasks, workers and signatures are compared by their 64-bit hashes.
    """
    # "Earlier" order on a narrow projection: sorting the wide rows would move every text. The
    # assignment's seconds per pair come along, for answers whose HIT did not time each pair.
    scratch.keep(
        con,
        "qc_order",
        """SELECT an.answer_id, CAST(row_number() OVER (
                      ORDER BY coalesce(s.submit_time, TIMESTAMP '1970-01-01'), an.answer_id) AS INTEGER) AS aid,
                  s.work_time_seconds / nullif(s.n_pairs, 0) AS pair_seconds
           FROM answers an LEFT JOIN assignments s USING (assignment_id)""",
    )
    # Everything read from the text is worked out here, once: the later tables carry no text.
    # Letters are counted as the length a text loses when its runs of letters go (one regex match
    # per word, not one per other character).
    placeholder = _list(["{}", "n/a", "na", "none", "null", "nil", "-", "."])
    kinds = _regex_words([t for kind in KINDS for t in kind_terms(kind)])
    # Object labels no scene of ours has: a number after an object word ("block 6", "number 3"),
    # "the 6 block", or a capitalised name before one ("the Heineken block"); numbers followed by
    # a unit are distances ("2 inches"), and names made of ordinary words are not labels.
    heads = _regex_words([t for kind in KINDS for t in kind_terms(kind)] + list(_LABEL_HEADS))
    numbered = f"\\b(?:{heads})\\s*#?\\s*\\d+(?:[/.]\\d+)?\\b(?:\\s+[a-z]+)?|\\bthe\\s+\\d+\\s+(?:{kinds})\\b"
    named = f"([A-Z][A-Za-z'']*(?:[ -]+[A-Z][A-Za-z'']*)*)\\s+(?:{kinds})\\b"
    # What a text can tell apart, for duplicates: the target's kind and the relations, and its
    # colour only where the text names it ("take the jenga block and place it below a lego
    # brick" fits two pairs whose jenga blocks differ only in colour).
    names_colour = (
        "CASE o.colour "
        + " ".join(
            f"WHEN '{c.name}' THEN list_has_any(string_split(n.norm, ' '), {_list(colour_terms(c.name))})"
            for c in PALETTE
        )
        + " END"
    )
    scratch.keep(
        con,
        "qc_base",
        f"""WITH n AS (
               SELECT *, length(text) - length(regexp_replace(text, '[A-Za-z]+', '', 'g')) AS n_ascii_letters,
                      trim(regexp_replace(lower(text), '[^\\p{{L}}\\p{{N}}]+', ' ', 'g')) AS norm
               FROM (SELECT * REPLACE (coalesce(text, '') AS text) FROM answers)
           )
           SELECT q.aid, n.answer_id, n.assignment_id, n.position, n.task_id, n.batch_id, n.worker_id, n.gold,
                  n.source, n.norm = '' AS blank, hash(n.norm) AS norm_h, hash(n.task_id) AS task_h,
                  CASE WHEN n.worker_id IS NOT NULL THEN hash(n.worker_id) END AS worker_h,
                  n.norm = '' OR list_contains({placeholder}, lower(trim(n.text))) AS no_text,
                  CASE WHEN n.norm = '' THEN [] ELSE string_split(n.norm, ' ') END AS tokens,
                  coalesce(n.seconds, q.pair_seconds) AS seconds,
                  n.seconds IS NULL AS seconds_estimated, n.n_ascii_letters,
                  -- letters: an ASCII text needs no Unicode regex (its letters are all a-z)
                  CASE WHEN strlen(n.text) = length(n.text) THEN n.n_ascii_letters
                       ELSE length(n.text) - length(regexp_replace(n.text, '\\p{{L}}+', '', 'g')) END AS n_letters,
                  list_transform(list_filter(regexp_extract_all(lower(n.text), '{numbered}'),
                                             lambda x: NOT list_contains({_list(list(_UNITS))},
                                                                         regexp_extract(x, '([a-z]+)$', 1))
                                                       AND NOT regexp_matches(x, '\\d[/.]\\d')),
                                 lambda x: regexp_replace(x, '^(.*?\\d+).*$', '\\1')) AS numbered,
                  regexp_extract_all(n.text, '{named}', 1) AS named,
                  o.kind, o.colour, t.relation_1 AS relation, t.scene_id, t.target_index,
                  hash(coalesce(o.kind, ''), CASE WHEN {names_colour} THEN o.colour END,
                       coalesce(t.signature, n.task_id)) AS sig_h
           FROM n JOIN qc_order q USING (answer_id)
           LEFT JOIN tasks t USING (task_id)
           LEFT JOIN objects o ON o.scene_id = t.scene_id AND o.obj_index = t.target_index""",
    )
    scratch.keep(
        con,
        "qc_tokens",
        "SELECT aid, unnest(tokens) AS token, unnest(generate_series(1, len(tokens))) AS i FROM qc_base",
    )
    # Per-answer word statistics: the word tables are small, the joins are on the token.
    scratch.keep(
        con,
        "qc_tok",
        """SELECT k.aid, count(*) FILTER (WHERE c.english) AS n_common,
                  count(*) FILTER (WHERE c.word IS NULL) AS n_unusual,
                  coalesce(bool_or(c.place), false) AS says_where
           FROM qc_tokens k LEFT JOIN qc_common c ON c.word = k.token
           GROUP BY 1""",
    )
    scratch.keep(
        con,
        "qc_seen",
        """SELECT k.aid, list(DISTINCT k.token) AS unseen FROM qc_tokens k JOIN qc_unseen u ON u.word = k.token
           GROUP BY 1""",
    )
    # The target named exactly, or (terms and words of 4+ letters) with one typo ("mugg", "caan")
    # in a word that is no English word ("block" is not a typo of "black"): the edit distance runs
    # only for the answers that name no term exactly, once per distinct (word, target).
    scratch.keep(
        con,
        "qc_named",
        """WITH exact AS MATERIALIZED (
               SELECT DISTINCT k.aid FROM qc_tokens k JOIN qc_base b USING (aid)
               JOIN qc_terms t ON t.kind = b.kind AND t.colour = b.colour AND t.term = k.token
           ), c AS (
               SELECT k.aid, k.token, b.kind, b.colour
               FROM (SELECT aid, kind, colour FROM qc_base WHERE aid NOT IN (SELECT aid FROM exact)) b
               JOIN qc_tokens k USING (aid) WHERE length(k.token) >= 4
                 AND k.token NOT IN (SELECT word FROM qc_dict)
           ), typo AS (
               SELECT DISTINCT w.token, w.kind, w.colour
               FROM (SELECT DISTINCT token, kind, colour FROM c) w
               JOIN qc_terms t ON t.kind = w.kind AND t.colour = w.colour AND length(t.term) >= 4
               WHERE damerau_levenshtein(w.token, t.term) <= 1
           )
           SELECT aid FROM exact
           UNION ALL
           SELECT DISTINCT c.aid FROM c JOIN typo USING (token, kind, colour)""",
    )
    # Another object of the answer's scene named exactly (a reference: "left of the bowl"). Only
    # ``off_topic`` reads it, and only for answers that do not name their target or say no place
    # word: the rest are not looked at.
    scratch.keep(
        con,
        "qc_scene",
        """WITH st AS (
               SELECT DISTINCT o.scene_id, o.obj_index, t.term
               FROM objects o JOIN qc_terms t ON t.kind = o.kind AND t.colour = o.colour
               WHERE o.scene_id IN (SELECT scene_id FROM qc_base)
           ), named AS (
               SELECT k.aid, k.token FROM qc_tokens k
               WHERE k.aid IN (SELECT aid FROM qc_base WHERE aid NOT IN (SELECT aid FROM qc_named)
                               UNION ALL SELECT aid FROM qc_tok WHERE NOT says_where)
                 AND k.token IN (SELECT term FROM qc_terms)
           )
           SELECT DISTINCT k.aid FROM named k JOIN qc_base b USING (aid)
           JOIN st ON st.scene_id = b.scene_id AND st.term = k.token AND st.obj_index <> b.target_index""",
    )
    # Labels: the numbered ones as found, the named ones when a word of the name is not ordinary.
    scratch.keep(
        con,
        "qc_label",
        """WITH c AS (SELECT aid, unnest(named) AS name FROM qc_base WHERE len(named) > 0),
           w AS (SELECT aid, name, unnest(string_split(trim(regexp_replace(lower(name), '[^a-z]+', ' ', 'g')), ' '))
                        AS word FROM c),
           odd AS (SELECT aid, name FROM w WHERE word <> '' AND word NOT IN (SELECT word FROM qc_common)),
           l AS (SELECT aid, unnest(numbered) AS label FROM qc_base WHERE len(numbered) > 0
                 UNION ALL SELECT aid, name || ' ' FROM odd)
           SELECT aid, list(DISTINCT trim(label) ORDER BY trim(label)) AS labels FROM l GROUP BY 1""",
    )
    # Another pair of the same HIT described instead: its target's kind and colour named, where
    # the answer names neither its own target nor that kind word as an object of its own scene.
    scratch.keep(
        con,
        "qc_sibling",
        """WITH miss AS (
               SELECT aid, assignment_id, position, scene_id FROM qc_base
               WHERE NOT blank AND aid NOT IN (SELECT aid FROM qc_named)
           ), own AS (
               SELECT DISTINCT o.scene_id, t.term FROM objects o JOIN qc_terms t ON t.kind = o.kind
               AND t.colour = o.colour WHERE o.scene_id IN (SELECT scene_id FROM miss)
           ), hit AS (
               SELECT m.aid, s.position AS other, s.kind, s.colour
               FROM miss m JOIN qc_base s ON s.assignment_id = m.assignment_id AND s.position <> m.position
               JOIN qc_terms t ON t.kind = s.kind AND t.colour = s.colour AND NOT t.colour_word
               JOIN qc_tokens k ON k.aid = m.aid AND k.token = t.term
               WHERE NOT EXISTS (SELECT 1 FROM own WHERE own.scene_id = m.scene_id AND own.term = t.term)
                 AND EXISTS (SELECT 1 FROM qc_terms c JOIN qc_tokens ck ON ck.token = c.term
                             WHERE ck.aid = m.aid AND c.kind = s.kind AND c.colour = s.colour AND c.colour_word)
           )
           SELECT aid, min(other) AS sibling_position, arg_min(colour || ' ' || kind, other) AS sibling_target
           FROM hit GROUP BY 1""",
    )
    # The sides each answer states, judged by meaning (one typo allowed in a word of 4+ letters
    # that is no English word: "rigth"; "its left" read from the reference's side; "on top",
    # "right next to" state no side): gold units are read against their relation, the other
    # answers against their peers'.
    skip_after = [(w, p) for w, ps in NOT_A_SIDE_AFTER.items() for p in ps]
    skip_before = [(w, n) for w, ns in NOT_A_SIDE_BEFORE.items() for n in ns]
    opposite = "CASE m.atom " + " ".join(f"WHEN '{a}' THEN '{b}'" for a, b in OPPOSITE_ATOMS.items()) + " END"
    scratch.keep(
        con,
        "qc_stated",
        f"""WITH rel_match AS (
               -- the words themselves, and (compared with each word only) the distinct typos
               SELECT word AS token, atom FROM qc_rel_words
               UNION
               SELECT t.token, w.atom
               FROM (SELECT DISTINCT token FROM qc_tokens
                     WHERE length(token) >= 4 AND token NOT IN (SELECT word FROM qc_dict)) t
               JOIN qc_rel_words w ON length(w.word) >= 4 AND abs(length(w.word) - length(t.token)) <= 1
                AND damerau_levenshtein(t.token, w.word) <= 1
           ), m AS (
               -- the words around each side word, read from the answer's word list (no self-join)
               SELECT k.aid, k.i, k.token, r.atom, b.tokens[k.i - 1] AS prev, b.tokens[k.i + 1] AS next,
                      (b.tokens[k.i + 1] = 'it' OR (b.tokens[k.i + 1] = 'of' AND b.tokens[k.i + 2] = 'it'))
                      AND len(list_filter(range(greatest(1, k.i - {COPULA_WINDOW}), k.i),
                                          lambda j: list_contains({_list(list(COPULAS))}, b.tokens[j])
                                                    AND coalesce(b.tokens[j - 1], '') <> 'it')) > 0 AS of_it
               FROM qc_tokens k JOIN rel_match r USING (token) JOIN qc_base b USING (aid)
           )
           SELECT DISTINCT m.aid,
                  CASE WHEN list_contains({_list(list(INVERTING_WORDS))}, m.prev) OR m.of_it
                       THEN coalesce({opposite}, m.atom) ELSE m.atom END AS atom
           FROM m
           WHERE NOT list_contains({_list([f"{w} {p}" for w, p in skip_after])}, m.token || ' ' || coalesce(m.prev, ''))
             AND NOT list_contains({_list([f"{w} {n}" for w, n in skip_before])},
                                   m.token || ' ' || coalesce(m.next, ''))""",
    )
    scratch.keep(
        con,
        "qc_rel",
        f"""WITH stated AS (
               SELECT * FROM qc_stated WHERE aid IN (SELECT aid FROM qc_base WHERE gold)
           ), need AS (
               SELECT b.aid, n.atom, {opposite.replace("m.atom", "n.atom")} AS opposite
               FROM qc_base b JOIN qc_rel_need n USING (relation) WHERE b.gold
           )
           -- a side also says "near": "left of the bowl" puts it next to the bowl
           SELECT n.aid, bool_and(s.atom IS NOT NULL) OR (bool_and(n.atom = 'near') AND count(a.aid) > 0)
                      AS relation_ok,
                  list(DISTINCT o.atom ORDER BY o.atom) FILTER (WHERE s.atom IS NULL AND o.atom IS NOT NULL)
                      AS opposed
           FROM need n LEFT JOIN stated s ON s.aid = n.aid AND s.atom = n.atom
           LEFT JOIN stated o ON o.aid = n.aid AND o.atom = n.opposite
           LEFT JOIN (SELECT DISTINCT aid FROM stated) a ON a.aid = n.aid
           GROUP BY 1""",
    )
    # Peers: each answer to a task of one relation to one reference that is no gold unit, against
    # the answers other workers gave the same task. Two answers disagree when one states a side
    # whose opposite the other states and they share no side ("left of" against "east of"), or
    # when both name other objects of the scene (by kind) and none in common. On tasks of several
    # clauses honest answers may each describe another clause, so those are not compared.
    sides = _list(list(OPPOSITE_ATOMS))
    scratch.keep(
        con,
        "qc_peer",
        f"""WITH a AS (
               SELECT b.aid, b.task_h, b.worker_h, b.scene_id, b.target_index
               FROM qc_base b JOIN tasks t USING (task_id)
               WHERE NOT b.gold AND NOT b.blank AND b.worker_h IS NOT NULL
                 AND t.n_relations = 1 AND b.relation <> 'between'
           ), peered AS (
               SELECT * FROM a WHERE task_h IN (SELECT task_h FROM a GROUP BY 1 HAVING count(DISTINCT worker_h) > 1)
           ), said AS (
               SELECT m.aid, list(m.atom) AS sides, list({opposite}) AS opposed
               FROM qc_stated m WHERE list_contains({sides}, m.atom) AND m.aid IN (SELECT aid FROM peered)
               GROUP BY 1
           ), refs AS (
               SELECT k.aid, list(DISTINCT o.obj_index) AS refs
               FROM peered p JOIN qc_tokens k USING (aid)
               JOIN objects o ON o.scene_id = p.scene_id AND o.obj_index <> p.target_index
               JOIN qc_terms t ON t.kind = o.kind AND t.colour = o.colour AND NOT t.colour_word AND t.term = k.token
               GROUP BY 1
           ), r AS (
               SELECT p.aid, p.task_h, p.worker_h, s.sides, s.opposed, f.refs
               FROM peered p LEFT JOIN said s USING (aid) LEFT JOIN refs f USING (aid)
           ), c AS (
               SELECT x.aid,
                      coalesce({_shared("x.sides", "y.opposed")} > 0 AND {_shared("x.sides", "y.sides")} = 0, false)
                      OR coalesce({_shared("x.refs", "y.refs")} = 0, false) AS conflict,
                      (x.sides IS NOT NULL AND y.sides IS NOT NULL) OR (x.refs IS NOT NULL AND y.refs IS NOT NULL)
                          AS compared
               FROM r x JOIN r y ON x.task_h = y.task_h AND x.worker_h <> y.worker_h
           )
           SELECT aid, count(*) FILTER (WHERE compared AND NOT conflict) AS peers_agree,
                  count(*) FILTER (WHERE conflict) AS peers_conflict
           FROM c GROUP BY 1""",
    )
    # Duplicates: an earlier answer with the same text by the same worker for a task it cannot
    # also describe (another target or relations), or by another worker (any task).
    scratch.keep(
        con,
        "qc_dup",
        f"""WITH k AS (
               SELECT aid, norm_h, sig_h, worker_h FROM qc_base WHERE NOT blank
           ), {_first_other("mine", ("norm_h", "worker_h"), "sig_h")}, {_first_other("text", ("norm_h",), "worker_h")}
           SELECT k.aid,
                  coalesce(CASE WHEN k.sig_h <> mine_1.a1 THEN mine_1.f1 ELSE mine_2.f2 END < k.aid
                           AND k.worker_h IS NOT NULL, false) AS dup_own_other_task,
                  coalesce(CASE WHEN k.worker_h <> text_1.a1 THEN text_1.f1 ELSE text_2.f2 END < k.aid
                           AND k.worker_h IS NOT NULL, false) AS dup_other_worker
           FROM k LEFT JOIN mine_1 USING (norm_h, worker_h) LEFT JOIN mine_2 USING (norm_h, worker_h)
           LEFT JOIN text_1 USING (norm_h) LEFT JOIN text_2 USING (norm_h)""",
    )
    # Near-duplicates: word-set Jaccard with earlier answers by other workers for the same task.
    # Sets whose sizes differ by more than the threshold allows cannot reach it (J <= min/max):
    # such pairs are not compared, which changes no flag.
    near, copy = config.near_duplicate_jaccard, config.copy_example_jaccard
    scratch.keep(
        con,
        "qc_words",
        """SELECT *, len(words) AS n FROM (
               SELECT aid, worker_h, batch_id, task_h, norm_h,
                      -- the first of each word (list_distinct is several times slower)
                      list_filter(tokens, lambda t, i: list_position(tokens, t) = i) AS words
               FROM qc_base WHERE NOT blank)""",
    )
    scratch.keep(
        con,
        "qc_near",
        f"""WITH c AS (
               SELECT x.aid, y.aid AS other, {_shared("x.words", "y.words")} AS i, x.n AS na, y.n AS nb
               FROM qc_words x JOIN qc_words y
                 ON x.task_h = y.task_h AND y.aid < x.aid AND x.worker_h IS DISTINCT FROM y.worker_h
                AND x.norm_h <> y.norm_h AND least(x.n, y.n) >= {near} * greatest(x.n, y.n)
           ), best AS (
               -- the most similar earlier answer; of equals, the earliest
               SELECT aid, arg_max(other, [i / (na + nb - i), -other]) AS other, max(i / (na + nb - i)) AS near_score
               FROM c WHERE i > 0 GROUP BY 1
           )
           SELECT best.aid, b.answer_id AS near_of, best.near_score
           FROM best JOIN qc_base b ON b.aid = best.other""",
    )
    # Copies of a batch's examples: the same Jaccard against each example's word set.
    scratch.keep(
        con,
        "qc_example",
        f"""WITH e AS (SELECT batch_id, example, list(DISTINCT token) AS words FROM qc_example_words GROUP BY 1, 2),
           c AS (
               SELECT w.aid, {_shared("w.words", "e.words")} AS i, w.n AS na, len(e.words) AS ne
               FROM qc_words w JOIN e USING (batch_id)
               WHERE least(w.n, len(e.words)) >= {copy} * greatest(w.n, len(e.words))
           )
           SELECT aid, max(i / (na + ne - i)) AS example_score FROM c GROUP BY 1""",
    )
    long_unusual = (
        f"n_words >= {config.duplicate_same_task_min_words} AND n_unusual >= {config.duplicate_min_unusual_words}"
    )
    con.execute(
        f"""CREATE TEMP VIEW qc_eval AS
        WITH b AS (
            SELECT b.* EXCLUDE (sig_h, norm_h, task_h, worker_h, tokens, numbered, named), len(b.tokens) AS n_words,
                   coalesce(t.n_common, 0) AS n_common, coalesce(t.n_unusual, 0) AS n_unusual,
                   coalesce(t.says_where, false) AS says_where,
                   coalesce(u.unseen, []) AS unseen, n.aid IS NOT NULL AS names_target,
                   s.aid IS NOT NULL AS names_other, coalesce(l.labels, []) AS labels,
                   g.sibling_position, g.sibling_target,
                   coalesce(r.relation_ok, false) AS relation_ok, coalesce(r.opposed, []) AS opposed,
                   coalesce(d.dup_own_other_task, false) AS dup_own_other_task,
                   coalesce(d.dup_other_worker, false) AS dup_other_worker,
                   x.near_of, x.near_score, e.example_score, m.sem_own, m.sem_other, m.sem_position,
                   coalesce(p.peers_agree, 0) AS peers_agree, coalesce(p.peers_conflict, 0) AS peers_conflict
            FROM qc_base b LEFT JOIN qc_tok t USING (aid) LEFT JOIN qc_seen u USING (aid)
            LEFT JOIN qc_named n USING (aid) LEFT JOIN qc_scene s USING (aid) LEFT JOIN qc_label l USING (aid)
            LEFT JOIN qc_sibling g USING (aid)
            LEFT JOIN qc_rel r USING (aid) LEFT JOIN qc_dup d USING (aid) LEFT JOIN qc_near x USING (aid)
            LEFT JOIN qc_example e USING (aid) LEFT JOIN qc_semantic m USING (answer_id)
            LEFT JOIN qc_peer p USING (aid)
        )
        SELECT b.*,
               no_text AS f_empty,
               NOT blank AND n_words < {config.min_words} AS f_too_short,
               n_words > {config.max_words} AS f_too_long,
               NOT blank AND (n_letters = 0
                   OR n_ascii_letters < {config.min_ascii_letter_share} * n_letters
                   OR n_common < {config.min_common_word_share} * n_words) AS f_not_english,
               NOT blank AND NOT names_target AS f_missing_target,
               NOT no_text AND (NOT (names_target OR names_other) OR len(labels) > 0
                   OR sibling_position IS NOT NULL OR NOT (says_where OR names_other)) AS f_off_topic,
               NOT names_target AND coalesce(sem_other - sem_own >= {config.semantic_margin}, false)
                   AS f_off_topic_semantic,
               len(unseen) > 0 AS f_mentions_unseen,
               n_words >= {config.duplicate_min_words} AND (
                   dup_own_other_task OR ({long_unusual} AND dup_other_worker)) AS f_duplicate,
               coalesce(near_score >= {config.near_duplicate_jaccard} AND {long_unusual}, false) AS f_near_duplicate,
               seconds IS NOT NULL AND seconds < {config.min_seconds_per_pair} AS f_too_fast,
               gold AND NOT no_text AND names_target AND NOT relation_ok AND len(opposed) > 0 AS f_failed_gold,
               gold AND NOT no_text AND names_target AND NOT relation_ok AND len(opposed) = 0 AS f_gold_unread
        FROM b"""
    )


_REASONS = {
    "empty": "'empty answer'",
    "too_short": "'too short: ' || n_words || ' word' || CASE WHEN n_words = 1 THEN '' ELSE 's' END "
    "|| ' (at least {min_words})'",
    "too_long": "'too long: ' || n_words || ' words (at most {max_words})'",
    "not_english": "'not English-like: ' || CASE WHEN n_ascii_letters < {ascii} * n_letters "
    "THEN CAST(round(100.0 * n_ascii_letters / greatest(n_letters, 1)) AS INTEGER) || '% of letters are a-z' "
    "ELSE n_common || ' of ' || n_words || ' words are common English words' END",
    "missing_target": "'does not name the moved object (' || coalesce(colour || ' ', '') || coalesce(kind, '?') || ')'",
    "off_topic_semantic": "'off-topic: reads like the task of pair ' || sem_position || ', not its own (similarity ' "
    "|| round(sem_other, 2) || ' to pair ' || sem_position || ', ' || round(sem_own, 2) || ' to its own)'",
    "mentions_unseen": "'mentions what the robot cannot see: ' || array_to_string(unseen, ', ')",
    "off_topic": "'off-topic: ' || CASE WHEN NOT (names_target OR names_other) "
    "THEN 'names no object of this pair' "
    "WHEN len(labels) > 0 THEN 'names objects this scene does not have (' || array_to_string(labels, ', ') || ')' "
    "WHEN sibling_position IS NOT NULL THEN 'describes pair ' || sibling_position || ' (the ' || sibling_target "
    "|| ') instead of this one' ELSE 'does not say where the object goes' END",
    "duplicate": "'duplicate of an earlier answer' || CASE WHEN dup_own_other_task "
    "THEN ' by the same worker for a different task' ELSE ' by another worker (a long, unusual text)' END",
    "near_duplicate": "'near-duplicate (' || CAST(round(100 * near_score) AS INTEGER) || '% similar) of answer ' "
    "|| near_of || ' by another worker'",
    "copy_of_example": "'copies the HIT''s example (' || CAST(round(100 * example_score) AS INTEGER) || '% similar)'",
    "too_fast": "'too fast: ' || round(seconds, 1) || ' s for the pair' || CASE WHEN seconds_estimated "
    "THEN ' (WorkTimeInSeconds / pairs)' ELSE '' END || ' (at least {min_seconds})'",
    "failed_gold": "'failed gold unit: says ' || array_to_string(opposed, ' and ') || ', the unit is ' "
    "|| coalesce(relation, '?')",
    "gold_unread": "'gold unit not read: states no side of ' || coalesce(relation, '?') || ' (a person should check)'",
    "model_check": "'the model''s placement for it satisfies the task in ' "
    "|| CAST(round(100 * model_success) AS INTEGER) || '% of its weight'",
}


def _condition(rule: str, config: QCConfig) -> str:
    if rule == "copy_of_example":
        return f"coalesce(example_score >= {config.copy_example_jaccard}, false)"
    if rule == "model_check":
        return f"coalesce(NOT model_success >= {MODEL_CHECK_PASS}, false)"  # as qc_model_checks.satisfied
    return f"f_{rule}"


def _failures(con: duckdb.DuckDBPyConnection, config: QCConfig, rules: dict[str, str], with_model: bool) -> None:
    """``qc_failed``: per answer, the list of rules it fails as ``{rule, action, reason}``, whether one
    of them rejects it and whether it failed its gold unit, with what the worker statistics need.

    The list is written in the order reasons are read (reject-level rules first, then by name),
    so the decisions join it as it is: no aggregate over the flags, no sort per answer.
    """
    if with_model:
        rules = {**rules, "model_check": "review"}
    settings = {
        "min_words": config.min_words,
        "max_words": config.max_words,
        "ascii": config.min_ascii_letter_share,
        "min_seconds": config.min_seconds_per_pair,
    }
    items = [
        f"CASE WHEN {_condition(rule, config)} THEN {{'rule': '{rule}', 'action': '{action}', "
        f"'reason': {_REASONS[rule].format(**settings)}}} END"
        for rule, action in sorted(rules.items(), key=lambda item: (item[1], item[0]))
    ]
    listed = f"list_filter([{', '.join(items)}], lambda f: f IS NOT NULL)" if items else "[]"
    failures = verification.waived_failures_sql(listed)
    model = "m.success" if with_model else "CAST(NULL AS DOUBLE)"
    scratch.keep(
        con,
        "qc_failed",
        f"""SELECT *, gold AND NOT rejected AND names_target AND relation_ok AS gold_passed,
                   gold AND (rejected OR f_failed_gold) AS gold_missed,
                   peers_agree > peers_conflict AS peer_agreed,
                   peers_conflict >= {PEER_MAJORITY} AND peers_conflict > peers_agree AS peer_disagreed
            FROM (SELECT *, list_contains(list_transform(failures, lambda f: f.action), 'reject') AS rejected
            FROM (SELECT aid, answer_id, assignment_id, position, worker_id, source, seconds, gold, f_empty,
                         f_failed_gold, names_target, relation_ok, peers_agree, peers_conflict,
                         {failures} AS failures
                  FROM (SELECT e.*, {model} AS model_success FROM qc_eval e
                        {"LEFT JOIN qc_model_scores m USING (answer_id)" if with_model else ""}) e
                  LEFT JOIN qc_verify_instructions v USING (answer_id)))""",
    )


def _flags(con: duckdb.DuckDBPyConnection, run_id: int) -> dict[str, int]:
    """``qc_flags``: one row per (answer, failed rule); the number of failures per rule."""
    con.execute("DELETE FROM qc_flags")
    con.execute(
        f"""INSERT INTO qc_flags
            SELECT {run_id}, answer_id, assignment_id, f.rule, f.action, f.reason
            FROM (SELECT answer_id, assignment_id, unnest(failures) AS f FROM qc_failed)"""
    )
    return dict(con.execute("SELECT rule, count(*) FROM qc_flags GROUP BY 1 ORDER BY 1").fetchall())


def beta_below(threshold: float, successes: int, failures: int) -> float:
    """P(p < threshold) under the posterior Beta(1 + successes, 1 + failures) of a rate p after
    a uniform prior: with integer parameters, P(Binomial(n, threshold) >= a) for a = 1 +
    successes and n = 1 + successes + failures (summed in log space, exact for any counts)."""
    if threshold <= 0.0:
        return 0.0
    if threshold >= 1.0:
        return 1.0
    a, n = 1 + successes, 1 + successes + failures
    log_t, log_u = math.log(threshold), math.log1p(-threshold)
    terms = [
        math.lgamma(n + 1) - math.lgamma(j + 1) - math.lgamma(n - j + 1) + j * log_t + (n - j) * log_u
        for j in range(a, n + 1)
    ]
    top = max(terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in terms))


def _unreliable_verifier(config: QCConfig) -> Callable[[int, int], bool]:
    """Whether a verifier's verify gold record (placed right, placed wrong) flags them: the test
    ``_workers`` applies, so a flagged verifier's placements count for no instruction."""

    def unreliable(passed: int, missed: int) -> bool:
        return (
            passed + missed >= config.worker_min_gold
            and beta_below(config.worker_min_gold_agreement, passed, missed) > config.worker_confidence
        )

    return unreliable


def _worker_evidence(con: duckdb.DuckDBPyConnection, config: QCConfig) -> None:
    """``qc_worker_evidence``: per worker, the posterior probability that their accuracy is under
    ``worker_min_gold_agreement`` and that their share of reject-level answers is over
    ``worker_max_failure_rate``.

    Accuracy is read from the gold units (passed against missed; unread units count for neither)
    and from agreement with peers (answers that most of the other workers on the same task agree
    with against those that ``PEER_MAJORITY`` or more of them contradict, ``qc_peer``): one
    beta-binomial posterior over both. One row per worker, computed in Python: workers are few
    beside answers.

    From the verification round (``qc_verify_workers``): ``p_misplacing``, that a verifier places
    verify gold units right less often than ``worker_min_gold_agreement`` (placed right against
    placed wrong or "cannot follow"), and ``p_unfollowed``, that a writer's instructions are
    followed less often than ``worker_min_followed`` (verifications that succeeded against the
    others)."""
    rows = con.execute(
        """WITH f AS (SELECT worker_id, count(*) FILTER (WHERE gold_passed) AS passed,
                             count(*) FILTER (WHERE gold_missed) AS missed,
                             count(*) FILTER (WHERE peer_agreed) AS agreed,
                             count(*) FILTER (WHERE peer_disagreed) AS disagreed,
                             count(*) FILTER (WHERE NOT rejected) AS ok, count(*) FILTER (WHERE rejected) AS failed
                      FROM qc_failed WHERE worker_id IS NOT NULL GROUP BY 1)
           SELECT worker_id, coalesce(passed, 0), coalesce(missed, 0), coalesce(agreed, 0), coalesce(disagreed, 0),
                  coalesce(ok, 0), coalesce(failed, 0), coalesce(vg_passed, 0), coalesce(vg_missed, 0),
                  coalesce(n_followed, 0), coalesce(n_verified, 0) - coalesce(n_followed, 0)
           FROM f FULL JOIN qc_verify_workers USING (worker_id)"""
    ).fetchall()
    _words_table(
        con,
        "qc_worker_evidence",
        [
            (
                worker,
                passed,
                missed,
                agreed,
                disagreed,
                beta_below(config.worker_min_gold_agreement, passed + agreed, missed + disagreed),
                1.0 - beta_below(config.worker_max_failure_rate, failed, ok),
                vg_passed,
                vg_missed,
                beta_below(config.worker_min_gold_agreement, vg_passed, vg_missed),
                followed,
                unfollowed,
                beta_below(config.worker_min_followed, followed, unfollowed),
            )
            for worker, passed, missed, agreed, disagreed, ok, failed, vg_passed, vg_missed, followed, unfollowed in (
                rows
            )
        ],
        "worker_id VARCHAR, gold_passed INTEGER, gold_missed INTEGER, peers_agreed INTEGER, peers_disagreed INTEGER, "
        "p_inaccurate DOUBLE, p_failing DOUBLE, vg_passed INTEGER, vg_missed INTEGER, p_misplacing DOUBLE, "
        "followed INTEGER, unfollowed INTEGER, p_unfollowed DOUBLE",
    )


def _workers(con: duckdb.DuckDBPyConnection, config: QCConfig, run_id: int) -> None:
    """``qc_workers``: each worker's statistics, and a flag only where the evidence is strong."""
    _worker_evidence(con, config)
    confidence = config.worker_confidence
    con.execute("DELETE FROM qc_workers")
    con.execute(
        f"""INSERT INTO qc_workers BY NAME
        WITH a AS (
            SELECT worker_id, any_value(source) AS source, count(DISTINCT assignment_id) AS n_assignments,
                   count(*) AS n_answers, count(*) FILTER (WHERE rejected) AS n_failed,
                   median(seconds) AS median_seconds,
                   count(*) FILTER (WHERE gold) AS n_gold,
                   count(*) FILTER (WHERE gold_passed) AS n_gold_passed
            FROM qc_failed
            WHERE worker_id IS NOT NULL
            GROUP BY 1
        ), w AS (  -- writers and verifiers (qc_verify_workers): one row per worker
            SELECT worker_id, coalesce(a.source, v.source) AS source,
                   coalesce(n_assignments, 0) + coalesce(v_assignments, 0) AS n_assignments,
                   coalesce(n_answers, 0) AS n_answers, coalesce(n_failed, 0) AS n_failed, median_seconds,
                   coalesce(n_gold, 0) AS n_gold, coalesce(n_gold_passed, 0) AS n_gold_passed,
                   coalesce(n_verifications, 0) AS n_verifications, v_median_seconds AS verify_median_seconds,
                   coalesce(n_verified, 0) AS n_verified, coalesce(n_followed, 0) AS n_followed
            FROM a FULL JOIN qc_verify_workers v USING (worker_id)
        ), s AS (
            SELECT *, coalesce(n_failed / nullif(n_answers, 0), 0) AS failure_rate,
                   CASE WHEN n_gold > 0 THEN n_gold_passed / n_gold END AS gold_agreement,
                   vg_passed + vg_missed AS n_verify_gold, vg_passed AS n_verify_gold_passed,
                   CASE WHEN vg_passed + vg_missed > 0 THEN vg_passed / (vg_passed + vg_missed) END
                       AS verify_gold_agreement,
                   CASE WHEN n_verified > 0 THEN n_followed / n_verified END AS followed_rate
            FROM w JOIN qc_worker_evidence USING (worker_id)
        ), r AS (
            SELECT *, list_filter([
                CASE WHEN n_answers >= {config.worker_min_answers} AND p_failing > {confidence}
                     THEN 'failure rate: ' || n_failed || ' of ' || n_answers || ' answers rejected, P(rate > '
                          || CAST(round(100 * {config.worker_max_failure_rate}) AS INTEGER) || '%) = '
                          || round(p_failing, 3) END,
                CASE WHEN gold_passed + gold_missed >= {config.worker_min_gold} AND gold_missed > 0
                          AND p_inaccurate > {confidence}
                     THEN 'gold: ' || gold_passed || ' of ' || (gold_passed + gold_missed) || ' units passed, '
                          || CASE WHEN peers_agreed + peers_disagreed > 0
                                  THEN 'peers: ' || peers_disagreed || ' of ' || (peers_agreed + peers_disagreed)
                                       || ' pairs contradicted by the other workers, ' ELSE '' END
                          || 'P(accuracy < ' || CAST(round(100 * {config.worker_min_gold_agreement}) AS INTEGER)
                          || '%) = ' || round(p_inaccurate, 3) END,
                CASE WHEN n_answers >= {config.worker_min_answers}
                          AND median_seconds < {config.worker_min_median_seconds}
                     THEN 'median ' || round(median_seconds, 1) || ' s per pair (under '
                          || {config.worker_min_median_seconds} || ' s)' END,
                CASE WHEN vg_passed + vg_missed >= {config.worker_min_gold} AND p_misplacing > {confidence}
                     THEN 'verify gold: ' || vg_passed || ' of ' || (vg_passed + vg_missed) || ' units placed right, '
                          || 'P(accuracy < ' || CAST(round(100 * {config.worker_min_gold_agreement}) AS INTEGER)
                          || '%) = ' || round(p_misplacing, 3) END,
                CASE WHEN n_verified >= {config.worker_min_answers} AND p_unfollowed > {confidence}
                     THEN 'instructions followed: ' || n_followed || ' of ' || n_verified || ' verifications, '
                          || 'P(rate < ' || CAST(round(100 * {config.worker_min_followed}) AS INTEGER)
                          || '%) = ' || round(p_unfollowed, 3) END], lambda x: x IS NOT NULL) AS why
            FROM s
        )
        SELECT worker_id, {run_id} AS run_id, source, n_assignments, n_answers, n_failed, failure_rate,
               median_seconds, n_gold, n_gold_passed, gold_agreement, len(why) > 0 AS flagged,
               array_to_string(why, '; ') AS flag_reasons,
               n_verifications, verify_median_seconds, n_verify_gold, n_verify_gold_passed, verify_gold_agreement,
               n_verified, n_followed, followed_rate
        FROM r"""
    )


def _ordered_string_agg(value: str, order: str, sep: str, where: str = "true") -> str:
    """SQL aggregate: ``string_agg(value, sep ORDER BY order)`` over the rows where ``where`` holds
    (NULL when there are none), as a sorted list of structs: DuckDB's ordered aggregate sorts
    every group apart and is about twice as slow here."""
    pairs = f"list({{'k': {order}, 'v': {value}}}) FILTER (WHERE {where} AND {value} IS NOT NULL)"
    return f"nullif(array_to_string(list_transform(list_sort({pairs}), lambda x: x.v), '{sep}'), '')"


def _decide(con: duckdb.DuckDBPyConnection, config: QCConfig, run_id: int, now: datetime) -> dict[str, int]:
    # Each answer by its own failures and its worker first (qc_pre), then the assignments, then
    # the answers again, since a rejected assignment or a person's approval changes them.
    scratch.keep(
        con,
        "qc_pre",
        """SELECT *, concat_ws('; ', own, CASE WHEN flagged THEN 'worker flagged: ' || flag_reasons END) AS reasons
        FROM (SELECT f.answer_id, f.assignment_id, f.position,
                     CASE WHEN f.rejected THEN 'reject'
                          WHEN len(f.failures) > 0 OR coalesce(w.flagged, false) THEN 'review'
                          ELSE 'approve' END AS decision,
                     nullif(array_to_string(list_transform(f.failures, lambda x: x.reason), '; '), '') AS own,
                     coalesce(w.flagged, false) AS flagged, w.flag_reasons
              FROM qc_failed f LEFT JOIN qc_workers w USING (worker_id))""",
    )
    con.execute("DELETE FROM qc_decisions")
    # A pair says "worker flagged" only: the assignment gives the worker's reasons once, at the end.
    pair_reasons = _ordered_string_agg(
        "'pair ' || position || ': ' || concat_ws('; ', own, CASE WHEN flagged THEN 'worker flagged' END)",
        "position",
        " | ",
        "decision <> 'approve'",
    )
    verify_decision, verify_reasons = verification.assignment_decision_sql(
        config.worker_min_gold, config.worker_confidence
    )
    con.execute(
        f"""INSERT INTO qc_decisions
        WITH d AS (
            SELECT assignment_id, count(*) AS n_answers,
                   count(*) FILTER (WHERE decision = 'reject') AS n_rejected,
                   count(*) FILTER (WHERE decision = 'review') AS n_review,
                   {pair_reasons} AS reasons
            FROM qc_pre
            GROUP BY 1
        ), q AS (
            SELECT quarantine_key AS assignment_id, string_agg(reason, '; ' ORDER BY position) AS reasons
            FROM ingest_quarantine GROUP BY 1
        ), r AS (
            SELECT s.assignment_id, coalesce(d.n_answers, 0) AS n_answers, coalesce(d.n_rejected, 0) AS n_rejected,
                   coalesce(d.n_review, 0) AS n_review, d.reasons, q.reasons AS quarantine, w.flagged, w.flag_reasons,
                   o.decision AS o_decision, o.reason AS o_reason, va.* EXCLUDE (assignment_id),
                   e.vg_passed, e.vg_missed, e.p_misplacing
            FROM assignments s LEFT JOIN d USING (assignment_id) LEFT JOIN q USING (assignment_id)
            LEFT JOIN qc_workers w ON w.worker_id = s.worker_id
            LEFT JOIN qc_overrides o USING (assignment_id)
            LEFT JOIN qc_verify_assignments va USING (assignment_id)  -- set for verify assignments only
            LEFT JOIN qc_worker_evidence e ON e.worker_id = s.worker_id
        )
        SELECT assignment_id, {run_id},
               CASE WHEN o_decision IS NOT NULL THEN o_decision
                    WHEN va_units IS NOT NULL THEN {verify_decision}
                    WHEN n_answers > 0 AND n_rejected >= {config.assignment_reject_share} * n_answers THEN 'reject'
                    WHEN n_answers = 0 OR n_rejected + n_review > 0 OR quarantine IS NOT NULL
                         OR coalesce(flagged, false) THEN 'review'
                    ELSE 'approve' END,
               CASE WHEN o_decision IS NOT NULL THEN 'decided by a person: ' || o_reason
                    WHEN va_units IS NOT NULL THEN {verify_reasons}
                    ELSE concat_ws(' | ',
                        CASE WHEN n_answers = 0 THEN 'no answer could be mapped to a task' END,
                        CASE WHEN n_answers > 0 AND n_rejected >= {config.assignment_reject_share} * n_answers
                             THEN n_rejected || ' of ' || n_answers || ' answers rejected' END,
                        reasons,
                        CASE WHEN quarantine IS NOT NULL THEN 'quarantined: ' || quarantine END,
                        CASE WHEN flagged THEN 'worker flagged: ' || flag_reasons END)
               END,
               coalesce(va_units, n_answers), n_rejected, n_review, o_decision IS NOT NULL
        FROM r"""
    )
    # Answers follow a rejected assignment; a person's approval approves what no rule rejected.
    con.execute("DELETE FROM qc_answer_decisions")
    con.execute(
        f"""INSERT INTO qc_answer_decisions
        SELECT p.answer_id, p.assignment_id, {run_id},
               CASE WHEN d.decision = 'reject' THEN 'reject'
                    WHEN d.overridden AND d.decision = 'approve' AND p.decision = 'review' THEN 'approve'
                    ELSE p.decision END,
               CASE WHEN d.decision = 'reject' AND p.decision <> 'reject'
                      THEN concat_ws('; ', nullif(p.reasons, ''), 'assignment rejected')
                    WHEN d.overridden AND d.decision = 'approve' AND p.decision = 'review'
                      THEN concat_ws('; ', nullif(p.reasons, ''), 'approved by a person')
                    ELSE p.reasons END
        FROM qc_pre p LEFT JOIN qc_decisions d USING (assignment_id)"""
    )
    con.execute(f"INSERT INTO qc_decision_history SELECT {run_id}, assignment_id, decision, reasons FROM qc_decisions")
    counts = dict(con.execute("SELECT decision, count(*) FROM qc_decisions GROUP BY 1").fetchall())
    return {
        "n_answers": con.execute("SELECT count(*) FROM qc_answer_decisions").fetchone()[0],
        "n_assignments": sum(counts.values()),
        "approve": counts.get("approve", 0),
        "reject": counts.get("reject", 0),
        "review": counts.get("review", 0),
        "flagged": con.execute("SELECT count(*) FROM qc_workers WHERE flagged").fetchone()[0],
    }


def _store_model_checks(con: duckdb.DuckDBPyConnection, run_id: int, checkpoint: str) -> None:
    """Record the execution check (its failures are flags of the rule ``model_check``, for review only)."""
    con.execute("DELETE FROM qc_model_checks")
    con.execute(
        f"INSERT INTO qc_model_checks SELECT answer_id, ?, ?, success, success >= {MODEL_CHECK_PASS} "
        "FROM qc_model_scores ORDER BY answer_id",
        [run_id, checkpoint],
    )


def model_execution_check(
    workspace: Workspace,
    checkpoint: str,
    answers: list[tuple[str, str, str]],
    device: str = "cpu",
    on_batch: Callable[[int], None] | None = None,
) -> dict[str, float]:
    """Success of the model's placement for each (answer_id, task_id, text) it can run: the weight
    of its particles that satisfy the task's program (``paragon.evaluation.placements_for``, one
    seeded forward pass). Answers without text are left out (the model has nothing to read). A
    review signal only, never a rejection.
    """
    try:
        from paragon import placements_for
    except ImportError as error:  # the model package is optional for the data side
        raise ValueError(f"qc --with-model needs the paragon model package: {error}") from error
    runnable = [a for a in answers if a[2].strip()]
    scores = placements_for(
        workspace, checkpoint, [a[1] for a in runnable], [a[2] for a in runnable], device=device, on_batch=on_batch
    )
    return {answer_id: float(s) for (answer_id, _, _), s in zip(runnable, scores)}


def write_decisions(
    workspace: Workspace, out: Path, plain: Path | None = None, include_decided: bool = False
) -> dict[str, Any]:
    """Write the current decisions: MTurk's upload format to ``out``, a plain CSV to ``plain``.

    The upload file is the batch-results CSV again (each assignment's latest row as ingested,
    every column of its file, columns of several files merged in first-seen order) with ``x`` in
    Approve for approved assignments and, in Reject, the message the worker reads
    (``paragon_data.feedback``, never QC's internal reasons) for rejected ones; assignments to
    review get neither. By default only assignments MTurk still shows as Submitted are written
    (MTurk cannot take a second decision); ``include_decided`` writes all of them. The plain CSV
    (default: ``out`` with ``.plain.csv``) has one row per assignment: ids, channel, source,
    status, decision, reasons and answer counts, for platforms other than MTurk.

    Both files hold worker text: every cell goes through ``csv_safety`` (a text starting like a
    spreadsheet formula gets a leading quote; MTurk's ids never do, so the upload still matches).
    Each file is written atomically.
    """
    from paragon_data.csv_safety import csv_text
    from paragon_data.feedback import assignment_messages
    from paragon_data.ingest.sources import source_rows
    from paragon_data.workspace import atomic_write_text

    plain = plain if plain is not None else out.with_name(out.stem + ".plain.csv")
    with workspace.connect(read_only=True) as con:
        where = "" if include_decided else "WHERE coalesce(a.status, 'Submitted') = 'Submitted'"
        rows = con.execute(
            f"""SELECT a.assignment_id, a.hit_id, a.worker_id, a.batch_id, a.channel, a.source, a.status,
                       d.decision, d.reasons, d.n_answers, d.n_rejected, d.n_review, a.file_sha256, a.row_number
                FROM assignments a JOIN qc_decisions d USING (assignment_id)
                {where}
                ORDER BY a.file_sha256, a.row_number"""
        ).fetchall()
        wanted: dict[str, list[int]] = {}
        for row in rows:
            wanted.setdefault(row[12], []).append(row[13])
        raw_rows = {sha: source_rows(workspace, con, sha, numbers) for sha, numbers in wanted.items()}
        feedback = assignment_messages(con, [row[0] for row in rows if row[7] == "reject"])
    header: dict[str, None] = {}
    records = []
    for row in rows:
        raw = raw_rows[row[12]].get(row[13]) or {"AssignmentId": row[0], "HITId": row[1], "WorkerId": row[2]}
        raw = {k: ("" if v is None else str(v)) for k, v in raw.items() if k not in ("Approve", "Reject")}
        for key in raw:
            header.setdefault(key)
        decision = row[7]
        raw["Approve"] = "x" if decision == "approve" else ""
        raw["Reject"] = feedback[row[0]] if decision == "reject" else ""
        records.append(raw)
    columns = [*header, "Approve", "Reject"]
    upload = [columns, *([record.get(c, "") for c in columns] for record in records)]
    atomic_write_text(out, csv_text(upload, quote_all=True, line_end="\r\n"))
    plain_columns = [
        "assignment_id", "hit_id", "worker_id", "batch_id", "channel", "source", "status", "decision", "reasons",
        "n_answers", "n_rejected", "n_review",
    ]  # fmt: skip
    atomic_write_text(plain, csv_text([plain_columns, *(row[:12] for row in rows)]))
    counts: dict[str, int] = {}
    for row in rows:
        counts[row[7]] = counts.get(row[7], 0) + 1
    return {"mturk": out, "plain": plain, "assignments": len(rows), "decisions": counts}


def set_override(workspace: Workspace, assignment_id: str, decision: str, reason: str) -> None:
    """Record a person's decision for an assignment; it wins over the rules from the next ``qc`` on."""
    if decision not in ("approve", "reject"):
        raise ValueError(f"decision {decision!r}: expected approve or reject")
    with workspace.connect() as con:
        if not con.execute("SELECT count(*) FROM assignments WHERE assignment_id = ?", [assignment_id]).fetchone()[0]:
            raise ValueError(f"no assignment {assignment_id!r} in this workspace")
        con.execute(
            "INSERT OR REPLACE INTO qc_overrides VALUES (?, ?, ?, ?)",
            [assignment_id, decision, reason or "reviewed", datetime.now(timezone.utc).replace(tzinfo=None)],
        )


def simulated_crowd_scores(workspace: Workspace, simulated_workers: Path) -> dict[str, Any]:
    """Precision and recall of QC against the planted bad workers of ``simulate-workers``.

    The truth is ``simulated_workers.json`` (kind ``good`` or a bad kind); only workers that
    answered count. Two readings of "caught":

    * ``assignments``: QC flagged the worker or rejected one of its assignments (what the worker
      feels on MTurk);
    * ``answers``: QC flagged the worker or rejected any one of its answers (stricter: a good
      worker's single vague answer to a gold unit counts against precision).
    """
    truth = {wid: info["kind"] for wid, info in json.loads(Path(simulated_workers).read_text())["workers"].items()}
    with workspace.connect(read_only=True) as con:
        rows = con.execute(
            """SELECT w.worker_id, w.flagged, coalesce(s.n, 0) > 0, coalesce(r.n, 0) > 0
               FROM qc_workers w
               LEFT JOIN (SELECT a.worker_id, count(*) AS n FROM qc_decisions d JOIN assignments a USING (assignment_id)
                          WHERE d.decision = 'reject' GROUP BY 1) s USING (worker_id)
               LEFT JOIN (SELECT a.worker_id, count(*) AS n FROM qc_answer_decisions d JOIN answers a USING (answer_id)
                          WHERE d.decision = 'reject' GROUP BY 1) r USING (worker_id)"""
        ).fetchall()
    rows = [r for r in rows if r[0] in truth]
    bad = {r[0] for r in rows if truth[r[0]] != "good"}
    out: dict[str, Any] = {"workers": len(rows), "bad_workers": len(bad)}
    for name, index in (("assignments", 2), ("answers", 3)):
        caught = {r[0] for r in rows if r[1] or r[index]}
        tp, fp, fn = len(caught & bad), len(caught - bad), len(bad - caught)
        by_kind: dict[str, list[int]] = {}
        for wid, *_ in rows:
            counts = by_kind.setdefault(truth[wid], [0, 0])
            counts[0] += int(wid in caught)
            counts[1] += 1
        out[name] = {
            "true_positives": tp,
            "false_positives": fp,
            "false_negatives": fn,
            "precision": tp / (tp + fp) if tp + fp else None,
            "recall": tp / (tp + fn) if tp + fn else None,
            "caught_by_kind": {k: f"{v[0]}/{v[1]}" for k, v in sorted(by_kind.items())},
        }
    return out
