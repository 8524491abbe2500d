"""Simulated verifiers: clicks that follow good instructions, bad kinds as named, MTurk-shaped results.

The verify batches here are built by ``write_verify_batch``, a small factory that writes the
contract's batch.json and input.csv from a real generated workspace's tasks and a simulated
write batch (the real builder, ``make-hits --kind verify``, lives on another branch).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from datetime import datetime
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pytest
from typer.testing import CliRunner

from paragon_data import crowd as C
from paragon_data import crowd_verify as V
from paragon_data import hits as H
from paragon_data import mturk_format as mt
from paragon_data.camera import NOMINAL_EYE, NOMINAL_FOV_DEG, NOMINAL_TARGET, Camera
from paragon_data.cli import app
from paragon_data.config import CrowdConfig, HitsConfig
from paragon_data.instructions import ObjectWords
from paragon_data.programs import Clause, Program, holds
from paragon_data.relations import Frame, Layout
from paragon_data.workspace import Workspace, open_workspace

runner = CliRunner()
NOW = datetime(2026, 8, 1, 12, 0, 0)
WRITE_HITS = HitsConfig(pairs_per_hit=3, assignments=5, reward_usd=1.2, gold_fraction=0.1)
CROWD = CrowdConfig(workers=30, seed=1, bad_fraction=0.2)
UNIT_FIELDS = ("click_x", "click_y", "verdict", "reason", "seconds")


# --- the factory -------------------------------------------------------------------------------


def _units_of_write_batch(write_dir: Path) -> list[dict[str, Any]]:
    """One unit per simulated instruction of a write batch: its answer id, task, text and author."""
    _, rows = mt.read_results_csv(write_dir / C.RESULTS_NAME)
    units = []
    for row in rows:
        answers = json.loads(row["Answer.taskAnswers"])[0]
        for key in sorted(k for k in answers if k.startswith("instruction_")):
            k = key.rsplit("_", 1)[1]
            units.append(
                {
                    "task_id": answers[f"task_id_{k}"],
                    "answer_id": f"{row['AssignmentId']}-{k}",
                    "gold": False,
                    "text": answers[key],
                    "author_worker_id": row["WorkerId"],
                }
            )
    return units


def _templated_units(ws: Workspace, task_ids: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Gold units: each task's own templated instruction."""
    with ws.connect(read_only=True) as con:
        rows = con.execute(
            "SELECT task_id, min(text) FROM instructions WHERE source = 'template' GROUP BY task_id ORDER BY task_id"
        ).fetchall()
    wanted = set(task_ids) if task_ids is not None else None
    return [
        {"task_id": t, "answer_id": None, "gold": True, "text": text, "author_worker_id": None}
        for t, text in rows
        if wanted is None or t in wanted
    ]


