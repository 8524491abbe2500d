"""QC: every rule with a passing and a failing answer, worker statistics, decisions, re-runs, CLI."""

from __future__ import annotations

import csv
import dataclasses
import re
from datetime import datetime, timedelta
from pathlib import Path

import pytest
from typer.testing import CliRunner

from paragon_data.cli import app
from paragon_data.config import QC_RULES, ConfigError, QCConfig
from paragon_data.corpus import adapt, block_names, corpus_path, read_corpus
from paragon_data.ingest.load import ingest_file
from paragon_data.qc import ENGLISH_WORDS, beta_below, run_qc, target_terms, write_decisions
from tests.paragon_data.ingest.helpers import (
    EXAMPLE_TEXT,
    TASKS,
    Assignment,
    good_assignments,
    results_csv,
    scene_id,
    seed_workspace,
    write,
)

GOOD = "Put the green block behind the silver can."  # task 2: green block, behind, silver can
LONG = " ".join(["Put the green block behind the silver can and"] * 9) + " stop."

# rule -> (failing answer, passing answer), each (task index, text, seconds). Task 0 is gold (red mug, left, blue bowl).
CASES = {
    "empty": ((2, " {} ", 20.0), (2, GOOD, 20.0)),
    "too_short": ((2, "Move block.", 20.0), (2, "Move the block behind the can.", 20.0)),
    "too_long": ((2, LONG, 20.0), (2, GOOD, 20.0)),
    "not_english": ((2, "asdf qwer zxcv uiop hjkl block", 20.0), (2, "pls move teh green blok behind teh can", 20.0)),
    # "black" is a word, not a typo of "block"; "blokc" is one
    "missing_target": ((2, "Put the black one behind the can.", 20.0), (2, "Put the blokc behind the tin.", 20.0)),
    "off_topic": ((2, "Move block 6 so it sits behind block 13.", 20.0), (2, "Slide the cube north of the tin.", 20.0)),
    "mentions_unseen": (
        (2, "Put the green block where it is in the second picture.", 20.0),
        (2, "Put the green block behind the can, right after the first row.", 20.0),
    ),
    "copy_of_example": ((2, EXAMPLE_TEXT, 20.0), (2, "Put the green block behind the can, left of nothing.", 20.0)),
    "too_fast": ((2, GOOD, 1.5), (2, GOOD, 12.0)),
    "failed_gold": (
        (0, "Put the red mug to the right of the blue bowl.", 20.0),
        (0, "Place the mug west of the bowl.", 20.0),
    ),
    "gold_unread": (
        (0, "Put the red mug in the same row as the blue bowl.", 20.0),
        (0, "Move the mug so that the bowl is on its right.", 20.0),
    ),
}


@pytest.fixture
def ws(make_workspace):
    workspace = make_workspace()
    seed_workspace(workspace)
    return workspace


def load(workspace, tmp_path, assignments, name="r.csv"):
    with workspace.connect() as con:
        return ingest_file(con, write(tmp_path / name, results_csv(assignments)), root=workspace.root)


def flags_of(workspace) -> dict[str, dict[str, str]]:
    with workspace.connect(read_only=True) as con:
        rows = con.execute("SELECT answer_id, rule, reason FROM qc_flags").fetchall()
    out: dict[str, dict[str, str]] = {}
    for answer, rule, reason in rows:
        out.setdefault(answer, {})[rule] = reason
    return out


def decisions_of(workspace) -> dict[str, tuple[str, str]]:
    with workspace.connect(read_only=True) as con:
        return {
            r[0]: (r[1], r[2])
            for r in con.execute("SELECT assignment_id, decision, reasons FROM qc_decisions").fetchall()
        }


