"""Worker statistics of a QC run: the evidence about each worker (gold units, peers, the
verification round) as beta-binomial posteriors, and ``qc_workers``."""

from __future__ import annotations

import math
from typing import Callable

import duckdb

from paragon_data.config import QCConfig
from paragon_data.qc.sql import words_table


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


def unreliable_verifier(config: QCConfig) -> Callable[[int, int], bool]:
    """Whether a verifier's verify gold record (placed right, placed wrong) flags them: the test
    ``store_workers`` applies, so a flagged verifier's placements count for no instruction."""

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
    words_table(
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


def store_workers(con: duckdb.DuckDBPyConnection, config: QCConfig, run_id: int) -> None:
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
