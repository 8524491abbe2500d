"""Fabricated examples and batches shaped as docs/model-interface.md says (no data.py needed)."""

from __future__ import annotations

import numpy as np
import torch

from paragon.configuration_paragon import ParagonConfig
from paragon.parsing import DEP_LABELS, POS_TAGS, Parse, batch_parses
from paragon.recipe import load_recipe

# The paper's model (finetune/paper.toml) without its sizes: the unit tests start from it and
# switch on the parts they test (the shipped model is ParagonConfig's defaults).
SIZES = ("num_particles", "eval_particles", "gnn_iters", "particle_dim")
PAPER_SWITCHES = {k: v for k, v in load_recipe("paper").model.items() if k not in SIZES}

# Small dimensions so the whole suite runs in seconds on two cores.
SMALL_DIMS = dict(
    word_dim=24,
    visual_dim=16,
    crop_size=16,
    crop_cnn_channels=(8, 16),
    struct_dim=16,
    mpnn_layers=2,
    num_slots=3,
    slot_iters=2,
    attn_heads=4,
    recovery_hidden=16,
    ground_dim=16,
    num_particles=8,
    gnn_iters=3,
    particle_dim=16,
)
SMALL = ParagonConfig(**PAPER_SWITCHES, eval_particles=0, **SMALL_DIMS)


def small_config(**changes: object) -> ParagonConfig:
    return SMALL.replace(**changes)


def random_parse(rng: np.random.Generator, n_tokens: int) -> Parse:
    """A random tree: token 0 is the root, every other token hangs from an earlier one (no
    tokens at all for ``n_tokens = 0``, an empty text)."""
    heads = [int(rng.integers(0, i)) if i else 0 for i in range(n_tokens)]
    tokens = tuple(f"w{i}" for i in range(n_tokens))
    offsets = tuple(int(x) for x in np.cumsum([0] + [len(t) + 1 for t in tokens[:-1]]))[:n_tokens]
    return Parse(
        text=" ".join(tokens),
        tokens=tokens,
        offsets=offsets,
        pos_ids=tuple(int(x) for x in rng.integers(1, len(POS_TAGS), n_tokens)),
        heads=tuple(heads),
        dep_ids=tuple(int(x) for x in rng.integers(0, len(DEP_LABELS), n_tokens)),
    )


def make_example(config: ParagonConfig, seed: int, n_tokens: int = 7, n_objects: int = 4) -> dict:
    """One example's unpadded tensors."""
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    S = config.crop_size
    centres = torch.rand(n_objects, 2, generator=g) * 0.8 + 0.1
    return {
        "parse": random_parse(rng, n_tokens),
        "word_emb": torch.randn(n_tokens, config.word_dim, generator=g),
        "obj_feat": torch.randn(n_objects, config.visual_dim, generator=g),
        "obj_crops": torch.rand(n_objects, 3, S, S, generator=g),
        "obj_pos": torch.rand(n_objects, 2, generator=g) * 2 - 1,
        "obj_box": torch.cat([centres - 0.05, centres + 0.05], dim=-1),
        "obj_radius": torch.rand(n_objects, generator=g) * 0.03 + 0.02,  # metres
        "target_pos": torch.rand(2, generator=g) * 2 - 1,
        "subject_index": int(rng.integers(0, n_objects)),
    }


def collate(examples: list[dict]) -> dict[str, torch.Tensor]:
    """Pad examples into a batch: zeros at padding, masks marking real entries."""
    B = len(examples)
    L = max(len(e["parse"]) for e in examples)
    n_obj = max(e["obj_pos"].shape[0] for e in examples)
    batch = batch_parses([e["parse"] for e in examples], max_len=L)
    Dw, Dv = examples[0]["word_emb"].shape[1], examples[0]["obj_feat"].shape[1]
    S = examples[0]["obj_crops"].shape[-1]
    word_emb = torch.zeros(B, L, Dw)
    obj_feat, obj_crops = torch.zeros(B, n_obj, Dv), torch.zeros(B, n_obj, 3, S, S)
    obj_pos, obj_box, obj_radius = torch.zeros(B, n_obj, 2), torch.zeros(B, n_obj, 4), torch.zeros(B, n_obj)
    obj_mask = torch.zeros(B, n_obj, dtype=torch.bool)
    for b, e in enumerate(examples):
        n, m = e["word_emb"].shape[0], e["obj_pos"].shape[0]
        word_emb[b, :n] = e["word_emb"]
        obj_feat[b, :m], obj_crops[b, :m] = e["obj_feat"], e["obj_crops"]
        obj_pos[b, :m], obj_box[b, :m], obj_radius[b, :m] = e["obj_pos"], e["obj_box"], e["obj_radius"]
        obj_mask[b, :m] = True
    batch.update(
        word_emb=word_emb,
        obj_feat=obj_feat,
        obj_crops=obj_crops,
        obj_mask=obj_mask,
        obj_pos=obj_pos,
        obj_box=obj_box,
        obj_radius=obj_radius,
        bounds=torch.tensor([[-0.35, 0.35, -0.25, 0.25]]).expand(B, 4),  # table metres
        target_pos=torch.stack([e["target_pos"] for e in examples]),
        subject_index=torch.tensor([e["subject_index"] for e in examples]),
        ref_candidates=torch.nn.functional.one_hot(
            torch.tensor([[(e["subject_index"] + 1) % e["obj_pos"].shape[0]] for e in examples]), n_obj
        ).bool(),  # (B, 1, O): one reference each, an object other than the subject
        ref_relation=torch.tensor([[b % 10] for b in range(B)]),  # (B, 1) a relation index each
        ref_words=torch.arange(L).expand(B, 1, L) == 1,  # (B, 1, L): token 1 names the reference
        rel_words=torch.arange(L).expand(B, 1, L) == 2,  # (B, 1, L): token 2 its relation
        factor_offsets=torch.linspace(-0.5, 0.5, 2 * 6).reshape(1, 1, 6, 2).expand(B, 1, 6, 2),  # (B, 1, P, 2)
        factor_labels=(torch.arange(6) % 2).float().expand(B, 1, 6),  # (B, 1, P): every other point holds
        factor_mask=torch.ones(B, 1, dtype=torch.bool),
        between_points=torch.linspace(-0.6, 0.6, 2 * 6).reshape(1, 6, 2).expand(B, 6, 2),  # (B, P, 2)
        between_ends=torch.tensor([[-0.5, -0.5], [0.5, 0.5]]).expand(B, 2, 2),  # (B, 2, 2)
        between_labels=(torch.arange(6) % 2).float().expand(B, 6),  # (B, P)
        between_mask=torch.arange(B) > 0,  # (B,): the first example has no "between"
    )
    return batch


def make_batch(config: ParagonConfig, batch_size: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch of examples of different lengths and object counts (so padding is exercised)."""
    return collate([make_example(config, seed + b, n_tokens=5 + 2 * b, n_objects=3 + b) for b in range(batch_size)])