@pytest.mark.parametrize("rule", sorted(CASES))
def test_each_rule_fails_and_passes(ws, tmp_path, rule) -> None:
    bad, good = CASES[rule]
    hit = 1
    load(ws, tmp_path, [Assignment("FAIL", "W1", hit, [bad]), Assignment("PASS", "W2", hit, [good])])
    run_qc(ws, QCConfig())
    flags = flags_of(ws)
    assert rule in flags.get("FAIL-1", {}), flags
    assert rule not in flags.get("PASS-1", {}), flags
    assert flags["FAIL-1"][rule]  # a readable reason


def test_duplicate_and_near_duplicate(ws, tmp_path) -> None:
    t0 = datetime(2026, 3, 1, 12, 0, 0)
    same = "Put the green block behind the silver can."
    formulaic = "Please put the yellow duck right next to the white plate now"
    unusual = "Please nudge the yellow duck snugly beside the white plate so its beak almost grazes the rim"
    rows = [
        # One worker pastes the same text into a task it cannot describe (task 0: the red mug).
        Assignment("D1", "W1", 1, [(2, same, 20.0), (0, same, 20.0)], submit=t0),
        # Two people write the same formulaic sentence: no copy.
        Assignment("N1", "W3", 1, [(1, formulaic, 20.0)], submit=t0 + timedelta(minutes=1)),
        Assignment("N2", "W4", 1, [(1, formulaic + "!!", 20.0)], submit=t0 + timedelta(minutes=2)),
        # A long, unusual text copied by another worker, and one copied with a word changed.
        Assignment("U1", "W5", 1, [(1, unusual, 20.0)], submit=t0 + timedelta(minutes=3)),
        Assignment("U2", "W6", 1, [(1, unusual.upper(), 20.0)], submit=t0 + timedelta(minutes=4)),
        Assignment("U3", "W7", 1, [(1, unusual.replace("rim", "edge"), 20.0)], submit=t0 + timedelta(minutes=5)),
    ]  # fmt: skip
    load(ws, tmp_path, rows)
    run_qc(ws, QCConfig())
    flags = flags_of(ws)
    assert "duplicate" not in flags.get("D1-1", {}) and "same worker" in flags["D1-2"]["duplicate"]
    assert not {"duplicate", "near_duplicate"} & (set(flags.get("N1-1", {})) | set(flags.get("N2-1", {})))
    assert "duplicate" in flags["U2-1"] and "duplicate" not in flags.get("U1-1", {})
    # U1 and U2 have the same words, so U3 is as near to each: the flag names the earlier one.
    assert "of answer U1-1 by another worker" in flags["U3-1"]["near_duplicate"]


def test_off_topic_reasons_say_what_is_wrong(ws, tmp_path) -> None:
    rows = [
        Assignment("O1", "W1", 1, [(2, "Move the Heineken block left of the Pepsi block.", 20.0)]),
        Assignment("O2", "W2", 1, [(2, "Slide the 7 so it is two spaces under the 12.", 20.0)]),
        # the worker's pair 1 (task 1) is the yellow duck: the second answer describes it, not task 2
        Assignment(
            "O3",
            "W3",
            1,
            [
                (1, "Put the yellow duck next to the plate.", 20.0),
                (2, "Put the yellow duck right behind the can.", 20.0),
            ],
        ),  # fmt: skip
        Assignment("O4", "W4", 1, [(2, "I really like the green block very much", 20.0)]),
    ]
    load(ws, tmp_path, rows)
    run_qc(ws, QCConfig())
    flags = flags_of(ws)
    assert "does not have (Heineken, Pepsi)" in flags["O1-1"]["off_topic"]
    assert "names no object of this pair" in flags["O2-1"]["off_topic"]
    assert "describes pair 1 (the yellow duck)" in flags["O3-2"]["off_topic"] and "off_topic" not in flags.get(
        "O3-1", {}
    )
    assert "does not say where" in flags["O4-1"]["off_topic"]
    assert {a: d[0] for a, d in decisions_of(ws).items()} == {"O1": "reject", "O2": "reject", "O3": "reject",
                                                              "O4": "reject"}  # fmt: skip


