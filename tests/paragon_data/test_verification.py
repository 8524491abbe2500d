"""The verification round: clicks to table metres, scoring with ambiguity, ingest of verify rows, QC."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from paragon_data.camera import TABLE_TOP_Z, Camera, sample_camera
from paragon_data.cli import app
from paragon_data.config import QCConfig
from paragon_data.feedback import NOT_FOLLOWED, VERIFY_SENTENCE, assignment_messages
from paragon_data.ingest.load import ingest_file
from paragon_data.programs import Clause, Program
from paragon_data.qc import run_qc
from paragon_data.relations import Frame, Layout
from paragon_data.scenes import WORKSPACE_BOUNDS
from paragon_data.verification import (
    ClickScore,
    TaskGeometry,
    click_to_table,
    load_geometry,
    score_click,
    score_clicks,
)
from tests.paragon_data.ingest.helpers import Assignment, good_assignments, results_csv, seed_workspace, task_id, write
from tests.paragon_data.test_feedback import INTERNAL
from tests.paragon_data.verify_factory import (
    CAMERA,
    VBATCH,
    Verifier,
    add_scenes,
    add_verify_batch,
    clicks,
    placed,
    verify_csv,
)


def test_a_click_maps_back_to_the_table_point_the_camera_projected() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        camera = sample_camera(rng, 640, 480, jitter_m=0.05, jitter_deg=8.0)
        points = np.column_stack([rng.uniform(-0.4, 0.4, 20), rng.uniform(-0.27, 0.3, 20), np.full(20, TABLE_TOP_Z)])
        for point, (u, v) in zip(points, camera.project(points)):
            assert np.abs(click_to_table(camera, u, v) - point[:2]).max() < 1e-6


def test_a_click_maps_back_to_the_point_pybullet_projects() -> None:
    """The simulator's own matrices (those it renders the before image with) put a table point at
    a pixel; the click there maps back to the point."""
    import pybullet as p

    camera = sample_camera(np.random.default_rng(3), 640, 480, jitter_m=0.05, jitter_deg=8.0)
    view = np.array(p.computeViewMatrix(camera.eye, camera.target, camera.up)).reshape(4, 4).T
    projection = (
        np.array(p.computeProjectionMatrixFOV(camera.fov_deg, camera.width / camera.height, camera.near, camera.far))
        .reshape(4, 4)
        .T
    )
    for x, y in [(0.0, 0.0), (-0.3, 0.2), (0.35, -0.2), (0.1, 0.28)]:
        clip = projection @ view @ np.array([x, y, TABLE_TOP_Z, 1.0])
        ndc = clip[:3] / clip[3]
        u, v = (ndc[0] + 1) / 2 * camera.width, (1 - ndc[1]) / 2 * camera.height
        assert np.abs(click_to_table(camera, u, v) - (x, y)).max() < 1e-6


def test_a_click_above_the_horizon_scores_nothing_and_leaves_the_others_scored() -> None:
    level = Camera(eye=(0.0, -0.62, 1.0), target=(0.0, 0.5, 1.0), up=(0.0, 0.0, 1.0), fov_deg=45.0, width=640,
                   height=480)  # fmt: skip
    geometry = replace(_geometry([(0.0, 0.1)], [("left", (0,))], target_radius=0.04), camera=level)
    assert click_to_table(level, 320.0, 100.0) is None  # above the horizon, the image's middle row
    sky, table = score_clicks(geometry, np.array([[320.0, 100.0], [300.0, 470.0]]))
    assert sky == ClickScore(None, None, False, False)
    assert table == score_click(geometry, 300.0, 470.0) and table.table_x is not None


def test_clicks_scored_together_score_as_each_alone() -> None:
    geometry = _geometry([(-0.25, 0.1), (0.25, 0.1)], [("left", (0, 1))], target_radius=0.04)
    pixels = np.random.default_rng(1).uniform([0, 0], [640, 480], size=(50, 2))
    together = score_clicks(geometry, pixels)
    assert together == [score_click(geometry, u, v) for u, v in pixels]
    assert any(s.success for s in together) and not all(s.success for s in together)


@pytest.mark.slow
def test_the_true_placement_of_a_generated_scene_scores_success(generated) -> None:
    workspace, _ = generated
    with workspace.connect(read_only=True) as con:
        rows = con.execute("SELECT task_id, after_x, after_y FROM tasks ORDER BY task_id LIMIT 20").fetchall()
        geometry = load_geometry(con, [r[0] for r in rows])
    assert len(geometry) == len(rows)
    for task, x, y in rows:
        g = geometry[task]
        ((u, v),) = g.camera.project(np.array([[x, y, TABLE_TOP_Z]]))
        assert 0 <= u <= g.camera.width and 0 <= v <= g.camera.height
        score = score_click(g, u, v)
        assert abs(score.table_x - x) < 1e-6 and abs(score.table_y - y) < 1e-6
        assert score.success and score.on_table, task


def _geometry(refs: list[tuple[float, float]], clauses: list[tuple[str, tuple[int, ...]]], target_radius: float):
    """Object 0 is the target (at the front); ``refs`` are objects 1..; each clause names its
    candidates for one reference slot (the first candidate is the chosen ref)."""
    centres = np.array([(0.0, -0.2), *refs])
    frame = Frame.from_camera(CAMERA.eye, CAMERA.target, CAMERA.up)
    layout = Layout(centres=centres, radii=np.full(len(centres), target_radius), frame=frame, bounds=WORKSPACE_BOUNDS)
    program = Program(
        target=0, clauses=tuple(Clause(rel, (cands[0] + 1,), (tuple(c + 1 for c in cands),)) for rel, cands in clauses)
    )
    return TaskGeometry(program, layout, CAMERA)


def _pixel(x: float, y: float) -> tuple[float, float]:
    ((u, v),) = CAMERA.project(np.array([[x, y, TABLE_TOP_Z]]))
    return float(u), float(v)


def test_an_ambiguous_reference_holds_for_any_object_it_matches() -> None:
    # Two identical bowls at x = -0.25 and x = +0.25; "left of the bowl" holds left of either.
    refs = [(-0.25, 0.1), (0.25, 0.1)]
    ambiguous = _geometry(refs, [("left", (0, 1))], target_radius=0.04)
    only_first = _geometry(refs, [("left", (0,))], target_radius=0.04)
    between_them = _pixel(0.1, 0.1)  # left of the right bowl, right of the left one
    assert score_click(ambiguous, *between_them).success
    assert not score_click(only_first, *between_them).success
    assert score_click(only_first, *_pixel(-0.38, 0.1)).success
    assert not score_click(ambiguous, *_pixel(0.38, 0.1)).success  # right of both bowls


def test_success_needs_every_clause() -> None:
    geometry = _geometry([(0.0, 0.1)], [("left", (0,)), ("near", (0,))], target_radius=0.04)
    assert score_click(geometry, *_pixel(-0.13, 0.1)).success
    assert not score_click(geometry, *_pixel(-0.38, 0.1)).success  # left, not near


# --- ingest ----------------------------------------------------------------------------------


@pytest.fixture
def vws(make_workspace, tmp_path):
    """Write answers by W1 and W2 (tasks 0-11), scenes, and a verify batch of two HITs:
    HIT 1 = W1's answers A0001-1 (task 0), A0001-2 (task 1), gold task 2;
    HIT 2 = W2's answers A1001-1 (task 0), A1002-1 (task 3), gold task 4."""
    ws = make_workspace()
    seed_workspace(ws)
    add_scenes(ws)
    with ws.connect() as con:
        ingest_file(con, write(tmp_path / "write.csv", results_csv(good_assignments())), root=ws.root)
    add_verify_batch(ws, [[("A0001-1", 0), ("A0001-2", 1), (None, 2)], [("A1001-1", 0), ("A1002-1", 3), (None, 4)]])
    return ws


