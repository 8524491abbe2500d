"""``make-hits --kind verify``: batches in which people follow other people's instructions.

A verify HIT shows, per unit, a task's plain **before** image and one instruction; the worker
clicks where the instruction says the object goes, or answers "I cannot follow this" / "several
places fit" (the answer fields are fixed by the verification contract: ``click_x_k``,
``click_y_k`` in the image's own pixels, ``verdict_k``, ``reason_k``, ``seconds_k``).
``build_verify_batch`` does it all:

1. takes the *collected instructions*: answers whose latest QC decision is approve or review,
   with text, of write batches (``--from-batch``: of those batches only), skipping those already
   dealt to ``verifiers`` people by earlier verify batches (counted from their assignments);
2. adds *gold units*: the templated instruction of other tasks (``instructions``, source
   ``template``), whose true placement is known, easy ones first (the write batches' gold rule,
   ``hits.GOLD_RELATIONS``); about ``gold_fraction`` of all units, and as many more as fill the
   last HIT;
3. deals the units into HITs of ``units_per_hit`` so that no HIT holds two units of one task (a
   task's instructions go to consecutive HITs), then shuffles each HIT;
4. writes the folder (plain copies of the before images, ``layout.html``, ``input.csv``,
   ``question-<hit>.xml``, ``preview.html``, ``batch.json`` with the cost) into a staging folder
   and, in one transaction, records ``hit_batches`` (kind ``verify``), ``hits`` and
   ``verify_units`` and moves the folder into place (``hits.publish``): all or nothing.

Authors never verify their own instructions: each HIT lists ``author_hashes``
(sha256 of ``batch_id:worker_id``) which the MTurk pages compare with the worker's own id, and
``serve`` never leases a HIT to one of its authors.

Worker text goes into pages and files that others open: Jinja2 escapes it in every page, and in
``input.csv`` (whose values MTurk pastes into ``layout.html`` unescaped) it is written with every
character that HTML, MTurk's ``${...}`` substitution or a spreadsheet could read as code as a
numeric character reference (``layout_text``), which the browser shows as the text itself.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from decimal import ROUND_HALF_UP, Decimal
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jinja2
import numpy as np

from paragon_data import __version__
from paragon_data.config import HitsConfig, VerifyConfig, as_dict
from paragon_data.csv_safety import FORMULA_STARTS, safe_row
from paragon_data.hits import (
    CATEGORIES,
    GOLD_RELATIONS,
    IMAGES_DIR,
    INPUT_NAME,
    LAYOUT_NAME,
    MANIFEST_FORMAT,
    PREVIEW_NAME,
    HitsError,
    category_tag,
    hit_by_id,
    image_url,
    input_csv_text,
    new_batch_folder,
    pay_estimate,
    publish,
    safe_name,
    staged,
    template_environment,
    utc_now,
    workspace_reference,
    write_manifest,
)
from paragon_data.mturk_format import EXTERNAL_SUBMIT_URL, html_question_xml
from paragon_data.storage import image_store
from paragon_data.workspace import Workspace

KIND = "verify"
VERDICTS: tuple[str, ...] = ("placed", "cannot_follow", "several_fit")
ANSWER_FIELDS: tuple[str, ...] = ("click_x", "click_y", "verdict", "reason", "seconds")  # per unit k
QC_DECISIONS: tuple[str, ...] = ("approve", "review")  # the instructions worth verifying

# Characters written as numeric references in input.csv's text cells: HTML's own, MTurk's
# placeholder syntax ${...}, and control characters; a first character that starts a formula
# in a spreadsheet (csv_safety.FORMULA_STARTS) too.
_LAYOUT_ESCAPED = frozenset("&<>\"'${}\\`")


@dataclass(frozen=True)
class VerifyUnit:
    """One unit of a verify HIT: a task's before image and the instruction shown with it."""

    task_id: str
    category: str
    text: str
    answer_id: str | None  # the collected instruction (answers.answer_id); None for gold
    author: str | None  # who wrote it; None for gold
    source_batch: str | None  # the write batch it was collected in; None for gold
    before_path: str  # workspace-relative
    image_size: tuple[int, int]  # (width, height) of the before image, its native pixels

    @property
    def gold(self) -> bool:
        return self.answer_id is None