def test_one_missed_gold_unit_among_correct_ones_flags_no_worker(make_workspace, tmp_path) -> None:
    ws = make_workspace()
    seed_workspace(ws, gold=(0, 1, 2, 3, 4, 6))
    honest = good_assignments(workers=("W1",))
    first = honest[0].answers
    honest[0].answers = [(0, "Put the red mug to the right of the blue bowl.", 30.0), *first[1:]]
    wrong = (
        "Put the red mug to the right of the blue bowl.",  # gold: left
        "Put the yellow duck in the same row as the white plate.",  # gold: near (states no side: unread)
        "Put the green block in front of the silver can.",  # gold: behind
        "Put the brown teddy bear behind the orange box.",  # gold: front
        "Put the purple ball to the left of the black cup.",  # gold: right
        "Put the orange cone between the white mug and the mug.",
    )
    sloppy = [Assignment(f"S{h}", "W2", h, [(3 * (h - 1) + k, wrong[3 * (h - 1) + k], 30.0) for k in range(3)])
              for h in (1, 2)]  # fmt: skip
    # one gold unit answered, and missed, beside correct answers: no evidence against the worker
    once = Assignment("O1", "W3", 3, [(6, "Put the red mug to the right of the blue bowl.", 30.0),
                                      (7, "Put the yellow duck next to the white plate.", 30.0),
                                      (8, "Put the green block behind the silver can.", 30.0)])  # fmt: skip
    load(ws, tmp_path, honest + sloppy + [once])
    run_qc(ws, QCConfig())
    with ws.connect(read_only=True) as con:
        rows = con.execute("SELECT worker_id, flagged, flag_reasons FROM qc_workers").fetchall()
        workers = {r[0]: r[1:] for r in rows}
        answers = dict(con.execute("SELECT answer_id, decision FROM qc_answer_decisions").fetchall())
    assert workers["W1"] == (False, "") and workers["W3"] == (False, "")
    assert answers["O1-1"] == "review" and answers["O1-2"] == answers["O1-3"] == "approve"
    assert answers[f"{honest[0].assignment_id}-1"] == "review"  # the missed unit itself: a person looks
    assert all(answers[f"{a.assignment_id}-{k}"] == "approve" for a in honest[1:] for k in (1, 2, 3))
    # four gold units said with the wrong side (the unread one counts for neither): strong evidence
    assert workers["W2"][0] and "gold: 0 of 4 units passed, P(accuracy < 50%) = 0.969" in workers["W2"][1]


CONTRARY = {"left": "to the right of", "right": "to the left of", "front": "behind", "behind": "in front of"}


@pytest.mark.parametrize("misses_gold", [True, False])
def test_a_worker_contradicted_by_peers_is_flagged_only_with_a_missed_gold_unit(
    make_workspace, tmp_path, misses_gold
) -> None:
    ws = make_workspace()
    seed_workspace(ws, gold=(0,))  # task 0: red mug left of the blue bowl
    honest = good_assignments(workers=("W1", "W2"))
    gold = "Put the red mug to the right of the blue bowl." if misses_gold else "Put the red mug west of the bowl."
    answers = []
    for i in range(12):
        _, kind, colour, relation, ref_kind, ref_colour, _ = TASKS[i % len(TASKS)]
        side = CONTRARY.get(relation, "next to")
        answers.append((i, gold if i == 0 else f"Move the {colour} {kind} {side} the {ref_colour} {ref_kind}.", 30.0))
    contrary = [Assignment(f"C{h}", "W3", h, answers[3 * (h - 1) : 3 * h], submit=datetime(2026, 3, 1, 13, 0, h))
                for h in range(1, 5)]  # fmt: skip
    load(ws, tmp_path, honest + contrary)
    run_qc(ws, QCConfig())
    with ws.connect(read_only=True) as con:
        workers = {
            r[0]: r[1:] for r in con.execute("SELECT worker_id, flagged, flag_reasons FROM qc_workers").fetchall()
        }
    # both other workers contradict the side of its seven pairs with one, and agree with the
    # reference of its two "near" pairs ("between" pairs are not compared): 7 of 9
    if misses_gold:
        assert workers["W3"] == (
            True, "gold: 0 of 1 units passed, peers: 7 of 9 pairs contradicted by the other workers, "
            "P(accuracy < 50%) = 0.967"
        )  # fmt: skip
    else:  # disagreeing with peers is no proof on its own: they may be the ones who are wrong
        assert workers["W3"] == (False, "")
    assert workers["W1"] == workers["W2"] == (False, "")