def _ingest(ws, tmp_path, verifiers, name="v.csv", flatten=False):
    with ws.connect() as con:
        return ingest_file(con, write(tmp_path / name, verify_csv(verifiers, flatten=flatten)), root=ws.root)


def _rows(ws):
    with ws.connect(read_only=True) as con:
        return {
            r[0]: r[1:]
            for r in con.execute(
                """SELECT verification_id, task_id, answer_id, gold, worker_id, verdict, reason, click_u, click_v,
                          table_x, table_y, on_table, success, self_verification, seconds, source, channel,
                          row_number, ingested_at
                   FROM verifications"""
            ).fetchall()
        }


def _quarantine(ws):
    with ws.connect(read_only=True) as con:
        return {
            (r[0], r[1]): r[2:]
            for r in con.execute(
                "SELECT quarantine_key, position, task_id, reason, line_number FROM ingest_quarantine"
            ).fetchall()
        }


@pytest.mark.parametrize("flatten", [False, True])
def test_verify_rows_are_scored_and_stored_with_provenance(vws, tmp_path, flatten) -> None:
    good0, bad0 = clicks(vws, 0)
    good2, _ = clicks(vws, 2)
    summary = _ingest(
        vws,
        tmp_path,
        [
            Verifier(
                "V1",
                "W3",
                1,
                [
                    placed(good0),
                    {"verdict": "cannot_follow", "reason": "<b>which</b> duck?", "seconds": 20},
                    placed(good2),
                ],
            ),
            Verifier("V2", "W4", 1, [placed(bad0), {"verdict": "several_fit", "seconds": 9}, placed(good2)]),
        ],  # fmt: skip
        flatten=flatten,
    )
    assert summary.quarantined == 0, _quarantine(vws)
    assert summary.verifications == 6 and summary.verifications_new == 6
    rows = _rows(vws)
    (
        task,
        answer,
        gold,
        worker,
        verdict,
        reason,
        u,
        v,
        x,
        y,
        on_table,
        success,
        own,
        seconds,
        source,
        channel,
        row,
        _,
    ) = rows["V1-1"]
    assert (task, answer, gold, worker, verdict, own, source, channel, row) == (
        task_id(0), "A0001-1", False, "W3", "placed", False, "human", "serve", 1
    )  # fmt: skip
    assert (u, v) == good0 and success and on_table and seconds == 12.0
    assert abs(np.subtract(CAMERA.project(np.array([[x, y, TABLE_TOP_Z]]))[0], good0)).max() < 1e-6
    assert rows["V2-1"][11] is False  # placed where the program does not hold
    assert rows["V1-2"][4:6] == ("cannot_follow", "<b>which</b> duck?") and rows["V1-2"][6] is None
    assert rows["V1-2"][11] is None  # success is NULL unless placed
    assert rows["V1-3"][2] is True and rows["V1-3"][1] is None  # gold: no answer
    with vws.connect(read_only=True) as con:
        batch, n_pairs = con.execute("SELECT batch_id, n_pairs FROM assignments WHERE assignment_id = 'V1'").fetchone()
    assert (batch, n_pairs) == (VBATCH, 3)


