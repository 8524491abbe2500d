"""``make-hits``: turn generated tasks into a crowd batch (MTurk formats, paragon's own server).

A batch is a folder (``docs/collection.md`` fixes its contents) plus rows in ``hit_batches``,
``hits`` and ``hit_units``. ``build_batch`` does it all:

1. picks ``n_tasks`` tasks that are in no batch yet, balanced across the six categories
   (``single``, ``comp``, ``comp*``, each plain or ``/ambiguous``): every category gets the same
   share, and a category with too few tasks leaves its share to the others;
2. makes a share ``gold_fraction`` of them *gold units*: easy single-relation, unambiguous tasks
   (a relation in ``GOLD_RELATIONS``, the largest program margins first) whose answer QC can
   check against ``gold_check`` in the manifest; gold units are dealt evenly over the HITs;
3. copies each task's two images with the moved object outlined in both (its stored box, or a
   circle at its projected position where it is hidden), under URL-safe names;
4. renders ``layout.html`` (placeholders), ``question-<hit_id>.xml`` (HTMLQuestion with a plain
   form posting to externalSubmit), ``preview.html`` (the first HIT, offline) from the Jinja2
   templates in ``hits/`` (autoescape on), writes ``input.csv`` and ``batch.json`` (manifest and
   cost estimate);
5. writes all that into a temporary folder beside the destination, then, inside one database
   transaction, records the rows and renames the folder into place: a failure leaves neither a
   folder nor rows.

Its modules: ``records`` (what a batch is made of), ``choosing`` (steps 1-2), ``gold``, ``images``
(step 3), ``pages`` (step 4), ``cost`` (the pay estimate) and ``batch`` (``build_batch``, step 5,
and the steps every batch kind shares).

Templates for other callers (``serve``): ``template_environment``, ``render_form_page`` and the
macros of ``hits/pairs.html.j2``. The steps every batch kind shares (``verify_hits`` uses them):
``pay_estimate``, ``new_batch_folder``, ``staged``, ``write_manifest`` and ``publish``.
"""

from paragon_data.hits.batch import (
    batch_workspace,
    build_batch,
    folder_reference,
    image_url,
    input_csv_text,
    new_batch_folder,
    publish,
    staged,
    utc_now,
    validate_request,
    workspace_reference,
    write_manifest,
)
from paragon_data.hits.choosing import choose_tasks, deal_into_hits, uncollected_tasks
from paragon_data.hits.cost import FAIR_RATE_SOURCE, FEE_RULE, cost_estimate, pay_estimate
from paragon_data.hits.gold import gold_checks
from paragon_data.hits.images import outline_target
from paragon_data.hits.pages import (
    hit_by_id,
    input_columns,
    load_manifest,
    render_form_page,
    render_layout,
    render_preview,
    template_environment,
)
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
    category_tag,
    safe_name,
)

__all__ = [
    "BatchSummary",
    "CATEGORIES",
    "Candidate",
    "EXAMPLE",
    "FAIR_RATE_SOURCE",
    "FEE_RULE",
    "GOLD_RELATIONS",
    "HitsError",
    "IMAGES_DIR",
    "INPUT_NAME",
    "LAYOUT_NAME",
    "MANIFEST_FORMAT",
    "MANIFEST_NAME",
    "PREVIEW_NAME",
    "batch_workspace",
    "build_batch",
    "category_tag",
    "choose_tasks",
    "cost_estimate",
    "deal_into_hits",
    "folder_reference",
    "gold_checks",
    "hit_by_id",
    "image_url",
    "input_columns",
    "input_csv_text",
    "load_manifest",
    "new_batch_folder",
    "outline_target",
    "pay_estimate",
    "publish",
    "render_form_page",
    "render_layout",
    "render_preview",
    "safe_name",
    "staged",
    "template_environment",
    "uncollected_tasks",
    "utc_now",
    "validate_request",
    "workspace_reference",
    "write_manifest",
]
