"""The batch's pages from the Jinja2 templates in ``hits/`` (autoescape on): the MTurk layout, the
preview, the form page ``serve`` shows, and reading a batch's manifest back."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Mapping

import jinja2

from hits import templates as hit_templates
from paragon_data.hits.records import MANIFEST_FORMAT, MANIFEST_NAME, HitsError

# --- templates ---------------------------------------------------------------------------------


def template_environment() -> jinja2.Environment:
    """The Jinja2 environment of the HIT templates in ``hits/`` (autoescape on, undefined is an error)."""
    folder = hit_templates()
    return jinja2.Environment(
        loader=jinja2.FunctionLoader(lambda name: folder.joinpath(name).read_text(encoding="utf-8")),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=False,
        keep_trailing_newline=True,
    )


def input_columns(pairs_per_hit: int) -> list[str]:
    """``input.csv``'s headers (= ``layout.html``'s placeholders): batch_id, hit_id, task_id_k, before_k, after_k."""
    columns = ["batch_id", "hit_id"]
    for k in range(1, pairs_per_hit + 1):
        columns += [f"task_id_{k}", f"before_{k}", f"after_{k}"]
    return columns


def _template_values(manifest: Mapping[str, Any]) -> dict[str, Any]:
    settings = manifest["settings"]
    return dict(
        example=manifest["example"],
        min_chars=settings["min_answer_chars"],
        max_chars=settings["max_answer_chars"],
    )


def render_layout(manifest: Mapping[str, Any], env: jinja2.Environment | None = None) -> str:
    """``layout.html``: the crowd-form layout with ``${...}`` placeholders for every input column."""
    k_max = manifest["settings"]["pairs_per_hit"]
    units = [
        {"position": k, "task_id": f"${{task_id_{k}}}", "before": f"${{before_{k}}}", "after": f"${{after_{k}}}"}
        for k in range(1, k_max + 1)
    ]
    env = env or template_environment()
    return env.get_template("layout.html.j2").render(
        units=units, batch_id="${batch_id}", hit_id="${hit_id}", **_template_values(manifest)
    )


def _units_with_urls(hit: Mapping[str, Any], image_url: Callable[[Mapping[str, Any], str], str]) -> list[dict]:
    return [
        {
            "position": u["position"],
            "task_id": u["task_id"],
            "before": image_url(u, "before"),
            "after": image_url(u, "after"),
        }
        for u in hit["units"]
    ]


def _input_url(unit: Mapping[str, Any], phase: str) -> str:
    return unit[f"{phase}_url"]


def render_preview(manifest: Mapping[str, Any], hit_index: int = 0, env: jinja2.Environment | None = None) -> str:
    """``preview.html``: the layout filled with one HIT's values, images by paths relative to the batch."""
    hit = manifest["hits"][hit_index]
    env = env or template_environment()
    return env.get_template("preview.html.j2").render(
        units=_units_with_urls(hit, lambda u, phase: u[phase]),
        batch_id=manifest["batch_id"],
        hit_id=hit["hit_id"],
        hit_index=hit_index + 1,
        n_hits=len(manifest["hits"]),
        **_template_values(manifest),
    )


def render_form_page(
    manifest: Mapping[str, Any],
    hit: Mapping[str, Any] | str,
    *,
    action: str,
    hidden: Mapping[str, str] | None = None,
    mturk: bool = False,
    image_url: Callable[[Mapping[str, Any], str], str] | None = None,
    submit_label: str = "Submit",
    env: jinja2.Environment | None = None,
) -> str:
    """One HIT as a complete HTML page with a plain ``<form method="post" action=action>``.

    Args:
        manifest: the batch's ``batch.json`` (``load_manifest``).
        hit: one of ``manifest["hits"]``, or its hit_id.
        action: where the form posts.
        hidden: extra hidden inputs (name -> value), e.g. a session token; escaped like all values.
        mturk: add the ``assignmentId`` field and the script that fills it from MTurk's URL.
        image_url: ``(unit, "before"|"after") -> URL`` for the pictures; default: the URL in
            input.csv (``image_base_url`` + name, or the path relative to the batch folder).
        submit_label: the button's text.

    The fields posted are those of ``docs/collection.md`` (task_id_k, instruction_k, seconds_k,
    pasted_k, batch_id, hit_id) plus ``hidden`` (and assignmentId with ``mturk``).
    """
    if isinstance(hit, str):
        hit = hit_by_id(manifest, hit)
    env = env or template_environment()
    return env.get_template("form.html.j2").render(
        units=_units_with_urls(hit, image_url or _input_url),
        batch_id=manifest["batch_id"],
        hit_id=hit["hit_id"],
        title=manifest["settings"]["title"],
        action=action,
        hidden=dict(hidden or {}),
        mturk=mturk,
        submit_label=submit_label,
        **_template_values(manifest),
    )


def hit_by_id(manifest: Mapping[str, Any], hit_id: str) -> Mapping[str, Any]:
    """The manifest entry of ``hit_id`` (KeyError naming the batch)."""
    for hit in manifest["hits"]:
        if hit["hit_id"] == hit_id:
            return hit
    raise KeyError(f"batch {manifest['batch_id']} has no HIT {hit_id!r}")


def load_manifest(batch_dir: Path) -> dict[str, Any]:
    """Read ``BATCH_DIR/batch.json``; HitsError if the folder is no batch."""
    path = Path(batch_dir) / MANIFEST_NAME
    if not path.is_file():
        raise HitsError(
            f"{batch_dir} is not a HIT batch folder (no {MANIFEST_NAME}); make one with paragon-data make-hits"
        )
    manifest = json.loads(path.read_text(encoding="utf-8"))
    if manifest.get("format") != MANIFEST_FORMAT:
        raise HitsError(f"{path}: format {manifest.get('format')!r}, expected {MANIFEST_FORMAT!r}")
    return manifest
