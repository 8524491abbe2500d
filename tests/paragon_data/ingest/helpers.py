"""Small workspaces with hand-made tasks and HIT batches, and results files in MTurk's format.

Ingest and QC only read ``tasks``, ``objects`` and the HIT tables, so these tests fill those
rows directly instead of running the simulator; the full loop test runs the real stages.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Sequence

from paragon_data.workspace import Workspace

BATCH = "b0000abcd"
EXAMPLE_TEXT = "Pick up the red mug and put it to the left of the blue bowl, in front of the green block."

RESULT_COLUMNS = (
    "HITId", "HITTypeId", "Title", "Description", "Keywords", "Reward", "CreationTime", "MaxAssignments",
    "RequesterAnnotation", "AssignmentDurationInSeconds", "AutoApprovalDelayInSeconds", "Expiration",
    "NumberOfSimilarHITs", "LifetimeInSeconds", "AssignmentId", "WorkerId", "AssignmentStatus", "AcceptTime",
    "SubmitTime", "AutoApprovalTime", "ApprovalTime", "RejectionTime", "RequesterFeedback", "WorkTimeInSeconds",
    "LifetimeApprovalRate", "Last30DaysApprovalRate", "Last7DaysApprovalRate",
)  # fmt: skip

# (task_id suffix, target kind, target colour, relation, reference kind, reference colour, category)
TASKS = [
    ("t0", "mug", "red", "left", "bowl", "blue", "single"),
    ("t1", "duck", "yellow", "near", "plate", "white", "single"),
    ("t2", "block", "green", "behind", "can", "silver", "single"),
    ("t3", "teddy bear", "brown", "front", "box", "orange", "comp"),
    ("t4", "ball", "purple", "right", "cup", "black", "comp"),
    ("t5", "cone", "orange", "between", "mug", "white", "comp"),
]


def task_id(i: int) -> str:
    return f"run0-{i:06d}-0"


def scene_id(i: int) -> str:
    return f"run0-{i:06d}"


def seed_workspace(ws: Workspace, n_scenes: int = 12, gold: Sequence[int] = (0, 1)) -> list[str]:
    """Insert ``n_scenes`` scenes with one task each (target + one reference) and batch BATCH.

    The batch has one HIT per 3 tasks ("<BATCH>-h0001", ...); tasks listed in ``gold`` are gold.
    Returns the task ids.
    """
    ids = []
    with ws.connect() as con:
        for i in range(n_scenes):
            _, kind, colour, relation, ref_kind, ref_colour, category = TASKS[i % len(TASKS)]
            tid, sid = task_id(i), scene_id(i)
            ids.append(tid)
            for index, (k, c, target) in enumerate(((kind, colour, True), (ref_kind, ref_colour, False))):
                con.execute(
                    "INSERT INTO objects VALUES (?, ?, ?, ?, ?, 'medium', ?, 0, 0, 0.7, [0, 0, 0, 1], 0.05, "
                    "[0.1, 0.1, 0.1], ?)",
                    [sid, index, f"{k}-{c}", k, c, f"{c} {k}", target],
                )
            program = {"target": 0, "clauses": [{"relation": relation, "refs": [1], "candidates": [[1]]}]}
            con.execute(
                "INSERT INTO tasks VALUES (?, ?, 0, ?, 1, ?, NULL, NULL, ?, ?, ?, false, ?, 0, 0, 0.1, 0.1, 0.7, "
                "[0, 0, 0, 1], 10, 10, 20, 20, 0.02, 0, 0, 0)",
                [
                    tid,
                    sid,
                    json.dumps(program),
                    relation,
                    relation,
                    category,
                    i % 6 == 5,
                    "test" if i % 5 == 4 else "train",
                ],
            )
        con.execute(
            "INSERT INTO hit_batches VALUES (?, ?, 'hits/b0000abcd', ?, 3, 3, 1.0, ?, ?, 0, 'write')",
            [BATCH, datetime(2026, 1, 1), json.dumps({"pairs_per_hit": 3}), (n_scenes + 2) // 3, n_scenes],
        )
        for i in range(n_scenes):
            hit = hit_id(i // 3 + 1)
            if i % 3 == 0:
                con.execute("INSERT INTO hits VALUES (?, ?, ?)", [hit, BATCH, i // 3 + 1])
            con.execute(
                "INSERT INTO hit_units VALUES (?, ?, ?, ?, ?, 'images/a.jpg', 'images/b.jpg')",
                [hit, BATCH, i % 3 + 1, task_id(i), i in gold],
            )
    folder = ws.root / "hits" / BATCH
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "batch.json").write_text(json.dumps({"batch_id": BATCH, "example": {"text": EXAMPLE_TEXT, "bad": []}}))
    return ids


def hit_id(index: int) -> str:
    return f"{BATCH}-h{index:04d}"


def java(t: datetime, zone: str = "UTC") -> str:
    return t.strftime(f"%a %b %d %H:%M:%S {zone} %Y")


@dataclass
class Assignment:
    """One assignment row: HIT, worker and its answers (task index, text, seconds)."""

    assignment_id: str
    worker_id: str
    hit: int
    answers: list[tuple[int, str, float]]
    status: str = "Submitted"
    annotation: str = f"paragon:serve:{BATCH}"
    submit: datetime = datetime(2026, 3, 1, 12, 0, 0)
    extra: dict[str, str] = field(default_factory=dict)


def results_csv(
    assignments: Sequence[Assignment],
    flatten: bool = False,
    bom: bool = False,
    newline: str = "\r\n",
    drop_review_columns: bool = False,
    pairs: int = 3,
) -> bytes:
    """A batch-results file in MTurk's format (every field quoted) for ``assignments``."""
    inputs = ["batch_id", "hit_id"] + [
        f"{name}_{k}" for k in range(1, pairs + 1) for name in ("task_id", "before", "after")
    ]
    if flatten:
        answer_cols = ["batch_id", "hit_id"] + [
            f"{name}_{k}" for k in range(1, pairs + 1) for name in ("task_id", "instruction", "seconds", "pasted")
        ]
    else:
        answer_cols = ["taskAnswers"]
    header = [*RESULT_COLUMNS, *(f"Input.{c}" for c in inputs), *(f"Answer.{c}" for c in answer_cols)]
    if not drop_review_columns:
        header += ["Approve", "Reject"]
    out = io.StringIO(newline="")
    writer = csv.writer(out, quoting=csv.QUOTE_ALL, lineterminator=newline)
    writer.writerow(header)
    for a in assignments:
        hit = hit_id(a.hit)
        accept = a.submit - timedelta(seconds=sum(s for _, _, s in a.answers) + 5)
        row = {
            "HITId": hit,
            "HITTypeId": "TYPE1",
            "Title": "Tell a robot how to tidy a table",
            "Description": 'Write one sentence per pair, e.g. "put the mug, then stop"',
            "Keywords": "robot, instruction",
            "Reward": "$1.00",
            "CreationTime": java(datetime(2026, 2, 28, 9, 0, 0), "PST"),
            "MaxAssignments": "3",
            "RequesterAnnotation": a.annotation,
            "AssignmentDurationInSeconds": "3600",
            "AutoApprovalDelayInSeconds": "259200",
            "Expiration": java(datetime(2026, 3, 7, 9, 0, 0), "PST"),
            "NumberOfSimilarHITs": "",
            "LifetimeInSeconds": "",
            "AssignmentId": a.assignment_id,
            "WorkerId": a.worker_id,
            "AssignmentStatus": a.status,
            "AcceptTime": java(accept, "PDT"),
            "SubmitTime": java(a.submit, "PDT"),
            "AutoApprovalTime": java(a.submit + timedelta(days=3), "PDT"),
            "ApprovalTime": "2026-03-02 10:47:53 UTC" if a.status == "Approved" else "",
            "RejectionTime": java(a.submit + timedelta(days=1)) if a.status == "Rejected" else "",
            "RequesterFeedback": "",
            "WorkTimeInSeconds": str(int(sum(s for _, _, s in a.answers) + 5)),
            "LifetimeApprovalRate": "100% (15/15)",
            "Last30DaysApprovalRate": "0% (0/0)",
            "Last7DaysApprovalRate": "0% (0/0)",
            "Input.batch_id": BATCH,
            "Input.hit_id": hit,
        }
        fields = {"batch_id": BATCH, "hit_id": hit}
        for k, (task_index, text, seconds) in enumerate(a.answers, start=1):
            row[f"Input.task_id_{k}"] = task_id(task_index)
            row[f"Input.before_{k}"] = f"images/{task_id(task_index)}-before.jpg"
            row[f"Input.after_{k}"] = f"images/{task_id(task_index)}-after.jpg"
            fields.update(
                {
                    f"task_id_{k}": task_id(task_index),
                    f"instruction_{k}": text,
                    f"seconds_{k}": seconds,
                    f"pasted_{k}": False,
                }
            )
        if flatten:
            for key, value in fields.items():
                row[f"Answer.{key}"] = str(value).lower() if isinstance(value, bool) else str(value)
        else:
            row["Answer.taskAnswers"] = json.dumps([fields], ensure_ascii=False)
        row.update(a.extra)
        values = [row.get(c, "") for c in header]
        if drop_review_columns:
            values = values[: len(header)]
        writer.writerow(values)
    data = out.getvalue().encode("utf-8")
    return (b"\xef\xbb\xbf" + data) if bom else data


def write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def good_assignments(prefix: str = "A", n_hits: int = 4, workers: Sequence[str] = ("W1", "W2")) -> list[Assignment]:
    """Reasonable answers: each worker does every HIT, naming target, relation and reference."""
    out = []
    for w, worker in enumerate(workers):
        for hit in range(1, n_hits + 1):
            answers = []
            for k in range(3):
                i = (hit - 1) * 3 + k
                _, kind, colour, relation, ref_kind, ref_colour, _ = TASKS[i % len(TASKS)]
                phrase = {"left": "to the left of", "near": "next to", "behind": "behind", "front": "in front of",
                          "right": "to the right of", "between": "between"}[relation]  # fmt: skip
                style = ("Put the {c} {k} {p} the {rc} {rk}.", "Please move the {k} so it is {p} the {rk}")[w % 2]
                answers.append(
                    (i, style.format(c=colour, k=kind, p=phrase, rc=ref_colour, rk=ref_kind), 30.0 + 5 * k + w)
                )
            out.append(
                Assignment(f"{prefix}{w}{hit:03d}", worker, hit, answers, submit=datetime(2026, 3, 1, 12, w, hit))
            )
    return out
