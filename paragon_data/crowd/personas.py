"""The simulated workers: their MTurk-like ids, their personas (style, typo rate, speed,
productivity) and the bad kinds dealt among them."""

from __future__ import annotations

import base64
import hashlib
from dataclasses import astuple, dataclass
from typing import Sequence

import numpy as np

from paragon_data.config import CrowdConfig
from paragon_data.crowd.phrases import STYLE_SHARES, STYLES

WORKER_PREFIX = "SIM"
BAD_KINDS: tuple[str, ...] = ("empty", "spam", "copy_example", "off_topic", "too_fast")


# --- identities --------------------------------------------------------------------------------


def mturk_like_id(*parts: object, length: int = 30) -> str:
    """A stable id of MTurk's shape (upper-case letters and digits) from ``parts``."""
    digest = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).digest()
    text = base64.b32encode(digest).decode().rstrip("=")
    return text[:length]


def worker_id_for(config: CrowdConfig, index: int) -> str:
    """WorkerId of simulated worker ``index``: "SIM" + 11 characters. It hashes the whole crowd
    config, which defines the persona (a pool of another size deals the bad kinds anew): batches
    simulated with the same crowd share its workers, and another crowd never reuses their ids
    (QC's worker statistics would otherwise join two different people)."""
    return WORKER_PREFIX + mturk_like_id("worker", *astuple(config), index, length=11)


def batch_number(batch_id: str) -> int:
    return int(hashlib.sha256(batch_id.encode()).hexdigest()[:8], 16)


# --- personas ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Persona:
    """One simulated worker: who they are and how they write."""

    worker_id: str
    index: int
    kind: str  # "good" or one of BAD_KINDS
    style: str  # one of STYLES
    typo_rate: float  # per-word probability of a typo
    drop_rate: float  # per-word probability of dropping an article or small word
    synonym_rate: float  # probability of a synonym for an object or colour word
    over_specify: float  # probability of naming a colour that is not needed
    position_rate: float  # probability of referring to an object by position when that works
    vague_rate: float  # probability of a vague answer
    clause_drop: float  # probability of leaving out a further clause of a composition
    lowercase: bool
    period: bool
    paste_rate: float
    seconds_per_pair: float  # mean time on one pair
    productivity: float  # relative share of HITs this worker takes
    arrival_minutes: float  # first arrival after the batch goes up
    approvals: tuple[tuple[int, int], tuple[int, int], tuple[int, int]]  # (approved, total): lifetime, 30 d, 7 d


def approval_history(rng: np.random.Generator, good: bool) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    """Approval counts with this requester: lifetime, last 30 days, last 7 days (many are new: 0/0)."""
    if rng.random() < 0.3:
        return (0, 0), (0, 0), (0, 0)
    total = int(rng.integers(1, 60))
    rate = rng.uniform(0.97, 1.0) if good else rng.uniform(0.6, 0.98)
    approved = min(total, int(round(total * rate)))
    t30 = int(rng.integers(0, total + 1))
    a30 = min(t30, int(round(t30 * rate)))
    t7 = int(rng.integers(0, t30 + 1))
    a7 = min(t7, int(round(t7 * rate)))
    return (approved, total), (a30, t30), (a7, t7)


def deal_bad_kinds(config: CrowdConfig, bad_kinds: Sequence[str], stream: int) -> dict[int, str]:
    """Which workers of the pool are bad, and of which kind: a share ``bad_fraction`` of the pool
    (rounded half up), drawn from the generator (seed, ``stream``), the kinds dealt in turn in a
    drawn order so that each appears once there are as many bad workers as kinds."""
    n_bad = int(config.bad_fraction * config.workers + 0.5)  # half up
    pool_rng = np.random.default_rng([config.seed, stream])
    bad_indices = [int(i) for i in pool_rng.permutation(config.workers)[:n_bad]]
    kinds_order = [bad_kinds[int(i)] for i in pool_rng.permutation(len(bad_kinds))]
    return {index: kinds_order[j % len(bad_kinds)] for j, index in enumerate(sorted(bad_indices))}


def make_personas(config: CrowdConfig) -> list[Persona]:
    """The worker pool of ``config``: the same crowd settings give the same workers in every batch."""
    kinds = deal_bad_kinds(config, BAD_KINDS, stream=0)
    personas = []
    for index in range(config.workers):
        rng = np.random.default_rng([config.seed, 1, index])
        kind = kinds.get(index, "good")
        good = kind == "good"
        typo = float(np.clip(rng.gamma(2.0, config.typo_rate / 2.0), 0.0, 0.2)) if config.typo_rate > 0 else 0.0
        speed = float(config.mean_seconds_per_pair * rng.lognormal(0.0, 0.3))
        personas.append(
            Persona(
                worker_id=worker_id_for(config, index),
                index=index,
                kind=kind,
                style=STYLES[int(rng.choice(len(STYLES), p=STYLE_SHARES))],
                typo_rate=typo,
                drop_rate=float(rng.choice([0.0, 0.0, 0.03, 0.08, 0.2])),
                synonym_rate=float(rng.uniform(0.05, 0.4)),
                over_specify=float(rng.uniform(0.0, 0.6)),
                position_rate=float(rng.uniform(0.05, 0.3)),
                vague_rate=float(np.clip(rng.gamma(2.0, config.vague_rate / 2.0), 0.0, 0.5))
                if config.vague_rate > 0
                else 0.0,
                clause_drop=float(rng.uniform(0.0, 0.25)),
                lowercase=bool(rng.random() < 0.1),
                period=bool(rng.random() < 0.7),
                paste_rate=0.01 if good else {"copy_example": 0.85, "spam": 0.3}.get(kind, 0.05),
                seconds_per_pair=speed,
                productivity=float(rng.lognormal(0.0, 0.8)),
                arrival_minutes=float(rng.exponential(45.0)),
                approvals=approval_history(rng, good),
            )
        )
    return personas