def test_gold_units_worded_as_people_word_them_pass(make_workspace, tmp_path) -> None:
    ws = make_workspace()
    seed_workspace(ws, gold=(0, 3, 4))  # left, front, right
    said = [
        Assignment("G1", "W1", 1, [(0, "Place the red mug west of the blue bowl.", 30.0)]),
        Assignment("G2", "W2", 2, [(3, "Brown teddy bear is placed directly beneath orange box", 30.0)]),
        Assignment("G3", "W3", 2, [(4, "Place the purple ball east of the black cup.", 30.0)]),
        Assignment("G4", "W4", 1, [(0, "Put the red mug so that the blue bowl is on its right.", 30.0)]),
        Assignment("G5", "W5", 2, [(3, "move the teddy bear right in front of the box", 30.0)]),
    ]
    load(ws, tmp_path, said)
    run_qc(ws, QCConfig())
    assert flags_of(ws) == {}
    assert {d[0] for d in decisions_of(ws).values()} == {"approve"}


def test_beta_below_is_the_posterior_probability() -> None:
    assert beta_below(0.5, 0, 0) == pytest.approx(0.5)
    assert beta_below(0.5, 0, 1) == pytest.approx(0.75)  # Beta(1, 2)
    assert beta_below(0.5, 3, 0) == pytest.approx(0.0625)  # Beta(4, 1): 0.5 ** 4
    assert beta_below(0.5, 500, 500) == pytest.approx(0.5, abs=0.02)


def test_target_terms_use_the_catalog() -> None:
    terms = target_terms("teddy bear", "silver")
    assert {"teddy", "bear", "bears", "silver", "grey", "gray", "metallic"} <= set(terms)
    assert "coffee" not in target_terms("mug", "red") and "mug" in target_terms("mug", "red")
    assert {"left", "put", "mug", "teal"} <= ENGLISH_WORDS


def test_flagged_worker_sends_other_answers_to_review(ws, tmp_path) -> None:
    bad = [Assignment(f"B{h}", "WBAD", h, [(3 * (h - 1) + k, "asdf qwer zxcv", 2.0) for k in range(3)]) for h in (1, 2)]
    bad.append(Assignment("B3", "WBAD", 3, [(6, "Move the red mug so it sits left of the bowl.", 30.0)]))
    load(ws, tmp_path, good_assignments(workers=("W1",)) + bad)
    result = run_qc(ws, QCConfig())
    with ws.connect(read_only=True) as con:
        worker = con.execute(
            "SELECT flagged, flag_reasons, n_answers FROM qc_workers WHERE worker_id = 'WBAD'"
        ).fetchone()
        good_worker = con.execute("SELECT flagged FROM qc_workers WHERE worker_id = 'W1'").fetchone()[0]
        answer = con.execute("SELECT decision, reasons FROM qc_answer_decisions WHERE answer_id = 'B3-1'").fetchone()
    assert worker[0] and "failure rate" in worker[1] and worker[2] == 7
    assert not good_worker
    assert answer[0] == "review" and "worker flagged" in answer[1]
    decisions = decisions_of(ws)
    assert decisions["B1"][0] == "reject" and "3 of 3 answers rejected" in decisions["B1"][1]
    assert decisions["B3"][0] == "review"
    assert {a.assignment_id: decisions[a.assignment_id] for a in good_assignments(workers=("W1",))} == {
        a.assignment_id: ("approve", "") for a in good_assignments(workers=("W1",))
    }
    assert result.n_workers_flagged == 1


