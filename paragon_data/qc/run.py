"""``run_qc``: one QC run from the rules through the worker statistics to the decisions, in one
transaction, and what it decided (``QCResult``)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Callable

import duckdb

from paragon_data import scratch, verification
from paragon_data.config import QCConfig, as_dict
from paragon_data.qc.decisions import decide
from paragon_data.qc.model_check import MODEL_CHECK_PASS, ModelCheck, store_model_checks
from paragon_data.qc.rules import batch_examples, evaluate_rules, find_failures, prepare_tables, store_flags
from paragon_data.qc.workers import store_workers, unreliable_verifier
from paragon_data.workspace import Workspace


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
            prepare_tables(con, config, examples, targets, model_scores, semantic)
            verification.prepare_qc(con, config.verify_min_verifications, unreliable_verifier(config))
            verified = verification.verification_counts(con)
            evaluate_rules(con, config)
            find_failures(con, config, rules, with_model)
            con.execute("BEGIN TRANSACTION")
            run_id = con.execute("SELECT coalesce(max(run_id), 0) + 1 FROM qc_runs").fetchone()[0]
            flags = store_flags(con, run_id)
            if with_model:
                store_model_checks(con, run_id, model_checkpoint)
                flags.setdefault("model_check", 0)
            store_workers(con, config, run_id)
            result = decide(con, config, run_id, now)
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
