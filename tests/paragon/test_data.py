"""paragon.data and paragon.cache on a small generated workspace."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from paragon.batches import FACTOR_RADIUS, OBSERVED_KEYS, between_targets, collate, factor_targets
from paragon.cache import Encoders, FeatureCache, attach_features, content_key
from paragon.configuration_paragon import ParagonConfig
from paragon.data import DataSelection, denormalise, load_examples, load_selection, normalise
from paragon.encoders import CLIPTextEncoder, tiny_random_clip
from paragon_data.programs import Program
from paragon_data.relations import RELATIONS, arity, between_margin, pair_margin
from paragon_data.workspace import Workspace
from tests.paragon.workspaces import copy_workspace, generated_source, tiny_clip_dir, tiny_model


@pytest.fixture(scope="module")
def ws(tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    base = tmp_path_factory.getbasetemp()
    return copy_workspace(generated_source(base), tmp_path_factory.mktemp("data") / "ws")


@pytest.fixture(scope="module")
def config(tmp_path_factory: pytest.TempPathFactory) -> ParagonConfig:
    return ParagonConfig.from_dict(
        {**ParagonConfig().to_dict(), **tiny_model(tiny_clip_dir(tmp_path_factory.getbasetemp()))}
    )


def test_selection_reads_the_structured_split_and_every_object(ws: Workspace) -> None:
    with ws.connect(read_only=True) as con:
        expected = dict(con.execute("SELECT split, count(*) FROM tasks GROUP BY split").fetchall())
        n_objects = dict(con.execute("SELECT scene_id, count(*) FROM objects GROUP BY scene_id").fetchall())
    train, val, test = (load_examples(ws, split=name) for name in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (expected["train"], expected["val"], expected["test"])
    assert len(load_examples(ws, split=None)) == len(train) + len(val) + len(test)
    assert len(load_examples(ws, split="test", limit=3)) == 3
    for ex in train + val + test:
        assert ex.source == "template" and ex.split in ("train", "val", "test")
        assert len(ex.obj_pos) == n_objects[ex.task.scene_id] == len(ex.obj_box)
        assert ex.subject_index == ex.task.target_index
        assert np.all(np.abs(ex.obj_pos) <= 1.0) and np.all((ex.obj_box >= 0) & (ex.obj_box <= 1))
    assert [ex.task_id for ex in train] == sorted(ex.task_id for ex in train)


def test_human_source_reads_ingests_view(tmp_path: Path, ws: Workspace) -> None:
    assert load_examples(ws, split="train", source="human") == []  # nothing ingested yet
    other = copy_workspace(ws.root, tmp_path / "ws")
    with other.connect() as con:
        con.execute("DROP VIEW IF EXISTS human_instructions")
    with pytest.raises(ValueError, match="human_instructions"):
        load_examples(other, split="train", source="human")
    with other.connect() as con:  # a stand-in for ingest's view, with the columns it has
        con.execute(
            "CREATE VIEW human_instructions AS SELECT task_id || '-a' AS instruction_id, task_id, "
            "'put it to the left of the bowl' AS text, CASE WHEN split = 'train' THEN 'train' ELSE 'val' END AS split, "
            "'human' AS source FROM tasks"
        )
    human = load_examples(other, split="val", source="human")
    assert human and all(ex.text == "put it to the left of the bowl" and ex.source == "human" for ex in human)
    assert all(ex.instruction_id.endswith("-a") for ex in human)
    assert len(human) + len(load_examples(other, split="train", source="human")) == len(load_examples(other, None))


def test_pretraining_can_leave_out_the_scenes_of_hit_batches(tmp_path: Path, ws: Workspace) -> None:
    other = copy_workspace(ws.root, tmp_path / "ws")
    every = load_selection(other, DataSelection(split="train"))
    collected = every[0].task
    with other.connect() as con:  # one task of the first scene goes into a HIT batch
        con.execute(
            "INSERT INTO hit_units VALUES ('b1-h00001', 'b1', 1, ?, false, 'a.jpg', 'b.jpg')", [collected.task_id]
        )
    kept = load_selection(other, DataSelection(split="train", exclude_hit_scenes=True))
    assert kept and all(ex.task.scene_id != collected.scene_id for ex in kept)
    assert len(kept) == len(every) - sum(ex.task.scene_id == collected.scene_id for ex in every)
    assert len(load_selection(other, DataSelection(split="train"))) == len(every)  # off by default


def test_normalise_and_denormalise_are_inverse() -> None:
    bounds = (-0.4, 0.4, -0.27, 0.3)
    corners = np.array([[-0.4, -0.27], [0.4, 0.3], [0.0, 0.015]])
    assert np.allclose(normalise(corners, bounds), [[-1, -1], [1, 1], [0, 0]])
    points = np.random.default_rng(0).uniform(-1, 1, (5, 7, 2))
    batch_bounds = np.array(
        [[-0.4, 0.4, -0.27, 0.3], [-0.5, 0.3, -0.2, 0.4], [0, 1, 0, 2], [-1, 1, -1, 1], [2, 3, 4, 5]]
    )
    metres = denormalise(points, batch_bounds[:, None])
    assert np.allclose(normalise(metres, batch_bounds[:, None]), points)
    tensor = torch.as_tensor(points)
    back = normalise(
        denormalise(tensor, torch.as_tensor(batch_bounds)[:, None]), torch.as_tensor(batch_bounds)[:, None]
    )
    assert isinstance(back, torch.Tensor) and torch.allclose(back, tensor)


def test_the_observed_places_lie_near_the_simulators(ws: Workspace) -> None:
    """What the model reads of each object (``obj_pos``, ``obj_radius``: estimated from its box
    and the camera) against the simulator's settled position and the catalog's radius. Stated
    error on these 160x120 images: centres within 25 mm at the median and 70 mm for every
    object, radii within 6 mm at the median (measured 16 / 53 / 3.4 mm; on 320x240 images
    15 mm median, 38 mm p95, docs/model.md)."""
    examples = load_examples(ws, split=None)
    centre, radius = [], []
    for ex in examples:
        assert ex.obj_radius.shape == (len(ex.obj_pos),)
        estimate = denormalise(ex.obj_pos.astype(float), ex.bounds)
        centre.extend(np.linalg.norm(estimate - ex.task.centres, axis=-1))
        radius.extend(np.abs(ex.obj_radius - ex.task.radii))
    assert np.median(centre) < 0.025 and max(centre) < 0.070
    assert np.median(radius) < 0.006
    assert not np.allclose(centre, 0.0)  # they are estimates, not the simulator's values


def test_collate_pads_and_masks(ws: Workspace, config: ParagonConfig) -> None:
    examples = load_examples(ws, split="train")[:5]
    attach_features(examples, ws, Encoders(config), "template-train")
    batch = collate(examples)
    b, lengths, counts = len(examples), [len(ex.parse) for ex in examples], [len(ex.obj_pos) for ex in examples]
    L, n_obj = max(lengths), max(counts)
    assert batch["word_emb"].shape == (b, L, 32) and batch["pos_ids"].shape == (b, L)
    assert batch["obj_crops"].shape == (b, n_obj, 3, 16, 16) and batch["obj_pos"].shape == (b, n_obj, 2)
    assert batch["obj_box"].shape == (b, n_obj, 4) and batch["target_pos"].shape == (b, 2)
    assert batch["subject_index"].tolist() == [ex.subject_index for ex in examples]
    for i, ex in enumerate(examples):  # each reference row marks exactly its candidate objects
        clauses = Program.from_json(ex.program).clauses
        slots = [set(c) for clause in clauses for c in clause.candidates]
        rows = [set(torch.nonzero(r).flatten().tolist()) for r in batch["ref_candidates"][i]]
        assert rows[: len(slots)] == slots and not any(rows[len(slots) :])
        names = [RELATIONS[k] for k in batch["ref_relation"][i, : len(slots)].tolist()]
        assert names == [clause.relation for clause in clauses for _ in clause.candidates]
        # the generator's sentences name every reference and its relation (paragon.phrases)
        assert batch["ref_words"][i, : len(slots)].any(-1).all() and batch["rel_words"][i, : len(slots)].any(-1).all()
        assert not batch["ref_words"][i, len(slots) :].any() and not batch["ref_words"][i, :, len(ex.parse) :].any()
    assert batch["token_mask"].sum(1).tolist() == lengths and batch["obj_mask"].sum(1).tolist() == counts
    factor = factor_targets(examples, batch["ref_candidates"].shape[1]) | between_targets(examples)
    assert all(torch.equal(batch[k], factor[k]) for k in factor)  # the factors' targets ride along
    inference = collate(examples, supervision=False)  # what evaluation builds: what a robot observes
    targets = {"target_pos", "subject_index", "ref_candidates", "ref_relation", "ref_words", "rel_words"}
    assert set(batch) - set(inference) == targets | set(factor) and set(inference) <= OBSERVED_KEYS
    assert all(torch.equal(batch[k], inference[k]) for k in inference)
    for i, (n, o) in enumerate(zip(lengths, counts)):
        assert torch.all(batch["word_emb"][i, n:] == 0) and torch.all(batch["pos_ids"][i, n:] == 0)
        assert torch.all(batch["obj_crops"][i, o:] == 0) and torch.all(batch["obj_pos"][i, o:] == 0)
    crops = batch["obj_crops"][batch["obj_mask"]]
    assert 0.0 <= crops.min() and crops.max() <= 1.0 and crops.max() > 0.1
    # Edges join real tokens of the same example only; each token has its head edge(s).
    src, dst = batch["edge_index"]
    assert torch.equal(src // L, dst // L)
    assert batch["token_mask"].reshape(-1)[src].all() and batch["token_mask"].reshape(-1)[dst].all()
    roots = sum(len(ex.parse.roots) for ex in examples)
    assert batch["edge_index"].shape[1] == batch["edge_type"].shape[0] == 2 * (sum(lengths) - roots) + roots
    # Frozen crop features instead of pixels.
    for ex in examples:
        ex.obj_feat, ex.crops = np.ones((len(ex.obj_pos), 7), np.float32), None
    featured = collate(examples)
    assert "obj_crops" not in featured and featured["obj_feat"].shape == (b, n_obj, 7)
    assert featured["obj_feat"][~featured["obj_mask"]].abs().sum() == 0


def test_factor_targets_are_the_relation_modules_verdicts_around_a_candidate(ws: Workspace) -> None:
    """Each one-object reference gets points around one of its candidates, labelled by the
    relation module; "between" gets none; building the batch again gives the same points."""
    examples = load_examples(ws, split=None)  # every split
    B, R = len(examples), max(sum(len(c.candidates) for c in Program.from_json(ex.program).clauses) for ex in examples)
    t = factor_targets(examples, R)
    assert t["factor_offsets"].shape == (B, R, 32, 2) and t["factor_labels"].shape == (B, R, 32)
    checked = 0
    for i, ex in enumerate(examples):
        program, layout = Program.from_json(ex.program), ex.layout
        refs = [(clause.relation, c) for clause in program.clauses for c in clause.candidates]
        assert t["factor_mask"][i].tolist() == [arity(rel) == 1 for rel, _ in refs] + [False] * (R - len(refs))
        for r, (relation, candidates) in enumerate(refs):
            if arity(relation) != 1:
                assert not t["factor_labels"][i, r].any()
                continue
            offsets = t["factor_offsets"][i, r].double().numpy()
            for c in candidates:  # the points lie around one candidate and carry its verdicts
                points = denormalise(offsets + normalise(layout.centres[c], ex.bounds), ex.bounds)
                if np.linalg.norm(points - layout.centres[c], axis=-1).max() <= FACTOR_RADIUS + 1e-4:
                    margin = pair_margin(
                        relation, points, layout.centres[c], layout.radii[c], layout.radii[program.target], layout.frame
                    )
                    assert (margin > 0).tolist() == t["factor_labels"][i, r].bool().tolist()
                    checked += 1
                    break
            else:
                raise AssertionError(f"example {i} reference {r}: points around no candidate")
    assert checked >= B and 0.05 < t["factor_labels"][t["factor_mask"]].mean() < 0.95  # both verdicts occur
    again = factor_targets(examples, R)
    assert all(torch.equal(t[k], again[k]) for k in t)


def test_between_targets_are_the_relation_modules_verdicts_around_the_two_ends(ws: Workspace) -> None:
    """Each program with a "between" clause gets points around two different candidates of its
    ends, labelled by ``between_margin``; the others get none; building them again is the same."""
    examples = load_examples(ws, split=None)  # every split
    t = between_targets(examples)
    assert t["between_points"].shape == (len(examples), 32, 2) and t["between_ends"].shape == (len(examples), 2, 2)
    for i, ex in enumerate(examples):
        clause = next((c for c in Program.from_json(ex.program).clauses if c.relation == "between"), None)
        assert bool(t["between_mask"][i]) == (clause is not None)
        if clause is None:
            assert not t["between_labels"][i].any()
            continue
        a, b = (denormalise(t["between_ends"][i, e].double().numpy(), ex.bounds) for e in (0, 1))
        index = [int(np.argmin(np.linalg.norm(ex.layout.centres - end, axis=-1))) for end in (a, b)]
        assert index[0] in clause.candidates[0] and index[1] in clause.candidates[1] and index[0] != index[1]
        points = denormalise(t["between_points"][i].double().numpy(), ex.bounds)
        assert (between_margin(points, a, b) > 0).tolist() == t["between_labels"][i].bool().tolist()
    held = t["between_labels"][t["between_mask"]]
    assert t["between_mask"].any() and 0.0 < held.mean() < 0.6  # both verdicts occur
    again = between_targets(examples)
    assert all(torch.equal(t[k], again[k]) for k in t)


def test_only_the_generators_sentences_get_phrase_targets(ws: Workspace, config: ParagonConfig) -> None:
    """The phrase term reads the grammar's wording: a person's sentence gets no phrase words,
    even word for word the template's, whatever recipe turns the term on."""
    template = load_examples(ws, split="train")[:3]
    attach_features(template, ws, Encoders(config), "template-train")
    human = [dataclasses.replace(ex, source="human") for ex in template]
    batch = collate(template + human)
    assert batch["ref_words"][:3].any(-1).any(-1).all() and batch["rel_words"][:3].any(-1).any(-1).all()
    assert not batch["ref_words"][3:].any() and not batch["rel_words"][3:].any()
    assert torch.equal(batch["ref_candidates"][:3], batch["ref_candidates"][3:]), "the program terms stay"