@dataclass
class VerifySummary:
    """What ``build_verify_batch`` made."""

    batch_id: str
    folder: Path
    n_hits: int
    n_units: int
    n_instructions: int
    n_gold: int
    gold_requested: int
    verifiers: int
    source_batches: list[str]
    left_for_later: int  # collected instructions that did not fit into whole HITs this time
    cost: dict[str, Any]
    warnings: list[str] = field(default_factory=list)


def author_hash(batch_id: str, worker_id: str) -> str:
    """``sha256(batch_id + ':' + worker_id)`` in hex: how a HIT names its authors to the MTurk page."""
    return hashlib.sha256(f"{batch_id}:{worker_id}".encode("utf-8")).hexdigest()


def layout_text(text: str) -> str:
    """``text`` for a value MTurk pastes into ``layout.html`` as it is: every character HTML or
    MTurk's ``${...}`` could read (and control characters) as a numeric character reference, so
    the page shows exactly ``text``; a first character that would start a spreadsheet formula is
    a reference too, so the cell is inert in a spreadsheet and still shows the text on the page."""
    out = []
    for i, ch in enumerate(text):
        if ch in _LAYOUT_ESCAPED or ord(ch) < 32 or ord(ch) == 127 or (i == 0 and text.startswith(FORMULA_STARTS)):
            out.append(f"&#{ord(ch)};")
        else:
            out.append(ch)
    return "".join(out)


# --- choosing instructions ---------------------------------------------------------------------

_TASK_COLUMNS = """t.task_id, t.category, t.comp_star, t.ambiguous, ib.path, ib.width, ib.height"""

_INSTRUCTIONS_SQL = f"""
SELECT a.answer_id, a.text, a.worker_id, a.batch_id, {_TASK_COLUMNS}
FROM answers a
JOIN qc_answer_decisions d USING (answer_id)
JOIN tasks t ON t.task_id = a.task_id
JOIN images ib ON ib.task_id = t.task_id AND ib.phase = 'before'
JOIN hit_batches b ON b.batch_id = a.batch_id AND coalesce(b.kind, 'write') = 'write'
WHERE d.decision IN (SELECT unnest(?::VARCHAR[]))
  AND regexp_matches(coalesce(a.text, ''), '\\S')
ORDER BY a.batch_id, a.answer_id
"""

_GOLD_SQL = f"""
SELECT g.text, NULL, NULL, NULL, {_TASK_COLUMNS}
FROM tasks t
JOIN images ib ON ib.task_id = t.task_id AND ib.phase = 'before'
JOIN (SELECT task_id, min_by(text, instruction_id) AS text FROM instructions
      WHERE source = 'template' GROUP BY task_id) g ON g.task_id = t.task_id
ORDER BY (t.n_relations = 1 AND NOT t.ambiguous AND t.relation_1 IN (SELECT unnest(?::VARCHAR[]))) DESC,
         t.program_margin DESC, t.task_id
"""


def _unit(
    row: Sequence[Any], text: str, answer_id: str | None, author: str | None, source_batch: str | None
) -> VerifyUnit:
    task_id, category, comp_star, ambiguous, path, width, height = row
    return VerifyUnit(
        task_id=task_id,
        category=category_tag(category, bool(comp_star), bool(ambiguous)),
        text=text,
        answer_id=answer_id,
        author=author,
        source_batch=source_batch,
        before_path=path,
        image_size=(int(width), int(height)),
    )


def check_source_batches(con, batch_ids: Sequence[str]) -> None:
    """HitsError unless every id names a write batch of the workspace."""
    known = dict(con.execute("SELECT batch_id, coalesce(kind, 'write') FROM hit_batches").fetchall())
    for batch_id in batch_ids:
        if batch_id not in known:
            writes = sorted(b for b, kind in known.items() if kind == "write")
            listed = ", ".join(writes[:8]) + (" ..." if len(writes) > 8 else "") if writes else "none"
            raise HitsError(f"--from-batch {batch_id}: no such batch in this workspace (write batches: {listed})")
        if known[batch_id] != "write":
            raise HitsError(
                f"--from-batch {batch_id}: a {known[batch_id]} batch; name write batches, whose answers are verified"
            )