def test_bad_units_are_quarantined_with_the_reason_and_line(vws, tmp_path) -> None:
    good0, _ = clicks(vws, 0)
    summary = _ingest(
        vws,
        tmp_path,
        [
            Verifier("V1", "W3", 1, [placed((700.0, 20.0)), {"verdict": "maybe"}, {"verdict": "placed"}]),
            Verifier(
                "V2", "W4", 1, [placed(good0), {"click_x": "abc", "click_y": "3", "verdict": "placed"}, {"verdict": ""}]
            ),
        ],  # fmt: skip
    )
    assert summary.quarantined == 5 and summary.verifications == 1
    q = _quarantine(vws)
    assert q[("V1", 1)] == (task_id(0), "unit 1: click (700, 20) lies outside the 640x480 before image", 2)
    assert q[("V1", 2)][1] == "unit 2: verdict_2 is 'maybe', not one of placed, cannot_follow, several_fit"
    assert q[("V1", 3)][1] == "unit 3: verdict placed but no click (click_x_3, click_y_3 empty)"
    assert q[("V2", 2)][1] == "unit 2: click ('abc', '3') is not a number" and q[("V2", 2)][2] == 3
    assert q[("V2", 3)][1].startswith("unit 3: verdict_3 is empty")
    assert "no paragon answer fields" not in str(q)


def test_reingest_is_idempotent_and_a_new_version_updates(vws, tmp_path) -> None:
    good0, bad0 = clicks(vws, 0)
    first = [Verifier("V1", "W3", 1, [placed(bad0), {"verdict": "several_fit"}, {"verdict": "maybe"}])]
    _ingest(vws, tmp_path, first)
    before, quarantined = _rows(vws), _quarantine(vws)
    again = _ingest(vws, tmp_path, first)
    assert again.verifications == 2 and again.verifications_new == 0 and again.quarantined == 1
    assert _rows(vws) == before and _quarantine(vws) == quarantined
    changed = [Verifier("V1", "W3", 1, [placed(good0), {"verdict": "several_fit"}, {"verdict": "placed",
                                                                                    "click_x": 5, "click_y": 400}],
                        status="Approved")]  # fmt: skip
    update = _ingest(vws, tmp_path, changed, name="v2.csv")
    rows = _rows(vws)
    assert update.verifications == 3 and update.verifications_new == 1 and update.quarantined == 0
    assert rows["V1-1"][11] is True and rows["V1-1"][-1] == before["V1-1"][-1]  # first ingested_at kept
    assert _quarantine(vws) == {}


