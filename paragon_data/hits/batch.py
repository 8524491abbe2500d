"""``build_batch``: one batch folder and its rows, staged beside the destination and published in
one transaction; the steps every batch kind shares (``verify_hits`` uses them)."""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from paragon_data import __version__
from paragon_data.config import HitsConfig, as_dict
from paragon_data.hits.choosing import choose_tasks, deal_into_hits, uncollected_tasks
from paragon_data.hits.cost import cost_estimate
from paragon_data.hits.gold import gold_checks
from paragon_data.hits.images import write_outlined
from paragon_data.hits.pages import input_columns, render_form_page, render_layout, render_preview, template_environment
from paragon_data.hits.records import (
    CATEGORIES,
    EXAMPLE,
    GOLD_RELATIONS,
    IMAGES_DIR,
    INPUT_NAME,
    LAYOUT_NAME,
    MANIFEST_FORMAT,
    MANIFEST_NAME,
    PREVIEW_NAME,
    BatchSummary,
    Candidate,
    HitsError,
    safe_name,
)
from paragon_data.mturk_format import EXTERNAL_SUBMIT_URL, csv_writer, html_question_xml
from paragon_data.workspace import CONFIG_NAME, Workspace

# --- the batch ---------------------------------------------------------------------------------


def utc_now() -> datetime:
    """Now in UTC, naive, to the second: a batch's ``created_at``."""
    return datetime.now(timezone.utc).replace(tzinfo=None, microsecond=0)


def _batch_id(ws: Workspace, task_ids: Sequence[str], config: HitsConfig) -> str:
    """Named by its tasks and settings only, so a batch (and a crowd simulated on it) is the same
    wherever the workspace lives; a task is never in two batches, so ids stay unique."""
    text = json.dumps({"tasks": list(task_ids), "settings": as_dict(config)}, sort_keys=True)
    return "b" + hashlib.sha256(text.encode()).hexdigest()[:8]


def image_url(base: str, relative: str) -> str:
    """What input.csv names an image by: ``relative`` (``images/<name>``) under ``base`` (the
    ``--image-base-url``), or ``relative`` itself when there is no base."""
    return relative if not base else f"{base.rstrip('/')}/{relative.split('/', 1)[1]}"