def planned_verifications(con) -> dict[str, int]:
    """answer_id -> verifiers earlier verify batches asked for it (units x their assignments)."""
    rows = con.execute(
        "SELECT u.answer_id, sum(b.assignments) FROM verify_units u JOIN hit_batches b USING (batch_id) "
        "WHERE u.answer_id IS NOT NULL GROUP BY u.answer_id"
    ).fetchall()
    return {answer_id: int(n) for answer_id, n in rows}


def collected_instructions(con, from_batches: Sequence[str], verifiers: int) -> tuple[list[VerifyUnit], int]:
    """(instructions to verify, how many collected ones were skipped as verified enough).

    Collected = answers of write batches (of ``from_batches`` when given) with text whose latest QC
    decision is approve or review; verified enough = dealt to ``verifiers`` people already.
    """
    planned = planned_verifications(con)
    chosen, skipped = [], 0
    for r in con.execute(_INSTRUCTIONS_SQL, [list(QC_DECISIONS)]).fetchall():
        answer_id, text, worker_id, batch_id = r[:4]
        if from_batches and batch_id not in from_batches:
            continue
        if planned.get(answer_id, 0) >= verifiers:
            skipped += 1
            continue
        chosen.append(_unit(r[4:], text, answer_id, worker_id, batch_id))
    return chosen, skipped


def gold_pool(con, exclude_tasks: set[str]) -> list[VerifyUnit]:
    """Gold units for tasks not in ``exclude_tasks``, easiest first: single-relation, unambiguous
    tasks of ``GOLD_RELATIONS`` by program margin, then the rest by margin."""
    rows = con.execute(_GOLD_SQL, [list(GOLD_RELATIONS)]).fetchall()
    return [_unit(r[4:], r[0], None, None, None) for r in rows if r[4] not in exclude_tasks]


# --- dealing ------------------------------------------------------------------------------------


def _half_up(value: float) -> int:
    return int(Decimal(str(value)).quantize(Decimal(1), rounding=ROUND_HALF_UP))


def gold_wanted(n_instructions: int, gold_fraction: float) -> int:
    """Gold units that make about ``gold_fraction`` of all units beside ``n_instructions``."""
    return _half_up(gold_fraction * n_instructions / (1.0 - gold_fraction)) if gold_fraction > 0 else 0


def deal_units(
    instructions: Sequence[VerifyUnit],
    gold: Sequence[VerifyUnit],
    n_hits: int,
    units_per_hit: int,
    min_gold: int,
    rng: np.random.Generator,
) -> tuple[list[list[VerifyUnit]], list[VerifyUnit]] | None:
    """(HITs, instructions left over): ``n_hits`` full HITs of ``units_per_hit`` units, no task
    twice in a HIT, with at least ``min_gold`` gold units and as many more from ``gold`` (easiest
    first) as fill the HITs; None when ``gold`` runs out before they are full.

    Instructions are grouped by task (at most ``n_hits`` of one task are used), the groups
    shuffled and laid out largest first, then the gold units; unit ``i`` of that sequence goes to
    HIT ``i mod n_hits``, so a group of at most ``n_hits`` units lands in as many different HITs
    and gold spreads evenly. Each HIT's order is shuffled.
    """
    capacity = n_hits * units_per_hit
    groups: dict[str, list[VerifyUnit]] = {}
    for i in rng.permutation(len(instructions)):
        unit = instructions[int(i)]
        groups.setdefault(unit.task_id, []).append(unit)
    order = [groups[t] for t in sorted(groups)]
    order = [order[int(i)] for i in rng.permutation(len(order))]
    order.sort(key=len, reverse=True)  # stable: random order within a size
    used: list[VerifyUnit] = []
    left: list[VerifyUnit] = []
    room = capacity - min(min_gold, capacity)
    for group in order:
        take = group[: min(n_hits, max(0, room - len(used)))]
        used.extend(take)
        left.extend(group[len(take) :])
    sequence = used + list(gold[: capacity - len(used)])
    if len(sequence) < capacity:
        return None
    hits: list[list[VerifyUnit]] = [[] for _ in range(n_hits)]
    for i, unit in enumerate(sequence):
        hits[i % n_hits].append(unit)
    return [[hit[int(i)] for i in rng.permutation(len(hit))] for hit in hits], left


