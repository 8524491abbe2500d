"""``results.csv`` from the store: MTurk's batch-results format, one row per submitted assignment.

The same file MTurk's Requester UI would give for the batch (``docs/collection.md``), so one
ingest path reads MTurk and self-hosted collection alike: ``HITId`` = the hit_id,
``RequesterAnnotation`` = ``paragon:serve:<batch_id>``, ``WorkerId`` = the annotator id (the
Prolific PID, or ``ANN0001``... for link annotators), ``AssignmentId`` unique per
(annotator, HIT), times in Java's Date format (UTC), ``Input.*`` from ``input.csv`` and the answer
fields in ``Answer.taskAnswers`` as crowd-form's JSON list (a verify batch's fields are the
verification contract's: ``click_x_k``, ``click_y_k``, ``verdict_k``, ``reason_k``, ``seconds_k``).
"""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

from paragon_data import mturk_format as mt
from paragon_data.serve.batch import Batch, Hit
from paragon_data.serve.store import Store

RESULTS_NAME = "results.csv"
ANSWER_FIELDS = {
    "write": ("task_id", "instruction", "seconds", "pasted"),
    "verify": ("click_x", "click_y", "verdict", "reason", "seconds"),  # paragon_data.verify_hits.ANSWER_FIELDS
}
ANNOTATION_PREFIX = "paragon:serve:"


def requester_annotation(batch_id: str) -> str:
    return f"{ANNOTATION_PREFIX}{batch_id}"


def _time(seconds: float) -> str:
    return mt.java_date(datetime.fromtimestamp(seconds, tz=timezone.utc))


def task_answers(hit: Hit, answers: dict[str, str], kind: str = "write") -> str:
    """crowd-form's ``Answer.taskAnswers``: a JSON list of one object, fields in the contract's order."""
    ordered = {"batch_id": answers["batch_id"], "hit_id": answers["hit_id"]}
    for unit in hit.units:
        for field in ANSWER_FIELDS[kind]:
            name = f"{field}_{unit.position}"
            ordered[name] = answers.get(name, "")
    return json.dumps([ordered], ensure_ascii=False)


def result_rows(batch: Batch, store: Store) -> Iterator[dict[str, str]]:
    """One results row per submitted assignment, in HIT order then submission order."""
    timeout = store.meta("timeout_s")
    rows = [row for row in store.submitted() if batch.hit(row["hit_id"]) is not None]
    rows.sort(key=lambda row: (batch.hit(row["hit_id"]).index, row["submitted_at"], row["assignment_id"]))
    common = {
        "HITTypeId": f"paragon-serve-{batch.batch_id}",
        "Title": str(batch.setting("title", default="")),
        "Description": str(batch.setting("description", default="")),
        "Keywords": str(batch.setting("keywords", default="")),
        "Reward": mt.format_reward(batch.reward_usd),
        "CreationTime": mt.java_date(batch.created_at),
        "MaxAssignments": str(batch.assignments),
        "RequesterAnnotation": requester_annotation(batch.batch_id),
        "AssignmentDurationInSeconds": str(int(float(timeout))) if timeout else "",
        "AssignmentStatus": "Submitted",
        "LifetimeApprovalRate": mt.format_rate(0, 0),
        "Last30DaysApprovalRate": mt.format_rate(0, 0),
        "Last7DaysApprovalRate": mt.format_rate(0, 0),
    }
    for row in rows:
        hit = batch.hit(row["hit_id"])
        answers = json.loads(row["answers"])
        record = dict(common)
        record.update(
            {
                "HITId": hit.hit_id,
                "AssignmentId": row["assignment_id"],
                "WorkerId": row["annotator_id"],
                "AcceptTime": _time(row["accepted_at"]),
                "SubmitTime": _time(row["submitted_at"]),
                "WorkTimeInSeconds": str(max(0, round(row["submitted_at"] - row["accepted_at"]))),
                "Answer.taskAnswers": task_answers(hit, answers, batch.kind),
            }
        )
        for column in batch.input_columns:
            record[f"Input.{column}"] = hit.inputs.get(column, "")
        yield record


def export_results(batch: Batch, store: Store, path: Path | None = None) -> tuple[Path, int]:
    """Write ``results.csv`` (atomically; default ``BATCH_DIR/results.csv``); returns its path and row count."""
    path = Path(path) if path is not None else batch.folder / RESULTS_NAME
    rows = list(result_rows(batch, store))
    mt.write_results_csv(path, rows, batch.input_columns)
    return path, len(rows)


def results_text(batch: Batch, store: Store) -> str:
    """The same file's text, for the admin page's download."""
    return mt.results_csv_text(list(result_rows(batch, store)), batch.input_columns)