def test_feature_cache_hits_then_invalidates_on_a_new_encoder_id(tmp_path: Path) -> None:
    cache = FeatureCache(tmp_path / "cache")
    calls: list[list[int]] = []

    def compute(missing: list[int]) -> list[np.ndarray]:
        calls.append(missing)
        return [np.full((i + 1, 3), i, np.float32) for i in missing]

    keys = [content_key(f"text {i}") for i in range(4)]
    first = cache.fetch("text-x", "x:v1", "train", keys, compute)
    again = FeatureCache(tmp_path / "cache").fetch("text-x", "x:v1", "train", keys, compute)
    assert calls == [[0, 1, 2, 3]] and all(np.array_equal(a, b) for a, b in zip(first, again))
    assert [len(v) for v in again] == [1, 2, 3, 4]
    fresh = FeatureCache(tmp_path / "cache")
    fresh.fetch("text-x", "x:v2", "train", keys[:2], compute)
    assert calls[-1] == [0, 1] and fresh.stats.invalidated == 1 and fresh.encoder_id("text-x") == "x:v2"
    fresh.fetch("text-x", "x:v2", "train", keys, compute)
    assert calls[-1] == [2, 3]


def test_features_are_cached_in_the_workspace_and_invalidated_by_the_encoder(
    tmp_path: Path, ws: Workspace, config: ParagonConfig
) -> None:
    selection = DataSelection(split="test")
    first = load_selection(ws, selection)
    n = len(first)
    stats = attach_features(first, ws, Encoders(config), "template-test").stats
    assert stats.hits == 0 and stats.misses == 3 * n  # parses, text vectors, crops
    second = load_selection(ws, selection)
    stats = attach_features(second, ws, Encoders(config), "template-test").stats
    assert stats.hits == 3 * n and stats.misses == 0
    for a, b in zip(first, second):
        assert a.parse == b.parse and np.array_equal(a.word_emb, b.word_emb) and np.array_equal(a.crops, b.crops)
    # Another text encoder (different weights, so another id): its vectors are recomputed.
    model, tokenizer = tiny_random_clip(seed=1, dim=32)
    other = CLIPTextEncoder(model, tokenizer, name=str(config.clip_name_or_path))
    third = load_selection(ws, selection)
    stats = attach_features(third, ws, Encoders(config, text=other), "template-test").stats
    assert stats.invalidated == 1 and stats.misses == n and stats.hits == 2 * n
    assert not np.array_equal(third[0].word_emb, first[0].word_emb)
    assert FeatureCache(ws.root / "cache").encoder_id("text-clip-text") == other.encoder_id