def deal_batch(
    instructions: Sequence[VerifyUnit],
    gold: Sequence[VerifyUnit],
    units_per_hit: int,
    gold_fraction: float,
    rng_seed: Sequence[int],
) -> tuple[list[list[VerifyUnit]], list[VerifyUnit]]:
    """The most full HITs the units make (see ``deal_units``), about ``gold_fraction`` of them
    gold (none when it is 0); HitsError when not even one HIT fills."""
    pool = list(gold) if gold_fraction > 0 else []
    wanted = min(len(pool), gold_wanted(len(instructions), gold_fraction))
    n_hits = -(-(len(instructions) + wanted) // units_per_hit)
    while n_hits >= 1:
        dealt = deal_units(instructions, pool, n_hits, units_per_hit, wanted, np.random.default_rng(list(rng_seed)))
        if dealt is not None:
            return dealt
        n_hits -= 1
    raise HitsError(
        f"only {len(instructions)} collected instruction(s) and {len(pool)} gold unit(s) to verify: "
        f"fewer than one HIT of --units-per-hit {units_per_hit}; ask for fewer units per HIT or collect more"
    )


# --- the batch ----------------------------------------------------------------------------------


def verify_settings(hits_config: HitsConfig, config: VerifyConfig) -> dict[str, Any]:
    """The batch's ``settings``: ``[hits]`` with ``[verify]`` over it, ``assignments`` = verifiers and
    ``pairs_per_hit`` = units per HIT (the names every batch reader knows)."""
    settings = {**as_dict(hits_config), **as_dict(config)}
    settings.pop("seconds_per_pair")
    settings.update(assignments=config.verifiers, pairs_per_hit=config.units_per_hit)
    return settings


def input_columns(units_per_hit: int) -> list[str]:
    """``input.csv``'s headers (= ``layout.html``'s placeholders)."""
    columns = ["batch_id", "hit_id", "author_hashes"]
    for k in range(1, units_per_hit + 1):
        columns += [f"task_id_{k}", f"before_{k}", f"text_{k}"]
    return columns


def _batch_id(hits: Sequence[Sequence[VerifyUnit]], settings: Mapping[str, Any]) -> str:
    """Named by its units and settings, so the same choice gives the same batch anywhere."""
    units = [[u.answer_id or f"gold:{u.task_id}" for u in hit] for hit in hits]
    text = json.dumps({"kind": KIND, "units": units, "settings": settings}, sort_keys=True)
    return "b" + hashlib.sha256(text.encode()).hexdigest()[:8]


def _image_name(unit: VerifyUnit) -> str:
    return f"{IMAGES_DIR}/{safe_name(unit.task_id)}-before{Path(unit.before_path).suffix.lower()}"


def build_verify_batch(
    ws: Workspace,
    hits_config: HitsConfig,
    config: VerifyConfig,
    from_batches: Sequence[str] = (),
    out: Path | None = None,
    now: datetime | None = None,
) -> VerifySummary:
    """Make a verify batch of the collected instructions; see the module docstring.

    Args:
        ws: the workspace whose answers, QC decisions, tasks and images are used.
        hits_config: the resolved ``[hits]`` settings (gold fraction, image URL, limits, fair rate).
        config: the resolved ``[verify]`` settings (units per HIT, verifiers, reward, seconds per unit).
        from_batches: verify instructions of these write batches only; empty = of every write batch.
        out: the batch folder (default ``<workspace>/hits/<batch_id>``); must not exist.
        now: creation time (UTC), for reproducible tests.

    Raises:
        HitsError: an unknown or non-write ``from_batches`` id, no collected instruction left to
            verify, too few to fill one HIT, an existing output folder, an unreadable image.
            Nothing is written then.
    """
    created = (now or utc_now()).replace(tzinfo=None)
    k, verifiers = config.units_per_hit, config.verifiers
    settings = verify_settings(hits_config, config)
    with ws.connect() as con:
        check_source_batches(con, from_batches)
        instructions, skipped = collected_instructions(con, tuple(from_batches), verifiers)
        if not instructions:
            raise HitsError(_nothing_to_verify(from_batches, skipped, verifiers))
        pool = gold_pool(con, {u.task_id for u in instructions})
        hits, left = deal_batch(instructions, pool, k, hits_config.gold_fraction, [hits_config.seed, k, verifiers])
        batch_id = _batch_id(hits, settings)
        folder = new_batch_folder(con, ws, batch_id, out)
        gold_requested = gold_wanted(len(instructions) - len(left), hits_config.gold_fraction)
        n_gold = sum(u.gold for hit in hits for u in hit)
        warnings = _warnings(hits_config, len(left), n_gold, gold_requested)
        sources = sorted({u.source_batch for hit in hits for u in hit if u.source_batch})
        manifest = _manifest(settings, batch_id, created, hits, sources, gold_requested)
        manifest["workspace"] = workspace_reference(ws, folder)
        manifest["workspace_at"] = str(ws.root)
        manifest["warnings"] = warnings + ([manifest["cost"]["warning"]] if manifest["cost"]["warning"] else [])
        with staged(folder) as staging:
            _write_folder(ws, staging, manifest, hits)
            publish(con, ws, manifest, folder, staging, _insert_units, kind=KIND)
    return VerifySummary(
        batch_id=batch_id,
        folder=folder,
        n_hits=manifest["n_hits"],
        n_units=manifest["n_units"],
        n_instructions=manifest["n_units"] - manifest["n_gold"],
        n_gold=manifest["n_gold"],
        gold_requested=gold_requested,
        verifiers=verifiers,
        source_batches=manifest["source_batches"],
        left_for_later=len(left),
        cost=manifest["cost"],
        warnings=manifest["warnings"],
    )


def _nothing_to_verify(from_batches: Sequence[str], skipped: int, verifiers: int) -> str:
    where = f"batch(es) {', '.join(from_batches)}" if from_batches else "this workspace"
    if skipped:
        return (
            f"no collected instruction of {where} is left to verify: all {skipped} were already given to "
            f"{verifiers} verifier(s) by earlier verify batches; collect more, or ask for more --verifiers"
        )
    return (
        f"no collected instructions in {where}: verify HITs need answers that QC approved or sent to review; "
        "collect a write batch, then run paragon-data ingest and paragon-data qc"
    )


def _warnings(hits_config: HitsConfig, left: int, n_gold: int, gold_requested: int) -> list[str]:
    warnings = []
    if left:
        warnings.append(
            f"{left} collected instruction(s) did not fill a whole HIT (or share a task with too many others) "
            "and wait for the next verify batch"
        )
    if n_gold < gold_requested:
        warnings.append(f"only {n_gold} gold unit(s) were free for the {gold_requested} asked for")
    if not hits_config.image_base_url:
        warnings.append(
            "no --image-base-url: input.csv and question-*.xml name images by paths relative to the batch "
            "folder, which suits paragon-data serve; for MTurk, make batches with --image-base-url set to "
            "where this batch's images/ folder will be uploaded"
        )
    elif hits_config.image_base_url.startswith("http://"):
        warnings.append("--image-base-url is http://: MTurk shows HITs over https, browsers may block the images")
    return warnings


def _manifest(
    settings: Mapping[str, Any],
    batch_id: str,
    created: datetime,
    hits: Sequence[Sequence[VerifyUnit]],
    source_batches: list[str],
    gold_requested: int,
) -> dict[str, Any]:
    entries, categories = [], {}
    for index, hit in enumerate(hits, start=1):
        units = []
        for position, u in enumerate(hit, start=1):
            categories[u.category] = categories.get(u.category, 0) + 1
            name = _image_name(u)
            units.append(
                {
                    "position": position,
                    "task_id": u.task_id,
                    "answer_id": u.answer_id,
                    "gold": u.gold,
                    "category": u.category,
                    "text": u.text,
                    "author_worker_id": u.author,
                    "before": name,
                    "before_url": image_url(settings["image_base_url"], name),
                    "source_before": u.before_path,
                    "image_size": list(u.image_size),
                }
            )
        authors = sorted({author_hash(batch_id, u.author) for u in hit if u.author is not None})
        entries.append(
            {"hit_id": f"{batch_id}-h{index:04d}", "hit_index": index, "author_hashes": authors, "units": units}
        )
    n_units = sum(len(h) for h in hits)
    n_gold = sum(u.gold for h in hits for u in h)
    return {
        "format": MANIFEST_FORMAT,
        "kind": KIND,
        "batch_id": batch_id,
        "created_at": created.replace(tzinfo=timezone.utc).isoformat().replace("+00:00", "Z"),
        "seed": settings["seed"],
        "paragon_version": __version__,
        "settings": dict(settings),
        "source_batches": source_batches,
        "input_columns": input_columns(settings["units_per_hit"]),
        "n_hits": len(entries),
        "n_units": n_units,
        "n_instructions": n_units - n_gold,
        "n_gold": n_gold,
        "gold_requested": gold_requested,
        "gold_rule": (
            "the task's own templated instruction, for tasks whose instructions are not in the batch: "
            f"single-relation, unambiguous tasks with a relation in {list(GOLD_RELATIONS)} first, "
            "largest program margin first"
        ),
        "categories": {tag: categories[tag] for tag in CATEGORIES if tag in categories},
        "hits": entries,
        "cost": pay_estimate(
            reward_usd=settings["reward_usd"],
            assignments=settings["verifiers"],
            units_per_hit=settings["units_per_hit"],
            seconds_per_unit=settings["seconds_per_unit"],
            fair_hourly_usd=settings["fair_hourly_usd"],
            n_hits=len(entries),
            unit="unit",
        ),
        "files": {
            "layout": LAYOUT_NAME,
            "input": INPUT_NAME,
            "preview": PREVIEW_NAME,
            "questions": [f"question-{h['hit_id']}.xml" for h in entries],
            "images": IMAGES_DIR,
        },
    }


def _input_rows(manifest: Mapping[str, Any]) -> list[list[object]]:
    columns = manifest["input_columns"]
    rows = []
    for entry in manifest["hits"]:
        values = {"batch_id": manifest["batch_id"], "hit_id": entry["hit_id"]}
        values["author_hashes"] = " ".join(entry["author_hashes"])
        for u in entry["units"]:
            k = u["position"]
            values.update({f"task_id_{k}": u["task_id"], f"before_{k}": u["before_url"]})
            values[f"text_{k}"] = layout_text(u["text"])
        rows.append(safe_row(values[c] for c in columns))
    return rows


def _write_folder(ws: Workspace, folder: Path, manifest: dict[str, Any], hits: Sequence[Sequence[VerifyUnit]]) -> None:
    """Everything of the batch folder, into ``folder`` (the staging copy); batch.json last."""
    (folder / IMAGES_DIR).mkdir()
    for hit in hits:
        for u in hit:
            dest = folder / _image_name(u)
            if not dest.exists():
                dest.write_bytes(image_store(ws).read(u.before_path))
    env = template_environment()
    columns = manifest["input_columns"]
    (folder / INPUT_NAME).write_text(input_csv_text(columns, _input_rows(manifest)), encoding="utf-8", newline="")
    (folder / LAYOUT_NAME).write_text(render_verify_layout(manifest, env), encoding="utf-8")
    (folder / PREVIEW_NAME).write_text(render_verify_preview(manifest, 0, env), encoding="utf-8")
    frame_height = manifest["settings"]["frame_height"]
    for entry, name in zip(manifest["hits"], manifest["files"]["questions"]):
        page = render_verify_page(manifest, entry, action=EXTERNAL_SUBMIT_URL, mturk=True, env=env)
        (folder / name).write_text(html_question_xml(page, frame_height), encoding="utf-8")
    write_manifest(folder, manifest)


def _insert_units(con, manifest: Mapping[str, Any]) -> None:
    con.executemany(
        "INSERT INTO verify_units VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        [
            [h["hit_id"], manifest["batch_id"], u["position"], u["task_id"], u["answer_id"], u["gold"], u["text"],
             u["author_worker_id"], u["before"]]
            for h in manifest["hits"]
            for u in h["units"]
        ],
    )  # fmt: skip


