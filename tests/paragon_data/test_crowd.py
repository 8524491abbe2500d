"""The simulated crowd: MTurk-exact results, deterministic, with bad workers in the stated share."""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from paragon_data import crowd as C
from paragon_data import hits as H
from paragon_data import mturk_format as mt
from paragon_data.catalog import kind_synonyms
from paragon_data.cli import app
from paragon_data.config import ConfigError, CrowdConfig, HitsConfig
from paragon_data.relations import RELATION_WORDS
from paragon_data.workspace import Workspace, open_workspace

runner = CliRunner()
NOW = datetime(2026, 8, 1, 12, 0, 0)
HITS = HitsConfig(pairs_per_hit=3, assignments=5, reward_usd=1.2, gold_fraction=0.1)
# Batch ids no longer depend on the workspace's path, so this small crowd is the same in every run;
# with seed 1 at least three of the five bad kinds get work (which ones is chance in a batch this small).
CROWD = CrowdConfig(workers=30, seed=1, bad_fraction=0.2)
FIELDS = ("task_id", "instruction", "seconds", "pasted")


@pytest.fixture(scope="module")
def ws(hits_source_workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    dest = tmp_path_factory.mktemp("crowd") / "ws"
    shutil.copytree(hits_source_workspace, dest)
    return open_workspace(dest)


@pytest.fixture(scope="module")
def batch_dir(ws: Workspace) -> Path:
    return H.build_batch(ws, HITS, 24, now=NOW).folder


@pytest.fixture(scope="module")
def simulated(batch_dir: Path, ws: Workspace) -> C.SimulationSummary:
    return C.simulate_batch(batch_dir, ws, CROWD)


@pytest.fixture(scope="module")
def results(simulated: C.SimulationSummary) -> tuple[list[str], list[dict[str, str]]]:
    return mt.read_results_csv(simulated.results)


@pytest.fixture(scope="module")
def workers(simulated: C.SimulationSummary) -> dict:
    return json.loads(simulated.workers_file.read_text(encoding="utf-8"))


def _answers(row: dict[str, str]) -> dict[str, str]:
    data = json.loads(row["Answer.taskAnswers"])
    assert isinstance(data, list) and len(data) == 1
    return data[0]


def test_columns_are_mturks_in_order(results, batch_dir: Path) -> None:
    header, rows = results
    manifest = H.load_manifest(batch_dir)
    inputs = [f"Input.{c}" for c in manifest["input_columns"]]
    assert header == [*mt.RESULT_COLUMNS, *inputs, "Answer.taskAnswers", "Approve", "Reject"]
    assert len(rows) == manifest["n_hits"] * HITS.assignments == 40


def test_the_file_parses_with_csv_and_pandas_and_every_field_is_quoted(simulated) -> None:
    raw = simulated.results.read_bytes().decode("utf-8")
    records = list(csv.reader(io.StringIO(raw, newline="")))
    again = io.StringIO(newline="")
    mt.csv_writer(again).writerows(records)
    assert again.getvalue() == raw  # QUOTE_ALL, CRLF: re-quoting changes nothing
    frame = pd.read_csv(simulated.results, dtype=str, keep_default_na=False)
    assert list(frame.columns) == records[0] and len(frame) == len(records) - 1 == 40


def test_fixed_fields_look_like_a_real_export(results, batch_dir: Path) -> None:
    _, rows = results
    manifest = H.load_manifest(batch_dir)
    batch_id = manifest["batch_id"]
    for row in rows:
        assert row["RequesterAnnotation"] == f"paragon:simulated:{batch_id}"
        assert row["WorkerId"].startswith("SIM") and len(row["WorkerId"]) == 14
        assert row["AssignmentStatus"] == "Submitted" and row["Reward"] == "$1.20"
        assert row["MaxAssignments"] == "5" and row["NumberOfSimilarHITs"] == ""
        assert row["Title"] == HITS.title and row["Keywords"] == HITS.keywords
        assert row["ApprovalTime"] == row["RejectionTime"] == row["Approve"] == row["Reject"] == ""
        assert len(row["AssignmentId"]) == 30 and row["AssignmentId"].isalnum() and row["AssignmentId"].isupper()
        for column in ("LifetimeApprovalRate", "Last30DaysApprovalRate", "Last7DaysApprovalRate"):
            percent, counts = row[column].split(" ")
            approved, total = (int(x) for x in counts.strip("()").split("/"))
            assert percent == (f"{100 * approved // total}%" if total else "0%")
    assert len({r["AssignmentId"] for r in rows}) == len(rows)
    assert len({r["HITTypeId"] for r in rows}) == 1


def test_times_are_java_dates_and_consistent(results, batch_dir: Path) -> None:
    _, rows = results
    manifest = H.load_manifest(batch_dir)
    created = datetime(2026, 8, 1, 12, 0, 0, tzinfo=timezone.utc)
    by_worker: dict[str, list[tuple[datetime, datetime]]] = {}
    for row in rows:
        times = {}
        for column in ("CreationTime", "Expiration", "AcceptTime", "SubmitTime", "AutoApprovalTime"):
            naive = datetime.strptime(row[column], "%a %b %d %H:%M:%S UTC %Y")  # Java's Date.toString
            times[column] = naive.replace(tzinfo=timezone.utc)
            assert mt.parse_mturk_time(row[column]) == times[column]
        assert times["CreationTime"] == created
        assert times["Expiration"] == created + timedelta(seconds=HITS.lifetime_seconds)
        assert created < times["AcceptTime"] < times["SubmitTime"] < times["Expiration"]
        work = int(row["WorkTimeInSeconds"])
        assert times["SubmitTime"] - times["AcceptTime"] == timedelta(seconds=work)
        assert work < HITS.assignment_duration_seconds
        assert times["AutoApprovalTime"] == times["SubmitTime"] + timedelta(seconds=HITS.auto_approval_delay_seconds)
        seconds = sum(float(_answers(row)[f"seconds_{k}"]) for k in (1, 2, 3))
        assert seconds <= work
        by_worker.setdefault(row["WorkerId"], []).append((times["AcceptTime"], times["SubmitTime"]))
    for spans in by_worker.values():  # one worker does one HIT at a time
        spans.sort()
        assert all(end <= start for (_, end), (start, _) in zip(spans, spans[1:]))
    assert manifest["created_at"] == "2026-08-01T12:00:00Z"


def test_every_hit_gets_distinct_workers_and_answers_map_to_its_tasks(results, batch_dir: Path) -> None:
    _, rows = results
    manifest = H.load_manifest(batch_dir)
    for hit in manifest["hits"]:
        mine = [r for r in rows if r["HITId"] == hit["hit_id"]]
        assert len(mine) == HITS.assignments and len({r["WorkerId"] for r in mine}) == HITS.assignments
        for row in mine:
            answers = _answers(row)
            keys = ["batch_id", "hit_id"] + [f"{f}_{k}" for k in (1, 2, 3) for f in FIELDS]
            assert list(answers) == keys
            assert answers["hit_id"] == hit["hit_id"] == row["Input.hit_id"]
            assert answers["batch_id"] == manifest["batch_id"] == row["Input.batch_id"]
            for unit in hit["units"]:
                k = unit["position"]
                assert answers[f"task_id_{k}"] == unit["task_id"] == row[f"Input.task_id_{k}"]
                assert answers[f"pasted_{k}"] in ("true", "false")
                assert "\n" not in answers[f"instruction_{k}"]
                assert len(answers[f"instruction_{k}"]) <= HITS.max_answer_chars
                float(answers[f"seconds_{k}"])


def test_bad_workers_are_present_in_the_stated_share(workers, results, simulated) -> None:
    pool = workers["workers"]
    assert len(pool) == 30 and all(w.startswith("SIM") for w in pool)
    kinds = [w["kind"] for w in pool.values()]
    assert sum(k != "good" for k in kinds) == round(0.2 * 30) == 6
    assert set(kinds) == {"good", *C.BAD_KINDS}  # six bad workers: every bad kind appears
    assert C.bad_share(simulated.workers_file) == pytest.approx(0.2)
    _, rows = results
    assert sum(pool[r["WorkerId"]]["assignments"] > 0 for r in rows) == len(rows)
    assert sum(w["assignments"] for w in pool.values()) == len(rows)
    assert workers["source"] == "simulated"


def _by_kind(rows, pool) -> dict[str, list[tuple[dict, dict]]]:
    grouped: dict[str, list[tuple[dict, dict]]] = {}
    for row in rows:
        grouped.setdefault(pool[row["WorkerId"]]["kind"], []).append((row, _answers(row)))
    return grouped


def test_good_workers_mostly_name_the_target_in_words_of_their_own(results, workers, ws: Workspace) -> None:
    header, rows = results
    grouped = _by_kind(rows, workers["workers"])
    scenes = C.load_task_scenes(ws, [a[f"task_id_{k}"] for r, a in grouped["good"] for k in (1, 2, 3)])
    texts, named = [], 0
    for _, answers in grouped["good"]:
        for k in (1, 2, 3):
            text = answers[f"instruction_{k}"]
            scene = scenes[answers[f"task_id_{k}"]]
            kind = scene.objects[scene.program.target].kind
            named += any(word in text.lower() for word in (kind, *kind_synonyms(kind)))
            texts.append(text)
            assert len(text) >= HITS.min_answer_chars
    assert len(texts) >= 60 and named / len(texts) >= 0.85
    assert len(set(texts)) >= 0.9 * len(texts)  # people do not write the same sentence
    with ws.connect(read_only=True) as con:
        templates = {r[0] for r in con.execute("SELECT text FROM instructions").fetchall()}
    assert sum(t in templates for t in texts) <= 0.1 * len(texts)  # not just the templates again


def test_good_workers_write_like_real_crowds(ws: Workspace) -> None:
    """Shares measured on real crowd text (benchmarks/crowd_realism.py): about 85% start with a
    verb, about 1% use casual frames, a few percent hold a typo; people use the image's sense
    (above, below), compass words and multi-step paths."""
    with ws.connect(read_only=True) as con:
        task_ids = [r[0] for r in con.execute("SELECT task_id FROM tasks ORDER BY task_id").fetchall()]
    scenes = C.load_task_scenes(ws, task_ids)
    personas = C.make_personas(CrowdConfig(workers=40, bad_fraction=0.0, seed=2))
    texts = []
    for i in range(400):
        rng = np.random.default_rng([2, i])
        texts.append(C.good_instruction(scenes[task_ids[i % len(task_ids)]], personas[i % 40], rng, 20).lower())
    firsts = [t.split()[0] for t in texts]
    share = lambda hits: sum(bool(h) for h in hits) / len(texts)  # noqa: E731
    assert share(w in ("move", "put", "place", "set", "slide", "push", "bring", "pick", "take") for w in firsts) >= 0.7
    assert share(re.search(r"\b(pls|can you|could you|ok so|alright)\b", t) for t in texts) <= 0.06
    assert share(re.search(r"\b(above|below|beneath|under|upper|lower|top|bottom)\b", t) for t in texts) >= 0.2
    assert share(re.search(r"\b(west|east|north|south|southwest|northeast)\b", t) for t in texts) >= 0.05
    assert share(re.search(r"\b(then|spaces?)\b", t) for t in texts) >= 0.1


def test_good_workers_say_near_mostly_by_contact(ws: Workspace) -> None:
    """Real people say an object goes next to another mostly by contact ("so it touches",
    "against", "flush with": about 18% of the corpus's texts) and seldom with "next to",
    "beside", "near" or "by" (under 4%)."""
    with ws.connect(read_only=True) as con:
        task_ids = [r[0] for r in con.execute("SELECT task_id FROM tasks ORDER BY task_id").fetchall()]
    scenes = C.load_task_scenes(ws, task_ids)
    near = [(s, c) for s in scenes.values() for c in s.program.clauses if c.relation == "near"]
    assert near
    persona = C.make_personas(CrowdConfig(workers=1, bad_fraction=0.0, seed=3))[0]
    said = [C.where_phrase(s.objects, c, persona, np.random.default_rng([3, i]), vague=False)
            for i, (s, c) in enumerate(near * (300 // len(near) + 1))][:300]  # fmt: skip
    share = lambda pattern: sum(bool(re.search(pattern, t)) for t in said) / len(said)  # noqa: E731
    assert share(r"\b(against|touching|touches|flush)\b") >= 0.5
    assert share(r"\b(next|beside|near|close|by)\b") <= 0.4
    # and QC reads every one of them as "near"
    assert all(any("near" in RELATION_WORDS.get(w, ()) for w in re.findall(r"[a-z]+", t)) for t in said)


def test_bad_workers_behave_badly(results, workers, batch_dir: Path) -> None:
    _, rows = results
    grouped = _by_kind(rows, workers["workers"])
    example = H.load_manifest(batch_dir)["example"]["text"]
    texts = lambda kind: [a[f"instruction_{k}"] for _, a in grouped.get(kind, []) for k in (1, 2, 3)]  # noqa: E731
    seconds = lambda kind: [float(a[f"seconds_{k}"]) for _, a in grouped.get(kind, []) for k in (1, 2, 3)]  # noqa: E731
    assert all(t.strip() in ("", ".") for t in texts("empty"))
    assert all(t.lower().rstrip(".") == example.lower().rstrip(".") for t in texts("copy_example"))
    assert all(s < 5 for s in seconds("too_fast")) and all(s >= 6 for s in seconds("good"))
    good_work = [int(r["WorkTimeInSeconds"]) for r, _ in grouped["good"]]
    fast_work = [int(r["WorkTimeInSeconds"]) for r, _ in grouped.get("too_fast", [])]
    assert not fast_work or max(fast_work) < min(good_work)
    present = {kind for kind in grouped if kind != "good"}
    assert len(present) >= 3, present


def test_the_same_seed_gives_identical_files_and_another_seed_does_not(batch_dir: Path, ws: Workspace, tmp_path):
    first = C.simulate_batch(batch_dir, ws, CROWD)
    results, pool = first.results.read_bytes(), first.workers_file.read_bytes()
    again = C.simulate_batch(batch_dir, ws, CROWD)
    assert again.results.read_bytes() == results and again.workers_file.read_bytes() == pool
    other = C.simulate_batch(batch_dir, ws, CrowdConfig(workers=30, seed=3, bad_fraction=0.2))
    assert other.results.read_bytes() != results
    C.simulate_batch(batch_dir, ws, CROWD)  # leave the module's file as it was


def test_personas_are_deterministic_and_varied() -> None:
    a, b = C.make_personas(CROWD), C.make_personas(CROWD)
    assert a == b
    assert len({p.worker_id for p in a}) == 30 and len({p.style for p in a}) >= 4
    assert len({round(p.typo_rate, 4) for p in a}) > 10 and len({round(p.seconds_per_pair) for p in a}) > 10
    assert C.make_personas(CrowdConfig(workers=10, bad_fraction=0.0))[0].kind == "good"
    assert all(p.kind != "good" for p in C.make_personas(CrowdConfig(workers=5, bad_fraction=1.0)))


def test_another_crowd_never_reuses_a_workers_id() -> None:
    """A pool of another size deals the bad kinds anew: the same id must not stand for another persona."""
    small, large = C.make_personas(CrowdConfig(workers=30)), C.make_personas(CrowdConfig(workers=60))
    assert not {p.worker_id for p in small} & {p.worker_id for p in large}
    assert [p.worker_id for p in C.make_personas(CrowdConfig(workers=30))] == [p.worker_id for p in small]


def test_noise_helpers_are_reproducible() -> None:
    persona = C.make_personas(CrowdConfig(workers=1, typo_rate=1.0, bad_fraction=0.0))[0]
    noisy = C.add_noise("put the silver mug to the left of the bowl", persona, np.random.default_rng(1))
    assert noisy == C.add_noise("put the silver mug to the left of the bowl", persona, np.random.default_rng(1))
    assert noisy.lower().rstrip(".!?") != "put the silver mug to the left of the bowl"


def test_a_file_with_human_answers_is_not_overwritten(batch_dir: Path, ws: Workspace, tmp_path: Path) -> None:
    copy = tmp_path / "batch"
    shutil.copytree(batch_dir, copy)
    human = {"HITId": "x", "RequesterAnnotation": "paragon:serve:b00000000"}
    mt.write_results_csv(copy / "results.csv", [human], H.load_manifest(copy)["input_columns"])
    with pytest.raises(C.CrowdError, match="not simulated"):
        C.simulate_batch(copy, ws, CROWD)
    C.simulate_batch(copy, ws, CROWD, force=True)
    _, rows = mt.read_results_csv(copy / "results.csv")
    assert all(r["RequesterAnnotation"].startswith("paragon:simulated:") for r in rows)


def test_errors(batch_dir: Path, ws: Workspace, tmp_path: Path) -> None:
    with pytest.raises(C.CrowdError, match="distinct workers"):
        C.simulate_batch(batch_dir, ws, CrowdConfig(workers=4))
    with pytest.raises(H.HitsError, match="not a HIT batch folder"):
        C.simulate_batch(tmp_path, ws, CROWD)
    with pytest.raises(ConfigError):
        CrowdConfig(bad_fraction=1.5)


def test_cli_simulate_workers_finds_the_workspace_from_the_batch(batch_dir: Path, tmp_path: Path) -> None:
    copy = tmp_path / "batch"
    shutil.copytree(batch_dir, copy)
    (copy / "results.csv").unlink(missing_ok=True)
    result = runner.invoke(
        app, ["simulate-workers", str(copy), "--workers", "12", "--seed", "9", "--bad-fraction", "0.25"]
    )
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "40 simulated assignments" in text and "of 12 workers" in text
    pool = json.loads((copy / "simulated_workers.json").read_text())["workers"]
    assert sum(w["kind"] != "good" for w in pool.values()) == 3
    bad = runner.invoke(app, ["simulate-workers", str(copy), "--workers", "2"])
    assert bad.exit_code == 2 and "distinct workers" in " ".join(bad.output.split())
