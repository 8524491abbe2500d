"""Tests of ``paragon_data.programs``: validation, properties, JSON, margins and success."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from paragon_data.programs import (
    COMP_STAR_SIGNATURES,
    METRICS,
    Clause,
    Program,
    clause_margins,
    contains_comp_star,
    holds,
    placeable,
    program_margin,
    repeat_scores,
    scores,
    signature_of,
    success,
)
from paragon_data.relations import (
    COLLISION_CLEARANCE,
    NEAR_GAP,
    RELATIONS,
    Frame,
    Layout,
    placement_margin,
    relation_margin,
)

S = 1.0 / math.sqrt(2.0)
FRONT = Frame(right=(1.0, 0.0), away=(0.0, 1.0))


def approx(value: float) -> object:
    return pytest.approx(value, abs=1e-9)


def scene() -> Layout:
    """0: the target (old place), 1 and 2: identical mugs, 3: a bowl."""
    return Layout(
        centres=np.array([(0.0, -0.3), (0.0, 0.0), (0.5, 0.0), (0.25, 0.3)], dtype=float),
        radii=np.array([0.04, 0.05, 0.05, 0.06], dtype=float),
        frame=FRONT,
        bounds=(-0.6, 0.8, -0.5, 0.5),
    )


def left_of(ref: int, *candidates: int) -> Clause:
    return Clause("left", (ref,), (tuple(candidates) or (ref,),))


def one(relation: str, ref: int, candidates: tuple[int, ...] | None = None) -> Clause:
    return Clause(relation, (ref,), (candidates or (ref,),))


def between(a: int, b: int, ca: tuple[int, ...] | None = None, cb: tuple[int, ...] | None = None) -> Clause:
    return Clause("between", (a, b), (ca or (a,), cb or (b,)))


# --------------------------------------------------------------------------------------------
# Clause validation
# --------------------------------------------------------------------------------------------


def test_valid_clauses() -> None:
    c = one("near", 3)
    assert c.relation == "near" and c.refs == (3,) and c.candidates == ((3,),)
    b = between(1, 3, (1, 2), (3,))
    assert b.refs == (1, 3)
    for name in RELATIONS:
        if name == "between":
            between(1, 2)
        else:
            one(name, 1)


@pytest.mark.parametrize(
    "relation,refs,candidates",
    [
        ("between", (1,), ((1,),)),  # between takes two
        ("left", (1, 2), ((1,), (2,))),  # left takes one
        ("near", (), ()),  # none
        ("between", (1, 2, 3), ((1,), (2,), (3,))),  # three
        ("near", (1,), ((1,), (2,))),  # a slot too many
        ("between", (1, 2), ((1, 2),)),  # a slot too few
        ("left", (1,), ()),  # no slot at all
    ],
)
def test_clause_wrong_arity_raises(relation: str, refs: tuple, candidates: tuple) -> None:
    with pytest.raises(ValueError, match="reference"):
        Clause(relation, refs, candidates)


def test_clause_ref_missing_from_candidates_raises() -> None:
    with pytest.raises(ValueError, match="missing"):
        Clause("left", (1,), ((2, 3),))
    with pytest.raises(ValueError, match="missing"):
        Clause("between", (1, 3), ((1, 2), (2,)))
    with pytest.raises(ValueError, match="missing"):
        Clause("between", (1, 3), ((3,), (1,)))  # swapped slots


def test_clause_unknown_relation_raises() -> None:
    with pytest.raises(ValueError, match="unknown relation"):
        Clause("above", (1,), ((1,),))


def test_clause_ambiguous() -> None:
    assert not one("left", 1).ambiguous
    assert one("left", 1, (1, 2)).ambiguous
    assert not between(1, 3).ambiguous
    assert between(1, 3, (1, 2)).ambiguous
    assert between(1, 3, None, (3, 4)).ambiguous


# --------------------------------------------------------------------------------------------
# Program validation and properties
# --------------------------------------------------------------------------------------------


def test_program_clause_count() -> None:
    clauses = [one("left", 1), one("near", 3), between(1, 3), one("behind", 2)]
    with pytest.raises(ValueError, match="1 to 3"):
        Program(0, ())
    with pytest.raises(ValueError, match="1 to 3"):
        Program(0, tuple(clauses))
    for n in (1, 2, 3):
        assert len(Program(0, tuple(clauses[:n])).clauses) == n


def test_program_target_cannot_be_its_own_reference() -> None:
    with pytest.raises(ValueError, match="own reference"):
        Program(1, (one("left", 1),))
    # Also when the target only appears as an ambiguous candidate...
    with pytest.raises(ValueError, match="own reference"):
        Program(2, (one("left", 1, (1, 2)),))
    # ...in the second slot of "between"...
    with pytest.raises(ValueError, match="own reference"):
        Program(3, (between(1, 3),))
    with pytest.raises(ValueError, match="own reference"):
        Program(2, (between(1, 3, None, (3, 2)),))
    # ...or in a later clause.
    with pytest.raises(ValueError, match="own reference"):
        Program(3, (one("left", 1), one("near", 3)))


def test_program_properties_single() -> None:
    p = Program(0, (one("front-left", 3),))
    assert p.relations == ("front-left",)
    assert p.signature == "front-left"
    assert p.category == "single"
    assert p.comp_star is False
    assert p.ambiguous is False


def test_program_properties_comp() -> None:
    p = Program(0, (one("near", 3), one("left", 1, (1, 2)), one("front", 3)))
    assert p.relations == ("near", "left", "front")
    assert p.signature == "front+left+near"
    assert p.category == "comp"
    assert p.ambiguous is True
    assert p.comp_star is False
    two = Program(0, (one("right", 3), one("left", 1)))
    assert two.category == "comp"
    assert two.signature == "left+right"
    assert two.ambiguous is False


def test_comp_star_membership_is_order_free() -> None:
    a = Program(0, (one("left", 1), one("behind", 3)))
    b = Program(0, (one("behind", 3), one("left", 1)))
    assert a.signature == b.signature == "behind+left"
    assert a.comp_star and b.comp_star
    c = Program(0, (between(1, 2), one("front", 3)))
    assert c.signature == "between+front" and c.comp_star
    d = Program(0, (one("right", 1), one("near", 3), one("left", 2)))
    assert d.signature == "left+near+right" and d.comp_star
    # A held-out signature inside a longer program is held out too; other multisets are not.
    assert Program(0, (one("left", 1), one("behind", 3), one("near", 2))).comp_star
    assert not Program(0, (one("left", 1), one("front", 3), one("near", 2))).comp_star
    assert not Program(0, (one("left", 1), one("left", 2))).comp_star


def test_contains_comp_star_finds_a_held_out_signature_inside_a_longer_program() -> None:
    assert contains_comp_star(("left", "behind"))  # the signature itself, in any order
    assert contains_comp_star(("behind", "near", "left"))  # behind+left inside three relations
    assert contains_comp_star(("right", "behind-left", "behind-left"))  # behind-left+right, a repeat beside it
    assert not contains_comp_star(("left", "front", "near"))
    assert not contains_comp_star(("near", "right"))  # two of left+near+right: not the whole signature
    assert not contains_comp_star(("behind",))


def test_strict_comp_star_never_draws_a_held_out_signature_outside_comp_star() -> None:
    from paragon_data.tasks import TaskKind, sample_relations

    rng = np.random.default_rng(0)
    drawn = [sample_relations(rng, TaskKind(n_relations=3, comp_star=False), available=6) for _ in range(2000)]
    assert not [r for r in drawn if contains_comp_star(r)]
    assert {len(r) for r in drawn} == {3}


def test_comp_star_signatures_are_canonical_compositions() -> None:
    assert len(COMP_STAR_SIGNATURES) >= 1
    for sig in COMP_STAR_SIGNATURES:
        parts = sig.split("+")
        assert 2 <= len(parts) <= 3, sig
        assert all(p in RELATIONS for p in parts), sig
        assert signature_of(parts) == sig, f"{sig!r} is not in sorted (canonical) form"


def test_signature_of() -> None:
    assert signature_of(["near", "behind", "left"]) == "behind+left+near"
    assert signature_of(("left",)) == "left"
    assert signature_of(["left", "left"]) == "left+left"


# --------------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------------


def sample_programs() -> list[Program]:
    return [
        Program(0, (one("left", 1),)),
        Program(0, (one("left", 1, (1, 2)), one("near", 3))),
        Program(0, (between(1, 3, (1, 2), (3,)), one("behind-right", 2), one("front", 3))),
        Program(3, (between(2, 1, (2, 1), (1, 2)),)),
    ]


@pytest.mark.parametrize("program", sample_programs())
def test_json_round_trip(program: Program) -> None:
    text = program.to_json()
    back = Program.from_json(text)
    assert back == program
    assert back.to_json() == text
    assert isinstance(back.clauses, tuple)
    assert all(isinstance(c.refs, tuple) and isinstance(c.candidates, tuple) for c in back.clauses)
    assert all(isinstance(s, tuple) for c in back.clauses for s in c.candidates)
    assert (back.signature, back.category, back.comp_star, back.ambiguous) == (
        program.signature,
        program.category,
        program.comp_star,
        program.ambiguous,
    )
    assert json.loads(text) == program.to_dict()


def test_json_layout() -> None:
    p = Program(0, (one("left", 1, (1, 2)), between(1, 3)))
    data = json.loads(p.to_json())
    assert data == {
        "target": 0,
        "clauses": [
            {"relation": "left", "refs": [1], "candidates": [[1, 2]]},
            {"relation": "between", "refs": [1, 3], "candidates": [[1], [3]]},
        ],
    }
    # Keys are sorted, so the text is stable.
    assert p.to_json() == json.dumps(data, sort_keys=True)


def test_from_json_validates() -> None:
    good = '{"target": 0, "clauses": [{"relation": "near", "refs": [3], "candidates": [[3]]}]}'
    assert Program.from_json(good) == Program(0, (one("near", 3),))
    with pytest.raises(ValueError):
        Program.from_json('{"target": 3, "clauses": [{"relation": "near", "refs": [3], "candidates": [[3]]}]}')
    with pytest.raises(ValueError):
        Program.from_json('{"target": 0, "clauses": []}')
    with pytest.raises(ValueError):
        Program.from_json('{"target": 0, "clauses": [{"relation": "between", "refs": [3], "candidates": [[3]]}]}')


# --------------------------------------------------------------------------------------------
# Margins
# --------------------------------------------------------------------------------------------


def test_clause_margins_shape_and_values() -> None:
    layout = scene()
    program = Program(0, (one("left", 1), one("near", 3), between(1, 2)))
    points = np.random.default_rng(0).uniform(-0.6, 0.8, size=(40, 2))
    out = clause_margins(program, points, layout)
    assert out.shape == (3, 40)
    r = float(layout.radii[0])
    assert np.allclose(out[0], relation_margin("left", points, [(1,)], layout, r))
    assert np.allclose(out[1], relation_margin("near", points, [(3,)], layout, r))
    assert np.allclose(out[2], relation_margin("between", points, [(1,), (2,)], layout, r))


def test_clause_margins_use_the_targets_radius() -> None:
    # "near" is edge to edge, so it depends on the target's footprint, read from the layout.
    base = scene()
    program = Program(0, (one("near", 3),))
    point = np.array([[0.25, 0.1]])  # 0.2 m from the bowl's centre
    small = clause_margins(program, point, base)[0, 0]
    assert small == approx(NEAR_GAP - (0.2 - 0.06 - 0.04))
    bigger = Layout(base.centres, np.array([0.09, 0.05, 0.05, 0.06]), base.frame, base.bounds)
    assert clause_margins(program, point, bigger)[0, 0] == approx(small + 0.05)


def test_program_margin_is_min_over_clauses_and_rules() -> None:
    layout = scene()
    program = Program(0, (one("left", 2, (1, 2)), one("near", 3), one("behind", 1)))
    points = np.random.default_rng(1).uniform(-0.7, 0.9, size=(500, 2))
    got = program_margin(program, points, layout)
    rules = placement_margin(points, layout, 0, 0.04)
    clauses = [
        relation_margin("left", points, [(1, 2)], layout, 0.04),
        relation_margin("near", points, [(3,)], layout, 0.04),
        relation_margin("behind", points, [(1,)], layout, 0.04),
    ]
    expected = np.minimum.reduce([rules, *clauses])
    assert got.shape == (500,)
    assert np.allclose(got, expected)
    assert np.array_equal(placeable(program, points, layout), expected > 0)
    # The test scene must exercise both outcomes and each constraint binding somewhere.
    assert (expected > 0).any() and (expected <= 0).any()
    stacked = np.stack([rules, *clauses])
    assert set(np.argmin(stacked, axis=0)) == {0, 1, 2, 3}


def test_program_margin_hand_values() -> None:
    layout = scene()
    program = Program(0, (one("left", 1),))
    # (-0.2, 0): left of mug 1 by 0.2 sin45 = 0.1414; mug clearance 0.2 - 0.09 - 0.005 = 0.105.
    assert program_margin(program, np.array([-0.2, 0.0]), layout)[0] == approx(0.2 - 0.09 - COLLISION_CLEARANCE)
    # (-0.3, 0.0): left 0.3 sin45 = 0.212, 0.4 rule 0.1, clearance 0.205, bounds 0.26 -> 0.1.
    assert program_margin(program, np.array([[-0.3, 0.0]]), layout)[0] == approx(0.1)
    # (0.2, 0): right of mug 1, the clause fails by 0.2 sin45.
    assert program_margin(program, np.array([[0.2, 0.0]]), layout)[0] == approx(-0.2 * S)
    # (-0.06, 0): left of the mug but overlapping it.
    assert program_margin(program, np.array([[-0.06, 0.0]]), layout)[0] == approx(0.06 - 0.09 - COLLISION_CLEARANCE)


def test_program_margin_ambiguous_reference() -> None:
    layout = scene()
    unambiguous = Program(0, (one("left", 1),))
    ambiguous = Program(0, (one("left", 1, (1, 2)),))
    point = np.array([[0.3, 0.0]])  # right of mug 1, left of mug 2
    assert program_margin(unambiguous, point, layout)[0] < 0
    assert clause_margins(ambiguous, point, layout)[0, 0] == approx(0.2 * S)
    # The whole program also obeys the rules: clearance to mug 2 (0.2 - 0.09 - 0.005) binds.
    assert program_margin(ambiguous, point, layout)[0] == approx(0.2 - 0.09 - COLLISION_CLEARANCE)


def test_program_ignores_the_targets_old_place() -> None:
    layout = scene()
    # The target at (0, -0.3) is "front" of mug 1; putting it back is a valid placement.
    program = Program(0, (one("front", 1),))
    m = program_margin(program, layout.centres[0], layout)[0]
    assert m > 0
    assert m == approx(0.1)  # the 0.4 m rule binds: 0.4 - 0.3


# --------------------------------------------------------------------------------------------
# Success of weighted particles
# --------------------------------------------------------------------------------------------

# The last of each is 5 mm from the 0.4 m boundary: success is strict, margin > 0.
PASS_POINTS = np.array([[-0.2, 0.0], [-0.3, 0.0], [-0.25, 0.05], [-0.395, 0.0]])
FAIL_POINTS = np.array([[0.2, 0.0], [-0.06, 0.0], [-0.75, 0.0], [0.0, 0.25], [-0.405, 0.0]])


def left_of_mug() -> Program:
    return Program(0, (one("left", 1),))


def placeable_weight(program: Program, points: np.ndarray, weights: object, layout: Layout) -> float:
    """The ``placeable`` metric: the weight on placements that also obey the placement rules."""
    return scores(program, points, weights, layout).placeable


def test_metrics_by_hand_on_one_set_of_particles() -> None:
    layout = scene()
    # Left of mug 1 at (0, 0), the mug's radius 0.05, the target's 0.04, bounds x >= -0.6:
    points = np.array(
        [
            [-0.2, 0.0],  # holds, clear, on the table: every metric counts it
            [-0.06, 0.0],  # holds but overlaps the mug: success yes, placeable no
            [-0.39, 0.0],  # holds (0.39 m < 0.4 m), clear, on the table
            [0.2, 0.0],  # right of the mug: fails
        ]
    )
    weights = np.array([1.0, 5.0, 2.0, 2.0])  # normalised: 0.1, 0.5, 0.2, 0.2
    assert holds(left_of_mug(), points, layout).tolist() == [True, True, True, False]
    assert placeable(left_of_mug(), points, layout).tolist() == [True, False, True, False]
    got = scores(left_of_mug(), points, weights, layout)
    assert got.success == pytest.approx(0.1 + 0.5 + 0.2)
    assert got.placeable == pytest.approx(0.1 + 0.2)
    assert got.top1 == 1.0  # the heaviest (0.5) holds, though it is not placeable
    assert success(left_of_mug(), points, weights, layout) == got.success
    # The heaviest particle fails: top1 is 0 while success keeps the other weight.
    heavy_fail = scores(left_of_mug(), points, np.array([1.0, 1.0, 1.0, 7.0]), layout)
    assert (heavy_fail.success, heavy_fail.top1, heavy_fail.placeable) == (pytest.approx(0.3), 0.0, pytest.approx(0.2))
    # A tie for the heaviest: the first of them decides.
    assert scores(left_of_mug(), points[[3, 0]], np.array([1.0, 1.0]), layout).top1 == 0.0


def test_success_and_placeable_off_the_table() -> None:
    # A placement past the table's edge (x < -0.6 + 0.04) that holds "left" within 0.4 m of a
    # reference standing near the edge: success counts it, placeable does not.
    layout = Layout(
        centres=np.array([(0.0, -0.3), (-0.4, 0.0)]),
        radii=np.array([0.04, 0.05]),
        frame=FRONT,
        bounds=(-0.6, 0.8, -0.5, 0.5),
    )
    program = Program(0, (one("left", 1),))
    got = scores(program, np.array([[-0.58, 0.0]]), np.array([1.0]), layout)
    assert (got.success, got.top1, got.placeable) == (1.0, 1.0, 0.0)


def test_particle_fixtures_pass_and_fail() -> None:
    layout = scene()
    assert program_margin(left_of_mug(), PASS_POINTS[-1], layout)[0] == approx(0.005)
    assert program_margin(left_of_mug(), FAIL_POINTS[-1], layout)[0] == approx(-0.005)
    assert placeable(left_of_mug(), PASS_POINTS, layout).all()
    assert not placeable(left_of_mug(), FAIL_POINTS, layout).any()


def test_success_is_weight_of_passing_particles() -> None:
    layout = scene()
    points = np.concatenate([PASS_POINTS[:1], FAIL_POINTS])  # 1 pass, 5 fail
    weights = np.array([1.0, 2.0, 3.0, 3.0, 0.0, 1.0])
    assert placeable_weight(left_of_mug(), points, weights, layout) == pytest.approx(0.1)
    # Weights need not be normalised.
    assert placeable_weight(left_of_mug(), points, weights * 7.5, layout) == pytest.approx(0.1)
    assert placeable_weight(left_of_mug(), points, weights / weights.sum(), layout) == pytest.approx(0.1)
    points = np.concatenate([PASS_POINTS, FAIL_POINTS])  # 4 pass, 5 fail
    weights = np.array([0.1, 0.2, 0.2, 0.1, 0.1, 0.1, 0.1, 0.05, 0.05])
    assert placeable_weight(left_of_mug(), points, weights, layout) == pytest.approx(0.6)
    # Uniform weights: the fraction of passing particles.
    assert placeable_weight(left_of_mug(), points, np.ones(9), layout) == pytest.approx(4 / 9)
    assert isinstance(placeable_weight(left_of_mug(), points, np.ones(9), layout), float)


def test_success_all_fail_and_all_pass() -> None:
    layout = scene()
    assert placeable_weight(left_of_mug(), FAIL_POINTS, np.ones(len(FAIL_POINTS)), layout) == 0.0
    assert placeable_weight(left_of_mug(), PASS_POINTS, np.array([0.2, 0.5, 0.3, 0.1]), layout) == pytest.approx(1.0)
    # A single particle.
    assert placeable_weight(left_of_mug(), PASS_POINTS[0], np.array([1.0]), layout) == pytest.approx(1.0)
    assert placeable_weight(left_of_mug(), FAIL_POINTS[0], 2.0, layout) == 0.0


def test_success_zero_weight_on_passing_particles_counts_nothing() -> None:
    layout = scene()
    points = np.concatenate([PASS_POINTS, FAIL_POINTS[:1]])
    assert placeable_weight(left_of_mug(), points, np.array([0.0, 0.0, 0.0, 0.0, 1.0]), layout) == 0.0


def test_success_rejects_non_positive_total_weight() -> None:
    layout = scene()
    with pytest.raises(ValueError, match="positive"):
        placeable_weight(left_of_mug(), PASS_POINTS, np.zeros(4), layout)
    with pytest.raises(ValueError, match="positive"):
        placeable_weight(left_of_mug(), PASS_POINTS, np.array([-1.0, 0.5, 0.2, 0.1]), layout)


def test_success_of_compositional_program() -> None:
    layout = scene()
    # Left of mug 1 and near it (edge-to-edge gap < 0.1 m, i.e. centre distance < 0.19 m).
    program = Program(0, (one("left", 1), one("near", 1)))
    points = np.array([[-0.15, 0.0], [-0.3, 0.0], [0.15, 0.0]])  # both, left only, near only
    assert placeable(program, points, layout).tolist() == [True, False, False]
    assert placeable_weight(program, points, np.array([0.5, 0.25, 0.25]), layout) == pytest.approx(0.5)


@pytest.mark.parametrize("program", sample_programs())
def test_repeat_scores_are_the_scores_of_each_set(program: Program) -> None:
    """R particle sets scored at once give each set's ``scores`` to the last bit."""
    rng = np.random.default_rng(4)
    points = rng.uniform(-0.6, 0.6, size=(5, 37, 2))
    weights = rng.dirichlet(np.full(37, 0.3), size=5)
    got = repeat_scores(program, points, weights, scene())
    assert got.shape == (5, len(METRICS))
    for r in range(5):
        expected = scores(program, points[r], weights[r], scene())
        assert tuple(got[r]) == (expected.success, expected.top1, expected.placeable)
    with pytest.raises(ValueError, match="positive sum"):
        repeat_scores(program, points, np.vstack([weights[:4], np.zeros((1, 37))]), scene())
