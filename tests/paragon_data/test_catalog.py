"""Tests for paragon_data.catalog: pure data, no simulator needed."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import pytest

from paragon_data import catalog
from paragon_data.catalog import (
    CATALOG,
    KINDS,
    PALETTE,
    SIZES,
    Colour,
    ObjectSpec,
    colour,
    held_out_colours,
    kind_info,
    kind_synonyms,
    seen_colours,
    spec,
    specs_for,
)


def test_at_least_48_distinct_kind_colour_size():
    triples = {(s.kind, s.colour, s.size) for s in CATALOG}
    assert len(triples) >= 48
    assert len(triples) == len(CATALOG), "each (kind, colour, size) appears once"


def test_catalog_ids_unique_and_stable_format():
    ids = [s.catalog_id for s in CATALOG]
    assert len(set(ids)) == len(ids)
    for s in CATALOG:
        assert s.catalog_id == f"{s.kind.replace(' ', '-')}-{s.colour}-{s.size}"
        assert " " not in s.catalog_id


def test_names_unique_and_mention_colour_and_kind():
    names = [s.name for s in CATALOG]
    assert len(set(names)) == len(names)
    for s in CATALOG:
        assert s.colour in s.name and s.name.endswith(s.kind)


def test_size_word_only_for_multi_size_kinds():
    for s in CATALOG:
        multi = len(KINDS[s.kind].sizes) > 1
        assert s.name.startswith(s.size + " ") == multi, s.name
    assert spec("mug-silver-medium").name == "silver mug"
    assert spec("block-red-small").name == "small red block"


def test_sizes_and_scales_come_from_kinds():
    for s in CATALOG:
        info = KINDS[s.kind]
        assert s.size in SIZES
        assert s.shape == info.shape
        assert s.scale == pytest.approx(info.scale_of(s.size))
    assert {k: len(v.sizes) for k, v in KINDS.items()}["block"] == 2


def test_every_kind_in_every_colour():
    kinds_per_colour = {c.name: {s.kind for s in CATALOG if s.colour == c.name} for c in PALETTE}
    for name, kinds in kinds_per_colour.items():
        assert kinds == set(KINDS), name


def test_held_out_colours_exist_and_are_excluded_from_seen_split():
    held = held_out_colours()
    seen = seen_colours()
    assert len(held) >= 2 and len(seen) >= 8
    assert not held & seen
    assert held | seen == {c.name for c in PALETTE}
    train = specs_for(seen)
    assert train and all(s.colour not in held for s in train)
    test = specs_for(held)
    assert test and all(s.colour in held for s in test)
    assert len(train) + len(test) == len(CATALOG)


def test_specs_for_none_and_unknown_colour():
    assert specs_for(None) == CATALOG
    assert specs_for({"red"}) == tuple(s for s in CATALOG if s.colour == "red")
    with pytest.raises(KeyError, match="mauve"):
        specs_for({"red", "mauve"})


def test_spec_lookup_and_clear_key_error():
    for s in CATALOG[:5] + CATALOG[-5:]:
        assert spec(s.catalog_id) is s
    with pytest.raises(KeyError, match="no catalog entry 'mug-plaid-medium'"):
        spec("mug-plaid-medium")


def test_dims_and_footprint_positive_and_covering():
    for s in CATALOG:
        assert all(d > 0 for d in s.dims), s
        assert s.footprint_radius > 0
        # Covers the footprint: at least half the longest side, at most its half-diagonal
        # plus a little (irregular shapes may lie inside their box).
        assert s.footprint_radius >= max(s.dims[0], s.dims[1]) / 2 - 1e-6, s.catalog_id
        assert s.footprint_radius <= math.hypot(s.dims[0], s.dims[1]) / 2 + 1e-3, s.catalog_id


def test_round_and_box_footprints_are_exact():
    for cid in ("plate-red-medium", "can-blue-medium", "ball-green-large"):
        s = spec(cid)
        assert s.footprint_radius == pytest.approx(s.dims[0] / 2, abs=1e-3)
    for cid in ("block-red-large", "box-blue-small", "jenga-block-white-medium"):
        s = spec(cid)
        assert s.footprint_radius == pytest.approx(math.hypot(*s.dims[:2]) / 2, abs=2e-4)


def test_real_world_sizes_fit_a_tabletop_workspace():
    for s in CATALOG:
        across = max(s.dims[0], s.dims[1])
        assert 0.04 <= across <= 0.20, s.catalog_id
        assert 0.015 <= s.dims[2] <= 0.20, s.catalog_id
        assert 0.005 <= s.mass <= 1.5, s.catalog_id
    # Ten of the largest objects fit (by footprint area) in a 0.8 x 0.55 m workspace.
    biggest = sorted((math.pi * s.footprint_radius**2 for s in CATALOG), reverse=True)[:10]
    assert sum(biggest) < 0.8 * 0.55


def test_shape_specific_proportions():
    plate, cup, bowl = spec("plate-red-medium"), spec("cup-red-medium"), spec("bowl-red-small")
    assert plate.dims[2] < 0.2 * plate.dims[0], "plates are flat and wide"
    assert cup.dims[2] > cup.dims[0], "cups are taller than wide"
    assert bowl.dims[2] < bowl.dims[0]
    small, large = spec("block-red-small"), spec("block-red-large")
    assert large.dims[0] > small.dims[0] and large.mass > small.mass


def test_palette_colours_distinct_and_valid():
    names = [c.name for c in PALETTE]
    assert len(names) == len(set(names)) >= 12
    rgbas = {c.rgba for c in PALETTE}
    assert len(rgbas) == len(PALETTE)
    for c in PALETTE:
        assert isinstance(c, Colour)
        assert len(c.rgba) == 4 and all(0.0 <= v <= 1.0 for v in c.rgba) and c.rgba[3] == 1.0
        assert c.name not in c.synonyms
    assert "metal" in colour("silver").synonyms and "gray" in colour("silver").synonyms
    with pytest.raises(KeyError, match="mauve"):
        colour("mauve")
    # no synonym is itself another palette colour's name
    all_names = set(names)
    for c in PALETTE:
        assert not set(c.synonyms) & all_names, c.name


def test_kind_synonyms_and_plural():
    assert "cube" in kind_synonyms("block")
    assert "dish" in kind_synonyms("bowl")
    assert kind_synonyms("mug") == ("coffee mug",)
    for name, info in KINDS.items():
        assert name not in info.synonyms
        assert info.plural.startswith(name[:3]) and info.plural != name
    assert kind_info("box").plural == "boxes"
    # A synonym names one kind only, and is never another kind's own name.
    owners: dict[str, str] = {}
    for name, info in KINDS.items():
        for word in info.synonyms:
            assert word not in KINDS, word
            assert owners.setdefault(word, name) == name, f"{word!r} is shared"
    with pytest.raises(KeyError, match="spaceship"):
        kind_synonyms("spaceship")


def test_required_kinds_present():
    required = {
        "mug",
        "duck",
        "teddy bear",
        "block",
        "lego brick",
        "jenga block",
        "ball",
        "plate",
        "bowl",
        "cup",
        "box",
        "can",
        "cone",
    }
    assert required <= set(KINDS)
    urdf = {k for k, v in KINDS.items() if v.shape.startswith("urdf:")}
    proc = {k for k, v in KINDS.items() if v.shape.startswith("proc:")}
    assert urdf | proc == set(KINDS)
    assert all("concave_box" not in v.shape for v in KINDS.values())


def test_specs_are_frozen():
    s = CATALOG[0]
    assert isinstance(s, ObjectSpec)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.colour = "pink"  # type: ignore[misc]


def test_catalog_module_does_not_import_pybullet():
    tree = ast.parse(Path(catalog.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert "pybullet" not in imported and "pybullet_data" not in imported
