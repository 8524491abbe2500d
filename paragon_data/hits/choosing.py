"""Choosing a batch's tasks: those in no batch yet, balanced across the categories, dealt into HITs
with the gold units spread evenly."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from paragon_data.hits.records import CATEGORIES, Candidate, HitsError, category_tag

# --- choosing tasks ---------------------------------------------------------------------------

_CANDIDATES_SQL = """
SELECT t.task_id, t.scene_id, t.category, t.comp_star, t.ambiguous, t.n_relations, t.relation_1,
       t.program_margin, t.program, ib.path, ia.path,
       bb.x0, bb.y0, bb.x1, bb.y1, ba.x0, ba.y0, ba.x1, ba.y1,
       t.before_u, t.before_v, t.after_u, t.after_v
FROM tasks t
JOIN images ib ON ib.task_id = t.task_id AND ib.phase = 'before'
JOIN images ia ON ia.task_id = t.task_id AND ia.phase = 'after'
LEFT JOIN boxes bb ON bb.image_id = ib.image_id AND bb.obj_index = t.target_index
LEFT JOIN boxes ba ON ba.image_id = ia.image_id AND ba.obj_index = t.target_index
WHERE t.task_id NOT IN (SELECT task_id FROM hit_units)
ORDER BY t.task_id
"""


def _box(values: Sequence[Any]) -> tuple[int, int, int, int] | None:
    return None if values[0] is None else (int(values[0]), int(values[1]), int(values[2]), int(values[3]))


def uncollected_tasks(con, split: str | None = None) -> list[Candidate]:
    """Every task with both images that no batch holds yet (of structured ``split`` only, when
    given), in task_id order."""
    sql, params = _CANDIDATES_SQL, []
    if split is not None:
        sql = sql.replace("WHERE t.task_id NOT IN", "WHERE t.split = ? AND t.task_id NOT IN")
        params = [split]
    rows = con.execute(sql, params).fetchall()
    return [
        Candidate(
            task_id=r[0],
            scene_id=r[1],
            category=category_tag(r[2], bool(r[3]), bool(r[4])),
            n_relations=int(r[5]),
            relation_1=r[6],
            ambiguous=bool(r[4]),
            program_margin=float(r[7]),
            program=r[8],
            before_path=r[9],
            after_path=r[10],
            before_box=_box(r[11:15]),
            after_box=_box(r[15:19]),
            before_uv=(float(r[19]), float(r[20])),
            after_uv=(float(r[21]), float(r[22])),
        )
        for r in rows
    ]


def choose_tasks(
    candidates: Sequence[Candidate], n_tasks: int, n_gold: int, rng: np.random.Generator
) -> tuple[list[Candidate], list[Candidate]]:
    """(gold, others): ``n_gold`` easy tasks and ``n_tasks - n_gold`` more, balanced over CATEGORIES.

    Gold units are the eligible tasks with the largest program margins (the clearest moves); they
    count toward their category ("single"). The rest are dealt by water-filling: each next task
    goes to the category with the fewest so far that still has tasks, so categories end up equal
    where there are enough tasks. Within a category the order is random (``rng``).

    Raises:
        HitsError: fewer than ``n_tasks`` candidates.
    """
    if n_tasks > len(candidates):
        raise HitsError(
            f"--tasks {n_tasks}: only {len(candidates)} task(s) are not in a batch yet; "
            "generate more scenes (paragon-data generate --scenes ...) or ask for fewer"
        )
    eligible = sorted((c for c in candidates if c.gold_eligible), key=lambda c: (-c.program_margin, c.task_id))
    gold = eligible[: min(n_gold, len(eligible))]
    taken = {c.task_id for c in gold}
    pools: dict[str, list[Candidate]] = {tag: [] for tag in CATEGORIES}
    for c in candidates:
        if c.task_id not in taken:
            pools.setdefault(c.category, []).append(c)
    for tag in pools:
        pools[tag] = [pools[tag][int(i)] for i in rng.permutation(len(pools[tag]))]
    counts = {tag: 0 for tag in pools}
    for c in gold:
        counts[c.category] += 1
    cursor = {tag: 0 for tag in pools}
    order = list(pools)
    others: list[Candidate] = []
    while len(gold) + len(others) < n_tasks:
        open_tags = [t for t in order if cursor[t] < len(pools[t])]
        tag = min(open_tags, key=lambda t: (counts[t], order.index(t)))
        others.append(pools[tag][cursor[tag]])
        cursor[tag] += 1
        counts[tag] += 1
    return gold, others


def deal_into_hits(
    gold: Sequence[Candidate], others: Sequence[Candidate], pairs_per_hit: int, rng: np.random.Generator
) -> list[list[tuple[Candidate, bool]]]:
    """Split the chosen tasks into HITs of ``pairs_per_hit``: gold dealt round-robin, order shuffled."""
    n_hits = (len(gold) + len(others)) // pairs_per_hit
    hits: list[list[tuple[Candidate, bool]]] = [[] for _ in range(n_hits)]
    start = int(rng.integers(n_hits)) if n_hits else 0
    for i, c in enumerate(gold):
        hits[(start + i) % n_hits].append((c, True))
    rest = [others[int(i)] for i in rng.permutation(len(others))]
    for hit in hits:
        while len(hit) < pairs_per_hit:
            hit.append((rest.pop(), False))
    return [[hit[int(i)] for i in rng.permutation(len(hit))] for hit in hits]