def test_cli_ingest_counts_the_verifications(vws, tmp_path) -> None:
    good0, _ = clicks(vws, 0)
    path = write(tmp_path / "v.csv", verify_csv([Verifier("V1", "W3", 1, [placed(good0), {"verdict": "maybe"},
                                                                           {"verdict": "several_fit"}])]))  # fmt: skip
    result = CliRunner().invoke(app, ["ingest", "-w", str(vws.root), str(path)])
    assert result.exit_code == 0, result.output
    assert "0 new answers (0 in all); 2 new verifications (2 in all); 1 quarantined" in result.output


def test_a_verifier_who_wrote_the_instruction_is_marked(vws, tmp_path) -> None:
    good0, _ = clicks(vws, 0)
    _ingest(vws, tmp_path, [Verifier("V1", "W1", 1, [placed(good0), {"verdict": "cannot_follow"}, placed(good0)])])
    rows = _rows(vws)
    assert rows["V1-1"][12] is True and rows["V1-2"][12] is True  # W1 wrote A0001-1 and A0001-2
    assert rows["V1-3"][12] is False  # the gold unit has no author


def test_an_unknown_hit_of_a_verify_batch_is_quarantined(vws, tmp_path) -> None:
    summary = _ingest(vws, tmp_path, [Verifier("V9", "W3", 7, [{"verdict": "several_fit"}])])
    assert summary.quarantined == 1
    assert _quarantine(vws)[("V9", 0)][1] == f"HIT {VBATCH}-h0007 is not a HIT of verify batch {VBATCH} (verify_units)"


# --- QC --------------------------------------------------------------------------------------

WRITES = [
    Assignment("A1", "W1", 1, [(0, "Put the red mug to the left of the blue bowl.", 20.0),
                               (1, "Put the yellow duck next to the white plate.", 20.0),
                               (2, "Move block behind.", 20.0)]),  # too_short: a wording rule
    Assignment("A2", "W1", 2, [(3, "Put the brown teddy bear in front of the orange box.", 20.0),
                               (4, "Move block 6 so it sits behind block 13.", 20.0),  # off_topic: stays
                               (5, "Put the orange cone between the white mugs.", 20.0)]),
    Assignment("A3", "W2", 1, [(0, "Place the red mug to the left of the blue bowl.", 21.0),
                               (1, "Place the yellow duck next to the white plate.", 21.0),
                               (2, "Put the green block behind the silver can.", 21.0)]),
]  # fmt: skip


@pytest.fixture
def qws(make_workspace, tmp_path):
    """The writes above; a verify batch: HIT 1 = A1-3, A3-3 (task 2), A2-2 (task 4), gold task 3;
    HITs 2-5 = gold task 3 alone."""
    ws = make_workspace()
    seed_workspace(ws)
    add_scenes(ws)
    with ws.connect() as con:
        ingest_file(con, write(tmp_path / "write.csv", results_csv(WRITES)), root=ws.root)
    add_verify_batch(ws, [[("A1-3", 2), ("A3-3", 2), ("A2-2", 4), (None, 3)]] + [[(None, 3)]] * 4)
    return ws


def _verifiers(ws) -> list[Verifier]:
    (g2, b2), (g3, b3), (g4, _) = clicks(ws, 2), clicks(ws, 3), clicks(ws, 4)
    cannot = {"verdict": "cannot_follow", "reason": "which can?", "seconds": 15}
    out = [
        Verifier("V3", "W3", 1, [placed(g2), cannot, placed(g4), placed(g3)]),
        Verifier("V4", "W4", 1, [placed(g2), placed(b2), placed(g4), placed(g3)]),
        Verifier("V5", "W5", 1, [placed(g2), placed(b2), placed(g4), placed(b3)]),
        Verifier("V6", "W6", 1, [placed(g2), cannot, placed(g4), placed(b3)]),  # one gold missed
        Verifier("V7", "W7", 1, [placed(g2), placed(b2), placed(g4), placed(g3)]),
        Verifier("V8", "W8", 1, [placed(g2), placed(b2), placed(g4), placed(g3)]),
    ]
    return out + [Verifier(f"V5-{h}", "W5", h, [placed(b3)]) for h in range(2, 6)]  # W5 misses every gold


def _answer_decisions(ws):
    with ws.connect(read_only=True) as con:
        return {
            r[0]: r[1:] for r in con.execute("SELECT answer_id, decision, reasons FROM qc_answer_decisions").fetchall()
        }


def test_qc_without_verification_decides_by_the_rules(qws) -> None:
    result = run_qc(qws, QCConfig())
    decisions = _answer_decisions(qws)
    assert decisions["A1-3"][0] == "reject" and "too short" in decisions["A1-3"][1]
    assert decisions["A3-3"] == ("approve", "")
    assert result.verification["verifications"] == 0


