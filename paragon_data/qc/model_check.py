"""The model execution check of ``qc --with-model``: the model's placement for each answer, scored
against its task (a review signal only)."""

from __future__ import annotations

from typing import Callable

import duckdb

from paragon_data.workspace import Workspace

MODEL_CHECK_PASS = 0.5  # success (weight of satisfying particles) from which an answer passes the model check

# Model execution check: (workspace, checkpoint, answers [(answer_id, task_id, text)]) -> {answer_id: success}
ModelCheck = Callable[[Workspace, str, list[tuple[str, str, str]]], dict[str, float]]


def store_model_checks(con: duckdb.DuckDBPyConnection, run_id: int, checkpoint: str) -> None:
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