def write_verify_batch(
    ws: Workspace,
    folder: Path,
    units: list[dict[str, Any]],
    verifiers: int = 2,
    units_per_hit: int = 5,
    settings_from: Path | None = None,
    seed: int = 0,
) -> Path:
    """A verify batch folder per the contract (batch.json, input.csv) dealing ``units`` into HITs."""
    base = H.load_manifest(settings_from) if settings_from else None
    settings = dict(base["settings"]) if base else _default_settings()
    settings.update(assignments=verifiers, verifiers=verifiers, units_per_hit=units_per_hit)
    batch_id = "bv" + hashlib.sha256(f"{folder.name}:{seed}".encode()).hexdigest()[:8]
    with ws.connect(read_only=True) as con:
        sizes = dict(
            (t, (w, h))
            for t, w, h in con.execute("SELECT task_id, width, height FROM images WHERE phase = 'before'").fetchall()
        )
    order = np.random.default_rng(seed).permutation(len(units))
    hits = []
    for start in range(0, len(units), units_per_hit):
        chosen = [units[int(i)] for i in order[start : start + units_per_hit]]
        hit_id = f"{batch_id}-h{len(hits) + 1:04d}"
        authors = sorted({u["author_worker_id"] for u in chosen if u["author_worker_id"]})
        entries = []
        for position, unit in enumerate(chosen, start=1):
            before = f"images/{unit['task_id']}-before.png"
            entries.append(
                {"position": position, **unit, "before": before, "before_url": before,
                 "image_size": list(sizes[unit["task_id"]])}
            )  # fmt: skip
        hits.append(
            {
                "hit_id": hit_id,
                "hit_index": len(hits) + 1,
                "author_hashes": [V.author_hash(batch_id, a) for a in authors],
                "units": entries,
            }
        )
    manifest = {
        "format": "paragon-hit-batch/1",
        "kind": "verify",
        "batch_id": batch_id,
        "seed": seed,
        "created_at": "2026-08-02T09:00:00Z",
        "paragon_version": "test",
        "settings": settings,
        "source_batches": [base["batch_id"]] if base else [],
        "hits": hits,
        "n_hits": len(hits),
        "n_units": len(units),
        "n_gold": sum(u["gold"] for u in units),
        "workspace": str(ws.root),
    }
    folder.mkdir(parents=True)
    (folder / H.MANIFEST_NAME).write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    columns = ["batch_id", "hit_id"] + [f"{f}_{k}" for k in range(1, units_per_hit + 1) for f in ("text", "before")]
    with open(folder / H.INPUT_NAME, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for hit in hits:
            values = {"batch_id": batch_id, "hit_id": hit["hit_id"]}
            for u in hit["units"]:
                values.update({f"text_{u['position']}": u["text"], f"before_{u['position']}": u["before_url"]})
            writer.writerow([values.get(c, "") for c in columns])
    return folder


def _default_settings() -> dict[str, Any]:
    from paragon_data.config import as_dict

    return as_dict(WRITE_HITS)


# --- fixtures ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ws(hits_source_workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    dest = tmp_path_factory.mktemp("crowd-verify") / "ws"
    shutil.copytree(hits_source_workspace, dest)
    return open_workspace(dest)


@pytest.fixture(scope="module")
def write_dir(ws: Workspace) -> Path:
    folder = H.build_batch(ws, WRITE_HITS, 24, now=NOW).folder
    C.simulate_batch(folder, ws, CROWD)
    return folder


@pytest.fixture(scope="module")
def verify_dir(ws: Workspace, write_dir: Path) -> Path:
    """Every instruction of the write batch and four gold units, two verifiers each."""
    units = _units_of_write_batch(write_dir) + _templated_units(ws)[:4]
    return write_verify_batch(ws, ws.root / "hits" / "verify", units, settings_from=write_dir)


@pytest.fixture(scope="module")
def simulated(verify_dir: Path, ws: Workspace) -> C.SimulationSummary:
    return V.simulate_verify_batch(verify_dir, ws, CROWD)


def _answers(path: Path) -> list[tuple[dict[str, str], dict[str, Any], dict[str, str]]]:
    """(results row, unit, unit's answer fields) for every unit of every assignment."""
    _, rows = mt.read_results_csv(path / C.RESULTS_NAME)
    manifest = H.load_manifest(path)
    hits = {h["hit_id"]: h for h in manifest["hits"]}
    out = []
    for row in rows:
        answers = json.loads(row["Answer.taskAnswers"])[0]
        for unit in hits[row["HITId"]]["units"]:
            k = unit["position"]
            out.append((row, unit, {f: answers[f"{f}_{k}"] for f in UNIT_FIELDS}))
    return out


@pytest.fixture(scope="module")
def scenes(ws: Workspace) -> dict[str, V.VerifyScene]:
    with ws.connect(read_only=True) as con:
        task_ids = [t for (t,) in con.execute("SELECT task_id FROM tasks").fetchall()]
    return V.load_verify_scenes(ws, task_ids)


def _succeeds(scenes: dict[str, V.VerifyScene], unit: dict[str, Any], fields: dict[str, str]) -> bool:
    """The contract's success rule: placed, and the task's program holds (ambiguity rule) where
    the click's ray meets the table."""
    if fields["verdict"] != "placed":
        return False
    scene = scenes[unit["task_id"]]
    scale = np.array([scene.camera.width, scene.camera.height]) / np.array(unit["image_size"])
    pixel = np.array([float(fields["click_x"]), float(fields["click_y"])]) * scale
    point = scene.camera.pixel_to_table(pixel[None])[0, :2]
    return bool(holds(scene.program, point[None], scene.layout)[0])


# --- clicks that follow instructions -----------------------------------------------------------


def test_good_verifiers_follow_templated_instructions(ws: Workspace, scenes, tmp_path: Path) -> None:
    folder = write_verify_batch(ws, tmp_path / "templated", _templated_units(ws), verifiers=8)
    V.simulate_verify_batch(folder, ws, CrowdConfig(workers=30, seed=2, bad_fraction=0.0))
    answers = _answers(folder)
    placed = [(u, f) for _, u, f in answers if f["verdict"] == "placed"]
    success = sum(_succeeds(scenes, u, f) for u, f in placed) / len(placed)
    assert len(answers) == 8 * len(_templated_units(ws))
    assert len(placed) / len(answers) >= 0.8  # templated texts name every object and relation
    assert success >= 0.8, success
    unambiguous = [f for _, u, f in answers if not scenes[u["task_id"]].program.ambiguous]
    ambiguous = [f for _, u, f in answers if scenes[u["task_id"]].program.ambiguous]
    assert all(f["verdict"] != "several_fit" for f in unambiguous)
    assert 0.1 <= np.mean([f["verdict"] == "several_fit" for f in ambiguous]) <= 0.7  # sometimes, not always


def test_instructions_of_bad_writers_are_followed_far_less_than_good_writers(
    simulated, verify_dir: Path, write_dir: Path, scenes
) -> None:
    writers = json.loads((write_dir / C.WORKERS_NAME).read_text(encoding="utf-8"))["workers"]
    verifiers = json.loads(simulated.workers_file.read_text(encoding="utf-8"))["workers"]
    followed: dict[str, list[bool]] = {"good": [], "bad": []}
    for row, unit, fields in _answers(verify_dir):
        if unit["gold"] or verifiers[row["WorkerId"]]["kind"] != "good":
            continue
        author = "good" if writers[unit["author_worker_id"]]["kind"] == "good" else "bad"
        followed[author].append(_succeeds(scenes, unit, fields))
    good, bad = (float(np.mean(followed[k])) for k in ("good", "bad"))
    assert len(followed["bad"]) >= 5 and len(followed["good"]) >= 40
    assert good >= 0.6 and bad <= 0.25 and good - bad >= 0.4, (good, bad)


def test_reading_finds_sides_objects_and_typos() -> None:
    scene = _toy_scene()
    read = V.read_instruction("Put the red mugg just rigth of the big blue bowl.", scene)
    assert read.atoms == {"right"} and read.names_target and read.foreign is None
    assert read.mentions == (
        V.Mention(frozenset({"mug"}), frozenset({"red"}), frozenset()),
        V.Mention(frozenset({"bowl"}), frozenset({"blue"}), frozenset({"large"}), frozenset({"right"})),
    )
    two = V.read_instruction("put the red mug right of the blue bowl and in front of the green bowl", scene)
    assert [m.atoms for m in two.mentions] == [frozenset(), {"right"}, {"front"}]  # each clause its own side
    assert V.read_instruction("move the mug right next to the bowl", scene).atoms == {"near"}
    assert V.read_instruction("move the mug so the bowl is on its left", scene).atoms == {"right"}
    assert V.read_instruction("put the mug on top of the bowl", scene).atoms == frozenset()
    other = V.read_instruction("Put the thing in the yellow box over there.", scene)
    assert not other.names_target and other.foreign == "box"


def test_the_understood_program_follows_the_words() -> None:
    scene = _toy_scene()  # the truth: the red mug right of the blue bowl

    def understood(text: str) -> Program | None:
        return V.understood_program(V.read_instruction(text, scene), scene)

    assert understood("put the red mug right of the blue bowl") == scene.program
    flipped = understood("put the red mug left of the blue bowl")
    assert flipped is not None and flipped.relations == ("left",)
    assert understood("put the mug by the bowl").relations == ("near",)
    assert understood("put the mug somewhere nice") is None  # no reference
    assert understood("put the red mug right of the yellow bowl") is None  # no such bowl: says nothing of it
    loose = understood("put the mug right of the bowl")  # two bowls, no colour given
    assert loose is not None and loose.clauses[0].candidates == ((1, 2),)


def test_a_wrong_side_is_clicked_on_the_wrong_side() -> None:
    scene = _toy_scene()
    good = V.Verifier(**{**_verifier_fields(), "kind": "good", "several_rate": 0.0})
    rng = np.random.default_rng(0)
    for text, expected in (
        ("put the red mug right of the blue bowl", True),
        ("put the red mug left of the blue bowl", False),
    ):
        answer = V.answer_unit(good, rng, text, scene, (640, 480))
        point = scene.camera.pixel_to_table(np.array([answer.click]))[0, :2]
        assert answer.verdict == "placed" and bool(holds(scene.program, point[None], scene.layout)[0]) is expected


# --- instructions as people write them (issue #32) ---------------------------------------------
# A row of objects across the middle of the table, seen from the nominal camera: the red mug to
# move, off the table in front (so no task already holds where it stands); two alike yellow
# blocks, left and right; two alike blue bowls between them, the right one farther back.
_ROW = (
    ("mug-red", "mug", "red", (0.0, -0.5)),
    ("block-yellow", "block", "yellow", (-0.25, 0.05)),
    ("block-yellow", "block", "yellow", (0.25, 0.05)),
    ("bowl-blue", "bowl", "blue", (-0.05, 0.1)),
    ("bowl-blue", "bowl", "blue", (0.1, 0.12)),
)


def _row_scene(relation: str, *candidates: tuple[int, ...]) -> V.VerifyScene:
    """``_ROW`` with the task "the red mug <relation> <candidates>", positions in the viewer's
    frame (metres right, metres away from the camera)."""
    camera = _toy_scene().camera
    frame = Frame.from_camera(camera.eye, camera.target, camera.up)
    axes = np.array([frame.right, frame.away])
    layout = Layout(
        centres=np.array([xy for *_, xy in _ROW]) @ axes,
        radii=np.array([0.04, 0.03, 0.03, 0.06, 0.06]),
        frame=frame,
        bounds=(-0.4, 0.4, -0.27, 0.3),
    )
    objects = tuple(ObjectWords(c, kind, colour, "medium") for c, kind, colour, _ in _ROW)
    clause = Clause(relation, tuple(slot[0] for slot in candidates), tuple(candidates))
    return V.VerifyScene("row", objects, Program(target=0, clauses=(clause,)), layout, camera)


def _followed(text: str, scene: V.VerifyScene, tries: int = 10) -> float:
    """Share of a careful good verifier's answers to ``text`` whose click satisfies the task's
    program (a click misses now and then: the error has a heavy tail)."""
    good = V.Verifier(**{**_verifier_fields(), "kind": "good", "several_rate": 0.0})
    hits = 0
    for seed in range(tries):
        answer = V.answer_unit(good, np.random.default_rng(seed), text, scene, (640, 480))
        if answer.verdict == "placed":
            point = scene.camera.pixel_to_table(np.array([answer.click]))[0, :2]
            hits += bool(holds(scene.program, point[None], scene.layout)[0])
    return hits / tries


@pytest.mark.parametrize(
    ("text", "relation", "reference"),
    [
        ("The red mug should be below and to the left of the blue bowl on the left.", "front-left", 3),
        ("Move the mug above the yellow block on the right.", "behind", 2),
        ("Push the red mug to the bottom right corner of the blue bowl on the right", "front-right", 4),
    ],
)
def test_image_sense_words_are_read_as_the_picture_shows(text: str, relation: str, reference: int) -> None:
    assert 0.8 <= _followed(text, _row_scene(relation, (reference,)))


def test_compass_words_are_read_in_the_viewers_frame() -> None:
    assert 0.8 <= _followed(
        "Place the red mug northwest of the yellow block on the right", _row_scene("behind-left", (2,))
    )


@pytest.mark.parametrize(
    "text", ["Move the mug beside the blue bowl on the left.", "put the mug by the blue bowl on the left"]
)
def test_beside_and_by_are_near(text: str) -> None:
    scene = _row_scene("near", (3,))
    assert V.understood_program(V.read_instruction(text, scene), scene).relations == ("near",)
    assert 0.8 <= _followed(text, scene)


def test_between_takes_both_references() -> None:
    scene = _row_scene("between", (1,), (2,))
    assert 0.8 <= _followed(
        "Put the red mug between the yellow block on the left and the yellow block on the right.", scene
    )


@pytest.mark.parametrize(
    ("text", "reference"),
    [
        ("The red mug should be below and to the left of the yellow block furthest right.", 2),
        ("The red mug should be in front of the yellow block on the left side", 1),
        ("put the mug behind the bowl nearest the top", 4),
        ("put the mug in front of the blue bowl closest to you", 3),
    ],
)
def test_a_superlative_or_side_after_the_noun_picks_one_of_alike_objects(text: str, reference: int) -> None:
    relation = "front-left" if "left of" in text else ("behind" if "behind" in text else "front")
    scene = _row_scene(relation, (reference,))
    reading = V.read_instruction(text, scene)
    assert V.understood_program(reading, scene).clauses[0].candidates == ((reference,),)
    assert reading.mentions[-1].atoms <= {"front", "left", "behind"}  # the picking side states no side of the move
    assert 0.8 <= _followed(text, scene)


def test_the_other_extreme_is_clicked_at_the_other_object() -> None:
    text = "The red mug should be below and to the left of the yellow block furthest left."
    assert _followed(text, _row_scene("front-left", (2,))) <= 0.2  # the words pick the left block


@pytest.mark.parametrize(
    "text",
    [
        "Move the red mug so it is above and to the left of either of the yellow blocks.",
        "The red mug should be behind one of the blocks.",
        "Please place the mug right from a yellow block",
        "put the mug behind any of the two yellow blocks",
    ],
)
def test_words_that_say_any_will_do_are_followed_and_rarely_called_several(text: str) -> None:
    relation = "behind-left" if "left of" in text else ("right" if "right from" in text else "behind")
    scene = _row_scene(relation, (1, 2))
    reading = V.read_instruction(text, scene)
    assert reading.mentions[-1].free
    assert 0.8 <= _followed(text, scene)
    vague = text.replace("either of the yellow blocks", "the yellow block").replace("one of the", "the")
    vague = vague.replace("from a", "from the").replace("any of the two yellow blocks", "the block")
    assert not V.read_instruction(vague, scene).mentions[-1].free


def test_just_below_is_in_front() -> None:
    assert 0.8 <= _followed("Set the mug just below the blue bowl on the right.", _row_scene("front", (4,)))


def test_typos_are_read_as_meant() -> None:
    scene = _row_scene("behind", (2,))
    assert 0.8 <= _followed("Plae the red mug bheind the yellow blcok on the rigth.", scene)


def _toy_scene() -> V.VerifyScene:
    """A red mug in front of a blue bowl, a green bowl beyond, seen from the nominal camera."""
    camera = Camera(eye=NOMINAL_EYE, target=NOMINAL_TARGET, up=(0.0, 0.0, 1.0), fov_deg=NOMINAL_FOV_DEG,
                    width=640, height=480)  # fmt: skip
    objects = (
        ObjectWords("mug-red", "mug", "red", "medium"),
        ObjectWords("bowl-blue", "bowl", "blue", "medium"),
        ObjectWords("bowl-green", "bowl", "green", "medium"),
    )
    layout = Layout(
        centres=np.array([[0.0, -0.2], [0.0, 0.05], [0.25, 0.15]]),
        radii=np.array([0.04, 0.06, 0.06]),
        frame=Frame.from_camera(camera.eye, camera.target, camera.up),
        bounds=(-0.4, 0.4, -0.27, 0.3),
    )
    program = Program(target=0, clauses=(Clause("right", (1,), ((1,),)),))
    return V.VerifyScene("toy", objects, program, layout, camera)


def _verifier_fields() -> dict[str, Any]:
    return dict(worker_id="SIMTEST", index=0, kind="good", click_error=0.01, tail=4.0, patience=1.0,
                several_rate=0.3, reason_rate=1.0, seconds_per_unit=20.0, productivity=1.0, arrival_minutes=1.0,
                approvals=((0, 0), (0, 0), (0, 0)))  # fmt: skip


# --- bad verifiers -----------------------------------------------------------------------------


def test_bad_kinds_behave_as_named(ws: Workspace, verify_dir: Path, tmp_path: Path) -> None:
    folder = tmp_path / "bad"
    shutil.copytree(verify_dir, folder)
    (folder / C.RESULTS_NAME).unlink(missing_ok=True)
    crowd = CrowdConfig(workers=9, seed=3, bad_fraction=1.0)
    summary = V.simulate_verify_batch(folder, ws, crowd)
    kinds = {w: e["kind"] for w, e in json.loads(summary.workers_file.read_text())["workers"].items()}
    assert summary.kinds == {k: 3 for k in V.VERIFIER_BAD_KINDS}
    by_kind: dict[str, list[tuple[dict, dict]]] = {k: [] for k in V.VERIFIER_BAD_KINDS}
    for row, unit, fields in _answers(folder):
        by_kind[kinds[row["WorkerId"]]].append((unit, fields))
    assert all(len(v) >= 10 for v in by_kind.values())
    assert all(f["verdict"] == "cannot_follow" and f["click_x"] == "" for _, f in by_kind["always_cannot_follow"])
    for kind in ("random_click", "centre_click"):
        assert all(f["verdict"] == "placed" for _, f in by_kind[kind])
    offsets = {
        kind: np.array([[float(f["click_x"]) / u["image_size"][0] - 0.5, float(f["click_y"]) / u["image_size"][1] - 0.5]
                        for u, f in by_kind[kind]])
        for kind in ("random_click", "centre_click")
    }  # fmt: skip
    assert np.abs(offsets["centre_click"]).max() < 0.06
    assert offsets["random_click"].std(axis=0).min() > 0.2  # uniform over the image: std 0.29
    assert all(float(f["seconds"]) <= 5.0 for v in by_kind.values() for _, f in v)


def test_bad_verifiers_are_dealt_in_the_stated_share(simulated) -> None:
    data = json.loads(simulated.workers_file.read_text(encoding="utf-8"))
    assert data["source"] == "simulated" and data["batch_kind"] == "verify"
    assert data["bad_kinds"] == list(V.VERIFIER_BAD_KINDS)
    assert sum(n for k, n in data["kinds"].items() if k != "good") == 6  # 0.2 of 30
    assert {k for k in data["kinds"] if k != "good"} == set(V.VERIFIER_BAD_KINDS)  # each kind, dealt in turn
    assert all(w.startswith("SIM") for w in data["workers"])


# --- authors never verify their own instructions ----------------------------------------------


def test_no_verifier_is_given_their_own_instruction(simulated, verify_dir: Path, write_dir: Path) -> None:
    writers = set(json.loads((write_dir / C.WORKERS_NAME).read_text(encoding="utf-8"))["workers"])
    verifiers = {row["WorkerId"] for row, _, _ in _answers(verify_dir)}
    assert verifiers <= writers  # one crowd: the exclusion has work to do
    for row, unit, _ in _answers(verify_dir):
        assert row["WorkerId"] != unit["author_worker_id"]


def test_a_pool_too_small_for_the_exclusion_is_refused(ws: Workspace, write_dir: Path, tmp_path: Path) -> None:
    units = _units_of_write_batch(write_dir)
    crowd = CrowdConfig(workers=2, seed=1, bad_fraction=0.2)
    pool = {v.worker_id for v in V.make_verifiers(crowd)}
    mine = [{**u, "author_worker_id": sorted(pool)[0]} for u in units[:5]]
    folder = write_verify_batch(ws, tmp_path / "small", mine, verifiers=2, settings_from=write_dir)
    with pytest.raises(C.CrowdError, match="did not write its instructions"):
        V.simulate_verify_batch(folder, ws, crowd)
    assert not (folder / C.RESULTS_NAME).exists()


# --- the results file --------------------------------------------------------------------------


def test_results_are_mturk_shaped_with_the_contracts_fields(simulated, verify_dir: Path) -> None:
    header, rows = mt.read_results_csv(simulated.results)
    manifest = H.load_manifest(verify_dir)
    with open(verify_dir / H.INPUT_NAME, newline="", encoding="utf-8") as handle:
        inputs = next(csv.reader(handle))
    assert header == [*mt.RESULT_COLUMNS, *(f"Input.{c}" for c in inputs), "Answer.taskAnswers", "Approve", "Reject"]
    assert len(rows) == manifest["n_hits"] * 2 == simulated.assignments
    hits = {h["hit_id"]: h for h in manifest["hits"]}
    decimal = re.compile(r"^\d+(\.\d)?$")
    for row in rows:
        assert row["RequesterAnnotation"] == f"paragon:simulated:{manifest['batch_id']}"
        answers = json.loads(row["Answer.taskAnswers"])[0]
        units = hits[row["HITId"]]["units"]
        expected = {"batch_id", "hit_id"} | {f"{f}_{u['position']}" for u in units for f in UNIT_FIELDS}
        assert set(answers) == expected and answers["hit_id"] == row["HITId"]
        for unit in units:
            k = unit["position"]
            verdict, x, y = answers[f"verdict_{k}"], answers[f"click_x_{k}"], answers[f"click_y_{k}"]
            assert verdict in V.VERDICTS and decimal.match(answers[f"seconds_{k}"])
            if verdict == "placed":
                assert decimal.match(x) and decimal.match(y)
                assert 0 <= float(x) < unit["image_size"][0] and 0 <= float(y) < unit["image_size"][1]
            else:
                assert x == y == ""
    verdicts = {f["verdict"] for _, _, f in _answers(verify_dir)}
    assert verdicts == set(V.VERDICTS)


@pytest.mark.slow  # runs the command in a second process
def test_the_same_seed_gives_identical_files_and_another_seed_does_not(
    simulated, verify_dir: Path, ws: Workspace, tmp_path: Path
) -> None:
    again = tmp_path / "again"
    shutil.copytree(verify_dir, again)
    (again / C.RESULTS_NAME).unlink(missing_ok=True)
    V.simulate_verify_batch(again, ws, CROWD)
    assert (again / C.RESULTS_NAME).read_bytes() == simulated.results.read_bytes()
    assert (again / C.WORKERS_NAME).read_bytes() == simulated.workers_file.read_bytes()
    V.simulate_verify_batch(again, ws, CrowdConfig(workers=30, seed=9, bad_fraction=0.2))
    assert (again / C.RESULTS_NAME).read_bytes() != simulated.results.read_bytes()
    # another process with another string hashing gives the same bytes (no set order leaks in)
    (again / C.RESULTS_NAME).unlink()
    command = [sys.executable, "-m", "paragon_data", "simulate-workers", str(again), "-w", str(ws.root)]
    command += ["--workers", "30", "--seed", "1", "--bad-fraction", "0.2"]
    env = {**os.environ, "PYTHONHASHSEED": "12345", "PYTHONPATH": str(Path(V.__file__).parents[1])}
    subprocess.run(command, check=True, capture_output=True, env=env)
    assert (again / C.RESULTS_NAME).read_bytes() == simulated.results.read_bytes()


def test_each_simulator_refuses_the_other_kind(verify_dir: Path, write_dir: Path, ws: Workspace) -> None:
    with pytest.raises(C.CrowdError, match="not a verify batch"):
        V.simulate_verify_batch(write_dir, ws, CROWD)
    with pytest.raises(C.CrowdError, match="is a verify batch"):
        C.simulate_batch(verify_dir, ws, CROWD)


def test_a_manifest_lacking_what_simulation_reads_is_refused_by_name(verify_dir: Path, ws: Workspace, tmp_path: Path):
    folder = tmp_path / "broken"
    shutil.copytree(verify_dir, folder)
    (folder / C.RESULTS_NAME).unlink(missing_ok=True)
    manifest = H.load_manifest(folder)
    del manifest["hits"][1]["units"][0]["text"]
    (folder / H.MANIFEST_NAME).write_text(json.dumps(manifest), encoding="utf-8")
    result = runner.invoke(app, ["simulate-workers", str(folder), "-w", str(ws.root)])
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert f"a unit of HIT {manifest['hits'][1]['hit_id']} has no 'text'" in result.output.replace("\n", "")
    assert not (folder / C.RESULTS_NAME).exists()


def test_cli_simulate_workers_dispatches_a_verify_batch(verify_dir: Path, ws: Workspace, tmp_path: Path) -> None:
    folder = tmp_path / "cli"
    shutil.copytree(verify_dir, folder)
    (folder / C.RESULTS_NAME).unlink(missing_ok=True)
    result = runner.invoke(
        app, ["simulate-workers", str(folder), "-w", str(ws.root), "--workers", "30", "--seed", "1", "--json"]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["batch_id"] == H.load_manifest(folder)["batch_id"]
    assert set(summary["kinds"]) == {"good", *V.VERIFIER_BAD_KINDS}
    _, rows = mt.read_results_csv(folder / C.RESULTS_NAME)
    assert "verdict_1" in json.loads(rows[0]["Answer.taskAnswers"])[0]