# --- pages --------------------------------------------------------------------------------------


def _page_values(manifest: Mapping[str, Any]) -> dict[str, Any]:
    return {"max_reason_chars": manifest["settings"]["max_reason_chars"]}


def _units(hit: Mapping[str, Any], image: Callable[[Mapping[str, Any]], str]) -> list[dict[str, Any]]:
    return [
        {"position": u["position"], "task_id": u["task_id"], "text": u["text"], "before": image(u)}
        for u in hit["units"]
    ]


def render_verify_layout(manifest: Mapping[str, Any], env: jinja2.Environment | None = None) -> str:
    """``layout.html``: the crowd-form layout with ``${...}`` placeholders for every input column."""
    k_max = manifest["settings"]["units_per_hit"]
    units = [
        {"position": k, "task_id": f"${{task_id_{k}}}", "text": f"${{text_{k}}}", "before": f"${{before_{k}}}"}
        for k in range(1, k_max + 1)
    ]
    env = env or template_environment()
    return env.get_template("verify_layout.html.j2").render(
        units=units,
        batch_id="${batch_id}",
        hit_id="${hit_id}",
        author_hashes="${author_hashes}",
        **_page_values(manifest),
    )


def render_verify_preview(
    manifest: Mapping[str, Any], hit_index: int = 0, env: jinja2.Environment | None = None
) -> str:
    """``preview.html``: the layout filled with one HIT's values, images by paths relative to the batch."""
    hit = manifest["hits"][hit_index]
    env = env or template_environment()
    return env.get_template("verify_preview.html.j2").render(
        units=_units(hit, lambda u: u["before"]),
        batch_id=manifest["batch_id"],
        hit_id=hit["hit_id"],
        author_hashes=" ".join(hit["author_hashes"]),
        hit_index=hit_index + 1,
        n_hits=len(manifest["hits"]),
        **_page_values(manifest),
    )