def input_csv_text(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """``input.csv``'s text in MTurk's dialect (every field quoted, CRLF)."""
    buffer = io.StringIO(newline="")
    writer = csv_writer(buffer)
    writer.writerow(header)
    writer.writerows(rows)
    return buffer.getvalue()


def validate_request(config: HitsConfig, n_tasks: int) -> None:
    """Refuse task counts that do not fill whole HITs."""
    if n_tasks < 1:
        raise HitsError(f"--tasks {n_tasks}: expected at least 1")
    k = config.pairs_per_hit
    if n_tasks % k:
        lower, upper = (n_tasks // k) * k, (n_tasks // k + 1) * k
        options = f"{lower} or {upper}" if lower else f"{upper}"
        raise HitsError(
            f"--tasks {n_tasks} is not a multiple of --pairs-per-hit {k}: every HIT shows {k} pairs; use {options}"
        )


def build_batch(
    ws: Workspace,
    config: HitsConfig,
    n_tasks: int,
    out: Path | None = None,
    now: datetime | None = None,
    split: str | None = None,
) -> BatchSummary:
    """Make a batch of ``n_tasks`` uncollected tasks; see the module docstring.

    Args:
        ws: the workspace whose tasks and images are used and where the batch is recorded.
        config: the resolved ``[hits]`` settings (flags applied).
        n_tasks: pairs in the batch, a multiple of ``config.pairs_per_hit``.
        out: the batch folder (default ``<workspace>/hits/<batch_id>``); must not exist.
        now: creation time (UTC), for reproducible tests.
        split: draw tasks of this structured split only (``train``: the human test then shares no
            held-out colour or comp* signature with the structured test); None = any.

    Raises:
        HitsError: too few uncollected tasks, a task count that does not fill whole HITs, an
            existing output folder, or unreadable images. Nothing is written then.
    """
    validate_request(config, n_tasks)
    created = (now or utc_now()).replace(tzinfo=None)
    rng = np.random.default_rng([config.seed, n_tasks, config.pairs_per_hit])
    with ws.connect() as con:
        candidates = uncollected_tasks(con, split)
        gold_requested = int(config.gold_fraction * n_tasks + 0.5)  # half up
        gold, others = choose_tasks(candidates, n_tasks, gold_requested, rng)
        hits = deal_into_hits(gold, others, config.pairs_per_hit, rng)
        task_ids = [c.task_id for hit in hits for c, _ in hit]
        batch_id = _batch_id(ws, task_ids, config)
        folder = new_batch_folder(con, ws, batch_id, out)
        checks = gold_checks(con, gold)
        warnings: list[str] = []
        if len(gold) < gold_requested:
            warnings.append(
                f"only {len(gold)} easy single-relation task(s) were free "
                f"for the {gold_requested} gold unit(s) asked for"
            )
        if not config.image_base_url:
            warnings.append(
                "no --image-base-url: input.csv and question-*.xml name images by paths relative to the batch "
                "folder, which suits paragon-data serve; for MTurk, make batches with --image-base-url set to "
                "where this batch's images/ folder will be uploaded"
            )
        elif config.image_base_url.startswith("http://"):
            warnings.append("--image-base-url is http://: MTurk shows HITs over https, browsers may block the images")
        manifest = _manifest(ws, config, batch_id, created, hits, checks, gold_requested)
        manifest["workspace"] = workspace_reference(ws, folder)
        manifest["workspace_at"] = str(ws.root)
        manifest["warnings"] = warnings + ([manifest["cost"]["warning"]] if manifest["cost"]["warning"] else [])
        with staged(folder) as staging:
            _write_folder(ws, staging, manifest, hits)
            publish(con, ws, manifest, folder, staging, _insert_units, taken=_taken_tasks)
    categories: dict[str, int] = {}
    for hit in hits:
        for c, _ in hit:
            categories[c.category] = categories.get(c.category, 0) + 1
    return BatchSummary(
        batch_id=batch_id,
        folder=folder,
        n_hits=len(hits),
        n_pairs=n_tasks,
        n_gold=len(gold),
        gold_requested=gold_requested,
        categories=categories,
        cost=manifest["cost"],
        warnings=manifest["warnings"],
    )


def _manifest(
    ws: Workspace,
    config: HitsConfig,
    batch_id: str,
    created: datetime,
    hits: list[list[tuple[Candidate, bool]]],
    checks: Mapping[str, Any],
    gold_requested: int,
) -> dict[str, Any]:
    hit_entries = []
    categories: dict[str, int] = {}
    for index, hit in enumerate(hits, start=1):
        hit_id = f"{batch_id}-h{index:04d}"
        units = []
        for position, (c, is_gold) in enumerate(hit, start=1):
            categories[c.category] = categories.get(c.category, 0) + 1
            names = {
                phase: f"{IMAGES_DIR}/{safe_name(c.task_id)}-{phase}{Path(source).suffix.lower()}"
                for phase, source in (("before", c.before_path), ("after", c.after_path))
            }
            unit = {
                "position": position,
                "task_id": c.task_id,
                "gold": is_gold,
                "category": c.category,
                "before": names["before"],
                "after": names["after"],
                "before_url": image_url(config.image_base_url, names["before"]),
                "after_url": image_url(config.image_base_url, names["after"]),
                "source_before": c.before_path,
                "source_after": c.after_path,
            }
            if is_gold:
                unit["gold_check"] = checks[c.task_id]
            units.append(unit)
        hit_entries.append({"hit_id": hit_id, "hit_index": index, "units": units})
    settings = as_dict(config)
    return {
        "format": MANIFEST_FORMAT,
        "batch_id": batch_id,
        "created_at": created.replace(tzinfo=timezone.utc).isoformat().replace("+00:00", "Z"),
        "seed": config.seed,
        "paragon_version": __version__,
        "settings": settings,
        "input_columns": input_columns(config.pairs_per_hit),
        "example": EXAMPLE,
        "n_hits": len(hit_entries),
        "n_pairs": sum(len(h["units"]) for h in hit_entries),
        "n_gold": sum(u["gold"] for h in hit_entries for u in h["units"]),
        "gold_requested": gold_requested,
        "gold_rule": (
            f"single-relation, unambiguous tasks with a relation in {list(GOLD_RELATIONS)}, "
            "largest program margin first; gold_check names the target, relation and reference"
        ),
        "categories": {tag: categories[tag] for tag in CATEGORIES if tag in categories},
        "hits": hit_entries,
        "cost": cost_estimate(config, len(hit_entries)),
        "files": {
            "layout": LAYOUT_NAME,
            "input": INPUT_NAME,
            "preview": PREVIEW_NAME,
            "questions": [f"question-{h['hit_id']}.xml" for h in hit_entries],
            "images": IMAGES_DIR,
        },
    }


def _write_folder(
    ws: Workspace, folder: Path, manifest: dict[str, Any], hits: list[list[tuple[Candidate, bool]]]
) -> None:
    """Everything of the batch folder, into ``folder`` (the staging copy)."""
    (folder / IMAGES_DIR).mkdir()
    for entry, hit in zip(manifest["hits"], hits):
        for unit, (c, _) in zip(entry["units"], hit):
            write_outlined(ws, c.before_path, c.before_box, c.before_uv, folder / unit["before"])
            write_outlined(ws, c.after_path, c.after_box, c.after_uv, folder / unit["after"])
    env = template_environment()
    columns = manifest["input_columns"]
    rows = []
    for entry in manifest["hits"]:
        values = {"batch_id": manifest["batch_id"], "hit_id": entry["hit_id"]}
        for u in entry["units"]:
            k = u["position"]
            values.update({f"task_id_{k}": u["task_id"], f"before_{k}": u["before_url"], f"after_{k}": u["after_url"]})
        rows.append([values[c] for c in columns])
    (folder / INPUT_NAME).write_text(input_csv_text(columns, rows), encoding="utf-8", newline="")
    (folder / LAYOUT_NAME).write_text(render_layout(manifest, env), encoding="utf-8")
    (folder / PREVIEW_NAME).write_text(render_preview(manifest, 0, env), encoding="utf-8")
    frame_height = manifest["settings"]["frame_height"]
    for entry, name in zip(manifest["hits"], manifest["files"]["questions"]):
        page = render_form_page(manifest, entry, action=EXTERNAL_SUBMIT_URL, mturk=True, env=env)
        (folder / name).write_text(html_question_xml(page, frame_height), encoding="utf-8")
    write_manifest(folder, manifest)


def write_manifest(folder: Path, manifest: Mapping[str, Any]) -> None:
    """``batch.json`` into ``folder`` (written last, then the folder synced: a staged folder with a
    manifest is complete)."""
    text = json.dumps(manifest, indent=2, ensure_ascii=False) + "\n"
    (folder / MANIFEST_NAME).write_text(text, encoding="utf-8")
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def workspace_reference(ws: Workspace, folder: Path) -> str:
    """``batch.json``'s ``workspace``: relative to the batch folder when the batch lies inside the
    workspace (``../..``), so a moved or copied workspace keeps working; else absolute."""
    resolved = folder.resolve()
    return Path(os.path.relpath(ws.root, resolved)).as_posix() if resolved.is_relative_to(ws.root) else str(ws.root)


def batch_workspace(batch_dir: Path, manifest: Mapping[str, Any]) -> Path:
    """The workspace a batch belongs to: ``workspace`` from its ``batch.json``, relative to the
    batch folder; where that holds no workspace (the batch folder was copied out of it), the
    absolute path it was made at (``workspace_at``)."""
    relative = (Path(batch_dir) / manifest["workspace"]).resolve()
    if (relative / CONFIG_NAME).is_file() or "workspace_at" not in manifest:
        return relative
    return Path(manifest["workspace_at"])


def folder_reference(ws: Workspace, folder: Path) -> str:
    """``hit_batches.folder``: relative to the workspace when inside it, else absolute."""
    resolved = folder.resolve()
    return resolved.relative_to(ws.root).as_posix() if resolved.is_relative_to(ws.root) else str(resolved)


def new_batch_folder(con, ws: Workspace, batch_id: str, out: Path | None) -> Path:
    """The absolute folder a new batch goes to (``out``, default ``<workspace>/hits/<batch_id>``);
    HitsError when it exists or the batch is already recorded."""
    folder = (Path(out) if out is not None else ws.root / "hits" / batch_id).absolute()
    if folder.exists():
        raise HitsError(f"the output folder {folder} already exists; choose another --out or remove it")
    if con.execute("SELECT count(*) FROM hit_batches WHERE batch_id = ?", [batch_id]).fetchone()[0]:
        raise HitsError(f"batch {batch_id} is already recorded in {ws.db_path}")
    return folder


@contextmanager
def staged(folder: Path) -> Iterator[Path]:
    """A fresh temporary folder beside ``folder`` to write a batch into; removed on the way out
    unless ``publish`` moved it into place."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.", suffix=".tmp"))
    try:
        yield staging
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)


def _taken_tasks(con, manifest: Mapping[str, Any]) -> str | None:
    task_ids = [u["task_id"] for h in manifest["hits"] for u in h["units"]]
    taken = con.execute(
        "SELECT task_id FROM hit_units WHERE task_id IN (SELECT unnest(?::VARCHAR[]))", [task_ids]
    ).fetchall()
    return f"task(s) {sorted(t[0] for t in taken)[:5]} were put into another batch meanwhile" if taken else None


def _insert_units(con, manifest: Mapping[str, Any]) -> None:
    con.executemany(
        "INSERT INTO hit_units VALUES (?, ?, ?, ?, ?, ?, ?)",
        [
            [h["hit_id"], manifest["batch_id"], u["position"], u["task_id"], u["gold"], u["before"], u["after"]]
            for h in manifest["hits"]
            for u in h["units"]
        ],
    )


def publish(
    con,
    ws: Workspace,
    manifest: Mapping[str, Any],
    folder: Path,
    staging: Path,
    insert_units: Callable[[Any, Mapping[str, Any]], None],
    kind: str = "write",
    taken: Callable[[Any, Mapping[str, Any]], str | None] | None = None,
) -> None:
    """Record a staged batch and move its folder into place, all or nothing.

    In one transaction: ``taken`` (a reason the batch can no longer be made, or None) is asked
    first, then the ``hit_batches`` row (of ``kind``) and the ``hits`` rows are inserted,
    ``insert_units`` adds the kind's unit rows, ``staging`` is renamed to ``folder`` and the
    transaction commits. Any failure rolls back and leaves no folder.
    """
    batch_id = manifest["batch_id"]
    settings = manifest["settings"]
    con.execute("BEGIN TRANSACTION")
    checked = False  # the destination was found free: from here on, a folder there is ours
    try:
        reason = taken(con, manifest) if taken is not None else None
        if reason:
            raise HitsError(reason)
        created = datetime.fromisoformat(manifest["created_at"].replace("Z", "+00:00")).replace(tzinfo=None)
        con.execute(
            "INSERT INTO hit_batches VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [
                batch_id,
                created,
                folder_reference(ws, folder),
                json.dumps(settings, sort_keys=True),
                settings["pairs_per_hit"],
                settings["assignments"],
                settings["reward_usd"],
                manifest["n_hits"],
                sum(len(h["units"]) for h in manifest["hits"]),
                manifest["seed"],
                kind,
            ],
        )
        con.executemany(
            "INSERT INTO hits VALUES (?, ?, ?)", [[h["hit_id"], batch_id, h["hit_index"]] for h in manifest["hits"]]
        )
        insert_units(con, manifest)
        if folder.exists():
            raise HitsError(f"the output folder {folder} appeared while the batch was being made")
        checked = True
        os.rename(staging, folder)
        con.execute("COMMIT")
    except BaseException:
        try:
            con.execute("ROLLBACK")
        except Exception:  # noqa: BLE001 - the transaction may already be gone
            pass
        if checked and not staging.exists() and folder.exists():  # moved into place before the failure
            shutil.rmtree(folder, ignore_errors=True)
        raise
