"""Quality control of collected instructions: named rules, worker statistics, decisions.

The package's modules, in the order a run uses them: ``words`` (the vocabulary the rules match),
``sql`` (statement builders), ``rules`` (the rules and their failures), ``workers`` (worker
evidence and statistics), ``decisions`` (answers, assignments, overrides, upload files),
``model_check`` (``qc --with-model``), ``run`` (``run_qc``, one run in one transaction) and
``crowd_scores`` (QC against the simulated crowd's planted workers).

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

Workers are judged by evidence (``qc.workers``): a beta-binomial posterior (uniform prior)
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

from paragon_data.qc.crowd_scores import simulated_crowd_scores
from paragon_data.qc.decisions import set_override, write_decisions
from paragon_data.qc.model_check import MODEL_CHECK_PASS, model_execution_check
from paragon_data.qc.rules import PEER_MAJORITY, batch_examples
from paragon_data.qc.run import QCResult, run_qc
from paragon_data.qc.words import ENGLISH_WORDS, colour_terms, kind_terms, normalise, target_terms
from paragon_data.qc.workers import beta_below

__all__ = [
    "ENGLISH_WORDS",
    "MODEL_CHECK_PASS",
    "PEER_MAJORITY",
    "QCResult",
    "batch_examples",
    "beta_below",
    "colour_terms",
    "kind_terms",
    "model_execution_check",
    "normalise",
    "run_qc",
    "set_override",
    "simulated_crowd_scores",
    "target_terms",
    "write_decisions",
]