def render_verify_page(
    manifest: Mapping[str, Any],
    hit: Mapping[str, Any] | str,
    *,
    action: str,
    hidden: Mapping[str, str] | None = None,
    mturk: bool = False,
    image: Callable[[Mapping[str, Any]], str] | None = None,
    submit_label: str = "Submit",
    env: jinja2.Environment | None = None,
) -> str:
    """One verify HIT as a complete HTML page with a plain ``<form method="post" action=action>``.

    ``mturk`` adds ``assignmentId`` and the scripts that read MTurk's URL (assignmentId,
    turkSubmitTo, workerId: an author of one of the HIT's instructions is asked to return it).
    ``image``: ``unit -> URL`` of its before image (default: input.csv's URL). The fields posted
    are the contract's (``ANSWER_FIELDS`` per unit, batch_id, hit_id) plus ``hidden``.
    """
    if isinstance(hit, str):
        hit = hit_by_id(manifest, hit)
    env = env or template_environment()
    return env.get_template("verify_form.html.j2").render(
        units=_units(hit, image or (lambda u: u["before_url"])),
        batch_id=manifest["batch_id"],
        hit_id=hit["hit_id"],
        author_hashes=" ".join(hit["author_hashes"]),
        title=manifest["settings"]["title"],
        action=action,
        hidden=dict(hidden or {}),
        mturk=mturk,
        submit_label=submit_label,
        **_page_values(manifest),
    )


__all__ = [
    "ANSWER_FIELDS",
    "KIND",
    "VERDICTS",
    "VerifySummary",
    "VerifyUnit",
    "author_hash",
    "build_verify_batch",
    "collected_instructions",
    "deal_units",
    "gold_pool",
    "input_columns",
    "layout_text",
    "deal_batch",
    "gold_wanted",
    "render_verify_layout",
    "render_verify_page",
    "render_verify_preview",
]