def test_every_assignment_gets_a_decision_and_reruns_replace_them(ws, tmp_path) -> None:
    load(ws, tmp_path, good_assignments() + [Assignment("S1", "W7", 2, [(3, "Put bear front", 20.0)])])
    first = run_qc(ws, QCConfig())
    assert decisions_of(ws)["S1"] == ("reject", decisions_of(ws)["S1"][1])
    # Loosen too_short: S1 now passes; the decisions are replaced, the history keeps both runs.
    second = run_qc(ws, dataclasses.replace(QCConfig(), min_words=3))
    assert second.run_id == first.run_id + 1
    assert decisions_of(ws)["S1"][0] == "approve"
    with ws.connect(read_only=True) as con:
        history = con.execute(
            "SELECT run_id, decision FROM qc_decision_history WHERE assignment_id = 'S1' ORDER BY run_id"
        ).fetchall()
        n_assignments = con.execute("SELECT count(*) FROM assignments").fetchone()[0]
        n_decided = con.execute(
            "SELECT count(*) FROM qc_decisions WHERE decision IN ('approve', 'reject', 'review')"
        ).fetchone()[0]
        runs = con.execute("SELECT count(*) FROM qc_runs").fetchone()[0]
    assert history == [(first.run_id, "reject"), (second.run_id, "approve")]
    assert n_assignments == n_decided and runs == 2


def test_rules_can_be_turned_off_or_moved(ws, tmp_path) -> None:
    load(ws, tmp_path, [Assignment("X1", "W1", 1, [(2, "Move block.", 20.0)])])
    config = QCConfig(reject_rules=["empty"], review_rules=["too_short"])
    run_qc(ws, config)
    assert decisions_of(ws)["X1"][0] == "review"
    run_qc(ws, QCConfig(reject_rules=[], review_rules=[]))
    assert decisions_of(ws)["X1"][0] == "approve"
    with pytest.raises(ConfigError, match="unknown rule"):
        QCConfig(reject_rules=["nope"])
    with pytest.raises(ConfigError, match="both"):
        QCConfig(reject_rules=["empty"], review_rules=["empty"])
    assert set(QCConfig().active_rules) == set(QC_RULES)


def test_overrides_win_and_decisions_file_has_mturk_format(ws, tmp_path) -> None:
    rows = good_assignments(n_hits=1) + [Assignment("R1", "W3", 1, [(0, "", 20.0), (1, "", 20.0), (2, "", 20.0)])]
    load(ws, tmp_path, rows)
    run_qc(ws, QCConfig())
    runner = CliRunner()
    out = tmp_path / "upload.csv"
    result = runner.invoke(app, ["decisions", "-w", str(ws.root), "--out", str(out)])
    assert result.exit_code == 0, result.output
    with open(out, encoding="utf-8", newline="") as handle:
        records = list(csv.DictReader(handle))
    header = list(records[0])
    assert header[:2] == ["HITId", "HITTypeId"] and header[-2:] == ["Approve", "Reject"]
    by_id = {r["AssignmentId"]: r for r in records}
    assert by_id["A0001"]["Approve"] == "x" and by_id["A0001"]["Reject"] == ""
    # The worker reads what to do, never QC's internal reason ("empty answer").
    assert by_id["R1"]["Approve"] == "" and "Pairs 1, 2 and 3: The description was empty" in by_id["R1"]["Reject"]
    assert "empty answer" not in by_id["R1"]["Reject"]
    assert by_id["R1"]["Answer.taskAnswers"].startswith("[{")
    plain = list(csv.DictReader(open(out.with_name("upload.plain.csv"), encoding="utf-8")))
    assert {r["assignment_id"]: r["decision"] for r in plain}["R1"] == "reject"
    # A person approves R1: the next qc run keeps that decision.
    result = runner.invoke(app, ["decisions", "-w", str(ws.root), "--set", "R1=approve:checked by hand"])
    assert result.exit_code == 0, result.output
    run_qc(ws, QCConfig())
    assert decisions_of(ws)["R1"] == ("approve", "decided by a person: checked by hand")
    bad = runner.invoke(app, ["decisions", "-w", str(ws.root), "--set", "NOPE=approve"])
    assert bad.exit_code == 2 and "no assignment" in bad.output
    written = write_decisions(ws, tmp_path / "all.csv", include_decided=True)
    assert written["assignments"] == 3


