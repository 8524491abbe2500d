"""The QC rules as SQL over the workspace: the word tables they join, ``qc_eval`` (what every rule
needs per answer), the failures per answer with their reasons, and ``qc_flags``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import duckdb

from paragon_data import scratch, verification
from paragon_data.catalog import KINDS, PALETTE
from paragon_data.config import QCConfig
from paragon_data.lexicon import common_words, dictionary_words
from paragon_data.qc.model_check import MODEL_CHECK_PASS
from paragon_data.qc.sql import first_other, shared, sql_list, words_table
from paragon_data.qc.words import ENGLISH_WORDS, LABEL_HEADS, UNITS, colour_terms, kind_terms, normalise, regex_words
from paragon_data.relations import (
    COPULA_WINDOW,
    COPULAS,
    INVERTING_WORDS,
    NOT_A_SIDE_AFTER,
    NOT_A_SIDE_BEFORE,
    OPPOSITE_ATOMS,
    PLACE_WORDS,
    RELATION_ATOMS,
    RELATION_WORDS,
)
from paragon_data.workspace import Workspace, WorkspaceError, table_exists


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


# Peers who must contradict an answer, and outnumber those who agree with it, before it counts
# against its writer: with one peer, which of the two is wrong is unknown.
PEER_MAJORITY = 2


def prepare_tables(
    con: duckdb.DuckDBPyConnection,
    config: QCConfig,
    examples: list,
    targets: list,
    model_scores: dict[str, float],
    semantic: list[tuple[str, float | None, float | None, int | None]],
) -> None:
    """Small word tables the rules join against, the model execution check's scores and the
    semantic check's similarities."""
    words_table(
        con,
        "qc_terms",
        [(kind, colour, term, False) for kind, colour in targets for term in kind_terms(kind)]
        + [(kind, colour, term, True) for kind, colour in targets for term in colour_terms(colour)],
        "kind VARCHAR, colour VARCHAR, term VARCHAR, colour_word BOOLEAN",
    )
    words_table(
        con,
        "qc_example_words",
        sorted({(b, i, w) for i, (b, t) in enumerate(examples) for w in normalise(t).split()}),
        "batch_id VARCHAR, example INTEGER, token VARCHAR",
    )
    words_table(con, "qc_rel_words", sorted((w, a) for w, atoms in RELATION_WORDS.items() for a in atoms),
                 "word VARCHAR, atom VARCHAR")  # fmt: skip
    words_table(con, "qc_rel_need", sorted((r, a) for r, atoms in RELATION_ATOMS.items() for a in atoms),
                 "relation VARCHAR, atom VARCHAR")  # fmt: skip
    # One table of the word lists the per-answer statistics count, so that they take one join:
    # the English list (not_english), ordinary words (too common for a text to be unusual for
    # using them) and words that say where an object goes.
    place, ordinary = set(RELATION_WORDS) | set(PLACE_WORDS), common_words() | ENGLISH_WORDS
    words_table(
        con,
        "qc_common",
        [(w, w in ENGLISH_WORDS, w in place) for w in sorted(ordinary | place)],
        "word VARCHAR, english BOOLEAN, place BOOLEAN",
    )
    # Words no typo can come from: a real word is what its writer meant.
    words_table(con, "qc_dict", [(w,) for w in sorted(dictionary_words() | ENGLISH_WORDS)], "word VARCHAR")
    words_table(con, "qc_unseen", [(w.lower(),) for w in config.unseen_words], "word VARCHAR")
    words_table(con, "qc_model_scores", sorted(model_scores.items()), "answer_id VARCHAR, success DOUBLE")
    words_table(
        con, "qc_semantic", semantic, "answer_id VARCHAR, sem_own DOUBLE, sem_other DOUBLE, sem_position INTEGER"
    )


def evaluate_rules(con: duckdb.DuckDBPyConnection, config: QCConfig) -> None:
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
    placeholder = sql_list(["{}", "n/a", "na", "none", "null", "nil", "-", "."])
    kinds = regex_words([t for kind in KINDS for t in kind_terms(kind)])
    # Object labels no scene of ours has: a number after an object word ("block 6", "number 3"),
    # "the 6 block", or a capitalised name before one ("the Heineken block"); numbers followed by
    # a unit are distances ("2 inches"), and names made of ordinary words are not labels.
    heads = regex_words([t for kind in KINDS for t in kind_terms(kind)] + list(LABEL_HEADS))
    numbered = f"\\b(?:{heads})\\s*#?\\s*\\d+(?:[/.]\\d+)?\\b(?:\\s+[a-z]+)?|\\bthe\\s+\\d+\\s+(?:{kinds})\\b"
    named = f"([A-Z][A-Za-z'']*(?:[ -]+[A-Z][A-Za-z'']*)*)\\s+(?:{kinds})\\b"
    # What a text can tell apart, for duplicates: the target's kind and the relations, and its
    # colour only where the text names it ("take the jenga block and place it below a lego
    # brick" fits two pairs whose jenga blocks differ only in colour).
    names_colour = (
        "CASE o.colour "
        + " ".join(
            f"WHEN '{c.name}' THEN list_has_any(string_split(n.norm, ' '), {sql_list(colour_terms(c.name))})"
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
                                             lambda x: NOT list_contains({sql_list(list(UNITS))},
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
                                          lambda j: list_contains({sql_list(list(COPULAS))}, b.tokens[j])
                                                    AND coalesce(b.tokens[j - 1], '') <> 'it')) > 0 AS of_it
               FROM qc_tokens k JOIN rel_match r USING (token) JOIN qc_base b USING (aid)
           )
           SELECT DISTINCT m.aid,
                  CASE WHEN list_contains({sql_list(list(INVERTING_WORDS))}, m.prev) OR m.of_it
                       THEN coalesce({opposite}, m.atom) ELSE m.atom END AS atom
           FROM m
           WHERE NOT list_contains({sql_list([f"{w} {p}" for w, p in skip_after])},
                                   m.token || ' ' || coalesce(m.prev, ''))
             AND NOT list_contains({sql_list([f"{w} {n}" for w, n in skip_before])},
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
    sides = sql_list(list(OPPOSITE_ATOMS))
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
                      coalesce({shared("x.sides", "y.opposed")} > 0 AND {shared("x.sides", "y.sides")} = 0, false)
                      OR coalesce({shared("x.refs", "y.refs")} = 0, false) AS conflict,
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
           ), {first_other("mine", ("norm_h", "worker_h"), "sig_h")}, {first_other("text", ("norm_h",), "worker_h")}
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
               SELECT x.aid, y.aid AS other, {shared("x.words", "y.words")} AS i, x.n AS na, y.n AS nb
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
               SELECT w.aid, {shared("w.words", "e.words")} AS i, w.n AS na, len(e.words) AS ne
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


def find_failures(con: duckdb.DuckDBPyConnection, config: QCConfig, rules: dict[str, str], with_model: bool) -> None:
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


def store_flags(con: duckdb.DuckDBPyConnection, run_id: int) -> dict[str, int]:
    """``qc_flags``: one row per (answer, failed rule); the number of failures per rule."""
    con.execute("DELETE FROM qc_flags")
    con.execute(
        f"""INSERT INTO qc_flags
            SELECT {run_id}, answer_id, assignment_id, f.rule, f.action, f.reason
            FROM (SELECT answer_id, assignment_id, unnest(failures) AS f FROM qc_failed)"""
    )
    return dict(con.execute("SELECT rule, count(*) FROM qc_flags GROUP BY 1 ORDER BY 1").fetchall())
