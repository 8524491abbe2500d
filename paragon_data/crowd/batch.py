"""``simulate_batch``: fill a batch's assignments with the simulated crowd and write MTurk's
results CSV and the workers file."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from paragon_data import __version__
from paragon_data.config import CrowdConfig
from paragon_data.crowd.personas import BAD_KINDS, batch_number, make_personas, mturk_like_id
from paragon_data.crowd.scenes import CrowdError, load_task_scenes
from paragon_data.crowd.writing import bad_instruction, good_instruction, pair_seconds
from paragon_data.hits import INPUT_NAME, load_manifest
from paragon_data.mturk_format import (
    TASK_ANSWERS,
    format_rate,
    format_reward,
    java_date,
    read_results_csv,
    write_results_csv,
)
from paragon_data.workspace import Workspace, atomic_write_text

RESULTS_NAME = "results.csv"
WORKERS_NAME = "simulated_workers.json"
SIMULATED_ANNOTATION = "paragon:simulated:"


# --- the batch ---------------------------------------------------------------------------------


@dataclass
class SimulationSummary:
    """What ``simulate_batch`` wrote."""

    batch_id: str
    results: Path
    workers_file: Path
    assignments: int
    workers_used: int
    kinds: dict[str, int]  # workers per kind in the pool
    assignments_by_kind: dict[str, int] = field(default_factory=dict)


def read_inputs(batch_dir: Path, columns: Sequence[str]) -> dict[str, dict[str, str]]:
    """The batch's ``input.csv`` rows by hit_id (CrowdError when its header is not ``columns``)."""
    with open(batch_dir / INPUT_NAME, newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        if list(reader.fieldnames or []) != list(columns):
            raise CrowdError(f"{batch_dir / INPUT_NAME}: headers {reader.fieldnames} differ from batch.json's")
        return {row["hit_id"]: row for row in reader}


def created_at(manifest: Mapping[str, Any]) -> datetime:
    """When the batch was made (batch.json ``created_at``), in UTC."""
    return datetime.fromisoformat(manifest["created_at"].replace("Z", "+00:00")).astimezone(timezone.utc)


def fixed_fields(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """The results columns every assignment of the batch shares (its HIT type, reward, times)."""
    settings = manifest["settings"]
    created = created_at(manifest)
    batch_id = manifest["batch_id"]
    return {
        "HITTypeId": mturk_like_id("hittype", batch_id),
        "Title": settings["title"],
        "Description": settings["description"],
        "Keywords": settings["keywords"],
        "Reward": format_reward(float(settings["reward_usd"])),
        "CreationTime": java_date(created),
        "MaxAssignments": int(settings["assignments"]),
        "RequesterAnnotation": SIMULATED_ANNOTATION + batch_id,
        "AssignmentDurationInSeconds": int(settings["assignment_duration_seconds"]),
        "AutoApprovalDelayInSeconds": int(settings["auto_approval_delay_seconds"]),
        "Expiration": java_date(created + timedelta(seconds=int(settings["lifetime_seconds"]))),
        "NumberOfSimilarHITs": "",
        "LifetimeInSeconds": "",
        "AssignmentStatus": "Submitted",
    }


def assignment_row(
    fixed: Mapping[str, Any],
    hit_id: str,
    assignment_id: str,
    worker_id: str,
    approvals: tuple[tuple[int, int], tuple[int, int], tuple[int, int]],
    accept: datetime,
    work: int,
    answers: Mapping[str, str],
    inputs: Mapping[str, str],
) -> dict[str, Any]:
    """One results row: the shared columns, this assignment's worker and times, its answers as
    crowd-form's ``Answer.taskAnswers`` JSON list, and the HIT's ``Input.*`` values."""
    submit = accept + timedelta(seconds=work)
    auto_delay = int(fixed["AutoApprovalDelayInSeconds"])
    lifetime, last30, last7 = approvals
    row = {
        **fixed,
        "HITId": hit_id,
        "AssignmentId": assignment_id,
        "WorkerId": worker_id,
        "AcceptTime": java_date(accept),
        "SubmitTime": java_date(submit),
        "AutoApprovalTime": java_date(submit + timedelta(seconds=auto_delay)),
        "ApprovalTime": "",
        "RejectionTime": "",
        "RequesterFeedback": "",
        "WorkTimeInSeconds": work,
        "LifetimeApprovalRate": format_rate(*lifetime),
        "Last30DaysApprovalRate": format_rate(*last30),
        "Last7DaysApprovalRate": format_rate(*last7),
        f"Answer.{TASK_ANSWERS}": json.dumps([dict(answers)], ensure_ascii=False, separators=(",", ":")),
        "Approve": "",
        "Reject": "",
    }
    row.update({f"Input.{c}": v for c, v in inputs.items()})
    return row


def check_overwrite(path: Path, force: bool) -> None:
    """Refuse to replace a results.csv that is not simulated (people's answers) unless ``force``."""
    if not path.exists() or force:
        return
    try:
        _, rows = read_results_csv(path)
    except Exception:  # noqa: BLE001 - unreadable: treat as foreign
        rows = [{"RequesterAnnotation": ""}]
    if any(not r.get("RequesterAnnotation", "").startswith(SIMULATED_ANNOTATION) for r in rows):
        raise CrowdError(f"{path} holds answers that are not simulated; pass --force to replace it")


def simulate_batch(
    batch_dir: Path,
    ws: Workspace,
    config: CrowdConfig,
    force: bool = False,
    on_hit: Callable[[int, int], None] | None = None,
) -> SimulationSummary:
    """Fill every assignment of the batch at ``batch_dir`` with simulated workers; see the module docstring.

    Args:
        batch_dir: a folder made by ``make-hits``.
        ws: the workspace holding the batch's tasks.
        config: pool size, bad share, seed and writing parameters.
        force: replace a results.csv that holds answers not simulated.
        on_hit: called as ``on_hit(done, total)`` after each HIT (progress bars).
    """
    batch_dir = Path(batch_dir)
    manifest = load_manifest(batch_dir)
    if manifest.get("kind", "write") != "write":
        raise CrowdError(
            f"{batch_dir} is a {manifest['kind']} batch: simulate it with crowd_verify.simulate_verify_batch"
        )
    settings = manifest["settings"]
    assignments = int(settings["assignments"])
    if config.workers < assignments:
        raise CrowdError(
            f"--workers {config.workers}: each HIT needs {assignments} distinct workers; use at least {assignments}"
        )
    check_overwrite(batch_dir / RESULTS_NAME, force)
    columns = manifest["input_columns"]
    inputs = read_inputs(batch_dir, columns)
    task_ids = [u["task_id"] for h in manifest["hits"] for u in h["units"]]
    scenes = load_task_scenes(ws, task_ids)
    personas = make_personas(config)
    weights = np.array([p.productivity for p in personas])
    weights = weights / weights.sum()
    batch_id = manifest["batch_id"]
    batch_no = batch_number(batch_id)
    created = created_at(manifest)
    example = manifest["example"]["text"]
    min_chars = int(settings["min_answer_chars"])
    max_chars = int(settings["max_answer_chars"])
    duration = int(settings["assignment_duration_seconds"])
    fixed = fixed_fields(manifest)
    clocks = {p.index: created + timedelta(minutes=p.arrival_minutes) for p in personas}
    done_by: dict[int, int] = {}
    sticky: dict[int, dict[str, str]] = {}
    rows = []
    total = len(manifest["hits"])
    for number, hit in enumerate(manifest["hits"], start=1):
        hit_index = int(hit["hit_index"])
        pick_rng = np.random.default_rng([config.seed, 2, batch_no, hit_index])
        chosen = [int(i) for i in pick_rng.choice(len(personas), size=assignments, replace=False, p=weights)]
        for slot, worker in enumerate(chosen, start=1):
            persona = personas[worker]
            rng = np.random.default_rng([config.seed, 3, batch_no, hit_index, slot])
            answers: dict[str, str] = {"batch_id": batch_id, "hit_id": hit["hit_id"]}
            seconds_total = 0.0
            for unit in hit["units"]:
                k = unit["position"]
                scene = scenes[unit["task_id"]]
                if persona.kind == "good":
                    text = good_instruction(scene, persona, rng, min_chars)
                else:
                    text = bad_instruction(
                        persona.kind, scene, persona, rng, example, min_chars, sticky.setdefault(worker, {})
                    )
                seconds = pair_seconds(persona, rng, first=k == 1)
                seconds_total += seconds
                pasted = bool(rng.random() < persona.paste_rate)
                answers.update(
                    {
                        f"task_id_{k}": unit["task_id"],
                        f"instruction_{k}": text[:max_chars],
                        f"seconds_{k}": f"{seconds:.1f}",
                        f"pasted_{k}": "true" if pasted else "false",
                    }
                )
            first_time = worker not in done_by
            if persona.kind == "good":
                overhead = rng.uniform(10, 60) + (rng.uniform(40, 150) if first_time else 0.0)
            else:
                overhead = rng.uniform(1, 6)
            work = int(min(duration - 1, math.ceil(seconds_total + overhead)))
            accept = max(clocks[worker], created) + timedelta(seconds=float(rng.exponential(40.0)) + 1.0)
            accept = accept.replace(microsecond=0)
            clocks[worker] = accept + timedelta(seconds=work)
            done_by[worker] = done_by.get(worker, 0) + 1
            assignment_id = mturk_like_id("assignment", config.seed, batch_id, hit["hit_id"], slot)
            hit_inputs = {c: inputs[hit["hit_id"]][c] for c in columns}
            worker_id, approvals = persona.worker_id, persona.approvals
            rows.append(
                assignment_row(
                    fixed, hit["hit_id"], assignment_id, worker_id, approvals, accept, work, answers, hit_inputs
                )
            )
        if on_hit:
            on_hit(number, total)
    return write_simulation(batch_dir, manifest, config, rows, columns, personas, done_by, BAD_KINDS)


def write_simulation(
    batch_dir: Path,
    manifest: Mapping[str, Any],
    config: CrowdConfig,
    rows: Sequence[Mapping[str, str]],
    columns: Sequence[str],
    pool: Sequence[Any],
    done_by: Mapping[int, int],
    bad_kinds: Sequence[str],
    extra: Mapping[str, Any] | None = None,
) -> SimulationSummary:
    """A filled batch's ``results.csv`` and ``simulated_workers.json`` (``write_workers_file``:
    ``pool`` the personas, ``done_by`` their assignments by index), and its summary."""
    results_path = batch_dir / RESULTS_NAME
    write_results_csv(results_path, rows, columns)
    kinds: dict[str, int] = {}
    for p in pool:
        kinds[p.kind] = kinds.get(p.kind, 0) + 1
    by_kind: dict[str, int] = {}
    for index, count in done_by.items():
        by_kind[pool[index].kind] = by_kind.get(pool[index].kind, 0) + count
    workers_path = batch_dir / WORKERS_NAME
    write_workers_file(workers_path, manifest, config, pool, done_by, kinds, bad_kinds, extra)
    return SimulationSummary(
        batch_id=manifest["batch_id"],
        results=results_path,
        workers_file=workers_path,
        assignments=len(rows),
        workers_used=len(done_by),
        kinds=kinds,
        assignments_by_kind=by_kind,
    )


def write_workers_file(
    path: Path,
    manifest: Mapping[str, Any],
    config: CrowdConfig,
    personas: Sequence[Any],
    done_by: Mapping[int, int],
    kinds: Mapping[str, int],
    bad_kinds: Sequence[str],
    extra: Mapping[str, Any] | None = None,
) -> None:
    """``simulated_workers.json``: every persona (a dataclass with ``worker_id``, ``index``,
    ``kind`` and ``approvals``) with its assignments in the batch, the crowd settings and kinds;
    ``extra`` adds top-level keys."""
    workers = {}
    for p in personas:
        entry = {k: v for k, v in asdict(p).items() if k not in ("worker_id", "approvals")}
        entry = {k: round(v, 4) if isinstance(v, float) else v for k, v in entry.items()}
        entry["assignments"] = int(done_by.get(p.index, 0))
        workers[p.worker_id] = entry
    document = {
        "batch_id": manifest["batch_id"],
        "source": "simulated",
        "requester_annotation": SIMULATED_ANNOTATION + manifest["batch_id"],
        "paragon_version": __version__,
        "settings": asdict(config),
        "kinds": dict(sorted(kinds.items())),
        "bad_kinds": list(bad_kinds),
        **(extra or {}),
        "workers": workers,
    }
    atomic_write_text(path, json.dumps(document, indent=2) + "\n")


def bad_share(workers_file: Path) -> float:
    """Share of the pool in ``simulated_workers.json`` that is not good."""
    data = json.loads(Path(workers_file).read_text(encoding="utf-8"))
    kinds = [w["kind"] for w in data["workers"].values()]
    return sum(k != "good" for k in kinds) / len(kinds)