def test_assignment_without_mappable_answers_is_reviewed(ws, tmp_path) -> None:
    from pathlib import Path

    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "ingest" / "real_batch_results_transcribe_2015.csv"
    with ws.connect() as con:
        ingest_file(con, fixture, root=ws.root)
    run_qc(ws, QCConfig())
    decisions = decisions_of(ws)
    assert len(decisions) == 6
    assert all(d == "review" and "no answer could be mapped" in r for d, r in decisions.values())


def test_model_check_is_a_review_signal(ws, tmp_path) -> None:
    load(ws, tmp_path, good_assignments(n_hits=1, workers=("W1",)))

    def fake_model(workspace, checkpoint, answers):
        return {answer_id: (0.1 if answer_id.endswith("-2") else 0.9) for answer_id, _, _ in answers}

    result = run_qc(ws, QCConfig(), model_checkpoint="fake.pt", model_check=fake_model)
    assert result.flags["model_check"] == 1
    with ws.connect(read_only=True) as con:
        checks = con.execute("SELECT count(*), count(*) FILTER (WHERE NOT satisfied) FROM qc_model_checks").fetchone()
        decision = con.execute("SELECT decision FROM qc_answer_decisions WHERE answer_id = 'A0001-2'").fetchone()[0]
    assert checks == (3, 1) and decision == "review"  # never a rejection


def test_cli_qc_and_workers(ws, tmp_path) -> None:
    load(ws, tmp_path, good_assignments())
    runner = CliRunner()
    result = runner.invoke(app, ["qc", "-w", str(ws.root)])
    assert result.exit_code == 0, result.output
    assert "8 assignments: 8 approve" in result.output
    result = runner.invoke(app, ["workers", "-w", str(ws.root)])
    assert result.exit_code == 0 and "W1" in result.output and "W2" in result.output
    missing = runner.invoke(app, ["qc", "-w", str(ws.root), "--with-model", "no-such-checkpoint"])
    assert missing.exit_code == 2 and "Traceback" not in missing.output


FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")  # OWASP's list of first characters a spreadsheet runs


def test_decisions_files_neutralise_formula_cells_and_keep_mturk_ids(ws, tmp_path) -> None:
    """Worker text and WorkerIds that start like a formula reach neither CSV as one (OWASP)."""
    attack = '=HYPERLINK("http://evil.example/?"&A1,"x")'
    texts = [f"{start}Put the red mug to the left of the blue bowl." for start in FORMULA_STARTS]
    rows = [
        Assignment(f"3KZ9{n:04d}", worker, 1, [(k, texts[(n + k) % len(texts)], 20.0) for k in range(3)])
        for n, worker in enumerate([attack, "+W2", "-W3", "@W4", "A1B2C3"])
    ]
    with ws.connect() as con:
        ingest_file(con, write(tmp_path / "r.csv", results_csv(rows, flatten=True)), root=ws.root)
    run_qc(ws, QCConfig())
    written = write_decisions(ws, tmp_path / "upload.csv")
    for path in (written["mturk"], written["plain"]):
        with open(path, encoding="utf-8", newline="") as handle:
            cells = [cell for record in csv.reader(handle) for cell in record]
        assert not [c for c in cells if c.startswith(FORMULA_STARTS)], path
        assert "'" + attack in cells
    raw = open(written["mturk"], encoding="utf-8", newline="").read()
    assert raw.startswith('"HITId",') and raw.endswith("\r\n")
    upload = list(csv.DictReader(open(written["mturk"], encoding="utf-8", newline="")))
    # The ids MTurk matches come back as ingested; worker text comes back with the quote in front.
    assert {(u["AssignmentId"], u["HITId"]) for u in upload} == {(r.assignment_id, "b0000abcd-h0001") for r in rows}
    by_id = {u["AssignmentId"]: u for u in upload}
    assert by_id["3KZ90004"]["WorkerId"] == "A1B2C3" and by_id["3KZ90001"]["WorkerId"] == "'+W2"
    assert by_id["3KZ90000"]["Answer.instruction_1"] == "'" + texts[0]