def test_qc_with_verification(qws, tmp_path) -> None:
    with qws.connect() as con:
        ingest_file(con, write(tmp_path / "v.csv", verify_csv(_verifiers(qws), units=4)), root=qws.root)
    result = run_qc(qws, QCConfig())
    decisions = _answer_decisions(qws)
    assert decisions["A1-3"] == ("approve", "")  # followed by 5 of 5: the wording rule is waived
    assert decisions["A2-2"][0] == "reject" and "off-topic" in decisions["A2-2"][1].lower()
    assert decisions["A3-3"][0] == "review"
    # six verifiers failed it; W5, who misplaces every gold unit, does not count
    assert f"{NOT_FOLLOWED} (5 of 5 verifiers failed)" in decisions["A3-3"][1]
    assert decisions["A3-1"][0] == "review"  # W2's instructions are seldom followed: flagged
    assert result.verification == {
        "verifications": 28, "self_verifications": 0, "verify_assignments": 10, "instructions_verified": 3,
        "instructions_followed": 2, "instructions_unfollowable": 1,
    }  # fmt: skip
    with qws.connect(read_only=True) as con:
        flags = dict(con.execute("SELECT answer_id, rule FROM qc_flags WHERE rule = 'not_followed'").fetchall())
        workers = {
            r[0]: r[1:]
            for r in con.execute(
                """SELECT worker_id, flagged, flag_reasons, n_verifications, n_verify_gold, n_verify_gold_passed,
                          n_verified, n_followed FROM qc_workers"""
            ).fetchall()
        }
        verdicts = {
            r[0]: r[1:] for r in con.execute("SELECT assignment_id, decision, reasons FROM qc_decisions").fetchall()
        }
    assert flags == {"A3-3": "not_followed"}
    flagged, reasons, *counts = workers["W2"]
    assert flagged and "instructions followed: 0 of 5 verifications" in reasons and counts == [0, 0, 0, 5, 0]
    assert workers["W1"][0] is False and workers["W1"][-2:] == (10, 10)
    flagged, reasons, *counts = workers["W5"]
    assert flagged and "verify gold: 0 of 5 units placed right" in reasons and counts == [8, 5, 0, 0, 0]
    assert workers["W6"][0] is False and workers["W6"][3:5] == (1, 0)
    assert verdicts["V3"][0] == "approve" and verdicts["V4"][0] == "approve"
    assert verdicts["V5"][0] == "reject" and verdicts["V5-2"][0] == "reject"  # strong evidence
    assert verdicts["V6"] == ("review", "1 gold unit(s) not placed where the program holds")  # one miss: review
    with qws.connect(read_only=True) as con:
        messages = assignment_messages(con, ["V5", "A1"])
    assert VERIFY_SENTENCE in messages["V5"] and VERIFY_SENTENCE not in messages["A1"]
    assert not INTERNAL.search(VERIFY_SENTENCE)  # a worker never reads QC's terms


def test_a_self_verification_never_counts(qws, tmp_path) -> None:
    (g2, _), (g3, _), (g4, _) = clicks(qws, 2), clicks(qws, 3), clicks(qws, 4)
    both = [Verifier(f"S{w}", w, 1, [placed(g2), placed(g2), placed(g4), placed(g3)]) for w in ("W1", "W3")]
    with qws.connect() as con:
        ingest_file(con, write(tmp_path / "v.csv", verify_csv(both, units=4)), root=qws.root)
    result = run_qc(qws, QCConfig())
    decisions = _answer_decisions(qws)
    assert decisions["A1-3"][0] == "reject"  # one counted verifier: too few to waive the rule
    assert result.verification["self_verifications"] == 2  # W1 wrote A1-3 and A2-2
    with qws.connect(read_only=True) as con:
        decision, reasons = con.execute(
            "SELECT decision, reasons FROM qc_decisions WHERE assignment_id = 'SW1'"
        ).fetchone()
    assert decision == "review" and "verified own instruction at unit(s) 1, 3 (not counted)" in reasons
    printed = CliRunner().invoke(app, ["qc", "-w", str(qws.root)])
    assert printed.exit_code == 0, printed.output
    assert "verification: 8 verifications in 2 verify assignments (2 by the instruction's author" in printed.output
    as_json = CliRunner().invoke(app, ["qc", "-w", str(qws.root), "--json"])
    assert json.loads(as_json.output)["verification"]["self_verifications"] == 2