# --- real people's text (the development corpus, read from ../shared; skipped where it is absent) ---

CORPUS = corpus_path(Path(__file__).resolve().parents[2])
needs_corpus = pytest.mark.skipif(not CORPUS.exists(), reason=f"the development corpus is not at {CORPUS}")


@pytest.fixture(scope="module")
def corpus() -> list:
    return read_corpus(CORPUS)


def real_text(corpus, relation, pattern, target, reference, other="the green block") -> tuple[str, str]:
    """The first corpus text of ``relation`` matching ``pattern``, adapted to the pair, and its original."""
    names = block_names(corpus)
    for item in corpus:
        if (relation is None or item.relation == relation) and re.search(pattern, item.text, re.IGNORECASE):
            return adapt(item, names[item.decoration], target, reference, [other]), item.text
    raise AssertionError(f"no corpus text of {relation} matches {pattern!r}")


@pytest.mark.slow
@needs_corpus
def test_real_texts_pass_every_rule_and_unmodified_ones_are_off_topic(make_workspace, tmp_path, corpus) -> None:
    ws = make_workspace()
    seed_workspace(ws, gold=(0, 3))  # task 0: red mug left of blue bowl; task 3: brown teddy bear in front of box
    mug, bear = ("the red mug", "the blue bowl"), ("the brown teddy bear", "the orange box")
    west, _ = real_text(corpus, "left", r"\bwest of\b", *mug)  # a compass word
    its, _ = real_text(corpus, "left", r"\bso that \S+ is on its right\b", *mug)  # read from the reference's side
    beneath, _ = real_text(corpus, "front", r"\bbeneath\b", *bear)  # the image's sense
    south, _ = real_text(corpus, "front", r"^place block \d+ south of block \d+\.$", *bear)
    after, _ = real_text(corpus, None, r"\bafter\b", "the green block", "the silver can", "the red mug")  # order
    ordinal, _ = real_text(corpus, "left", r"\bsecond open space\b", *mug)
    formulaic, _ = real_text(corpus, "left", r"^move the \w+ block to the left of the \w+ block\.?$", *mug)
    mistyped, _ = real_text(corpus, None, r"\bblock \d{3,}\b", *mug)  # "block 111": a typo for a block number
    _, unmodified = real_text(corpus, "left", r"^place block \d+ west of block \d+\.$", *mug)
    _, unmodified_logo = real_text(corpus, "left", r"^move the \w+ block to the left of the \w+ block\.?$", *mug)
    t0 = datetime(2026, 3, 1, 12, 0, 0)
    rows = [
        Assignment("R1", "P1", 1, [(0, west, 30.0)], submit=t0),
        Assignment("R2", "P2", 1, [(0, its, 30.0)], submit=t0),
        Assignment("R3", "P3", 2, [(3, beneath, 30.0)], submit=t0),
        Assignment("R4", "P4", 2, [(3, south, 30.0)], submit=t0),
        Assignment("R5", "P5", 1, [(2, after, 30.0)], submit=t0),
        Assignment("R6", "P6", 1, [(0, ordinal, 30.0)], submit=t0),
        # the same formulaic sentence from two people
        Assignment("R7", "P7", 1, [(0, formulaic, 30.0)], submit=t0 + timedelta(minutes=1)),
        Assignment("R8", "P8", 1, [(0, formulaic, 30.0)], submit=t0 + timedelta(minutes=2)),
        Assignment("R9", "P10", 3, [(6, mistyped, 30.0)], submit=t0),
        # real text about another scene, pasted unmodified
        Assignment("X1", "P9", 1, [(0, unmodified, 30.0)], submit=t0),
        Assignment("X2", "P9", 2, [(4, unmodified_logo, 30.0)], submit=t0),
    ]
    load(ws, tmp_path, rows)
    run_qc(ws, QCConfig())
    flags = flags_of(ws)
    genuine = [f"R{i}-1" for i in range(1, 10)]
    assert {a: flags.get(a, {}) for a in genuine} == {a: {} for a in genuine}
    assert {d[0] for a, d in decisions_of(ws).items() if a.startswith("R")} == {"approve"}
    assert "off_topic" in flags["X1-1"] and "off_topic" in flags["X2-1"]
    assert decisions_of(ws)["X1"][0] == decisions_of(ws)["X2"][0] == "reject"


@needs_corpus
def test_one_persons_sentence_for_two_pairs_that_differ_in_a_colour_it_does_not_name_is_no_copy(
    make_workspace, tmp_path, corpus
) -> None:
    ws = make_workspace()
    seed_workspace(ws, gold=())
    with ws.connect() as con:  # task 6 is task 0 (mug left of the bowl) with a green mug
        con.execute("UPDATE objects SET colour = 'green' WHERE scene_id = ? AND obj_index = 0", [scene_id(6)])
    # "Move block 13 to the left of block 12": a sentence one person may write for two moves
    said = r"^(?:move|place) block \d+ to the left of block \d+\.?$"
    plain, _ = real_text(corpus, "left", said, "the mug", "the bowl")
    red, _ = real_text(corpus, "left", said, "the red mug", "the bowl")
    t0 = datetime(2026, 3, 1, 12, 0, 0)
    load(ws, tmp_path, [
        Assignment("P1", "W1", 1, [(0, plain, 30.0)], submit=t0),
        Assignment("P2", "W1", 3, [(6, plain, 30.0)], submit=t0 + timedelta(minutes=1)),
        Assignment("Q1", "W2", 1, [(0, red, 30.0)], submit=t0),
        Assignment("Q2", "W2", 3, [(6, red, 30.0)], submit=t0 + timedelta(minutes=1)),  # names the other colour
    ])  # fmt: skip
    run_qc(ws, QCConfig())
    flags = flags_of(ws)
    assert "duplicate" not in flags.get("P2-1", {}) and "same worker" in flags["Q2-1"]["duplicate"]


@needs_corpus
def test_a_side_said_of_it_is_the_references_side(make_workspace, tmp_path, corpus) -> None:
    ws = make_workspace()
    seed_workspace(ws, gold=(2, 3, 4))  # green block behind the can; teddy bear in front of the box; ball right
    bear, block = ("the brown teddy bear", "the orange box"), ("the green block", "the silver can")
    # a block put so that another one is immediately above it goes below (in front of) that one
    said = r"^move block \d+ so that block \d+ is (?:immediately |directly )?above it\.?$"
    below_it, _ = real_text(corpus, "front", said, *bear)
    wrong, _ = real_text(corpus, "front", said, *block)
    # "so that it is one row above the X cube and one row to the right of it": there "it" is the cube
    right_of_it, _ = real_text(corpus, "behind-right", r"so that it is one row above .* to the right of it\.?$",
                               "the purple ball", "the black cup")  # fmt: skip
    load(ws, tmp_path, [
        Assignment("I1", "W1", 2, [(3, below_it, 30.0)]),
        Assignment("I2", "W2", 1, [(2, wrong, 30.0)]),
        Assignment("I3", "W3", 2, [(4, right_of_it, 30.0)]),
    ])  # fmt: skip
    run_qc(ws, QCConfig())
    flags = flags_of(ws)
    assert "I1-1" not in flags and "I3-1" not in flags, flags
    assert flags["I2-1"]["failed_gold"] == "failed gold unit: says front, the unit is behind"
