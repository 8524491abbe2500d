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

Templates for other callers (``serve``): ``template_environment``, ``render_form_page`` and the
macros of ``hits/pairs.html.j2``. The steps every batch kind shares (``verify_hits`` uses them):
``pay_estimate``, ``new_batch_folder``, ``staged``, ``write_manifest`` and ``publish``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from decimal import ROUND_CEILING, ROUND_HALF_UP, Decimal
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import cv2
import jinja2
import numpy as np

from hits import templates as hit_templates
from paragon_data import __version__
from paragon_data.catalog import kind_synonyms
from paragon_data.config import HitsConfig, as_dict
from paragon_data.instructions import RELATION_PHRASES
from paragon_data.mturk_format import EXTERNAL_SUBMIT_URL, csv_writer, html_question_xml
from paragon_data.programs import Program
from paragon_data.storage import image_store
from paragon_data.workspace import CONFIG_NAME, Workspace

MANIFEST_FORMAT = "paragon-hit-batch/1"
MANIFEST_NAME = "batch.json"
LAYOUT_NAME = "layout.html"
INPUT_NAME = "input.csv"
PREVIEW_NAME = "preview.html"
IMAGES_DIR = "images"

# Category tags as the generator counts them; balance is over these six.
CATEGORIES: tuple[str, ...] = (
    "single",
    "single/ambiguous",
    "comp",
    "comp/ambiguous",
    "comp*",
    "comp*/ambiguous",
)
GOLD_RELATIONS: tuple[str, ...] = ("left", "right", "front", "behind", "near")

# The worked example of every HIT: a made-up pair drawn in SVG by hits/pairs.html.j2 (never a
# task of the batch). Stored in batch.json so that QC can spot answers copied from it.
EXAMPLE: dict[str, Any] = {
    "text": "Pick up the red mug and put it to the left of the blue bowl, in front of the green block.",
    "bad": [
        {"text": "Move the mug.", "why": "it does not say where the mug should go."},
        {"text": "The mug is now left of the bowl.", "why": "it describes the table instead of asking the robot."},
        {
            "text": "Put the thing in the yellow box over there.",
            "why": "the robot cannot see the yellow box, and “over there” is no place.",
        },
    ],
}

FEE_RULE = (
    "MTurk commission: 20% of the reward per assignment, 40% when a HIT has 10 or more assignments "
    "(20% plus 20%); at least $0.01 per assignment"
)
FAIR_RATE_SOURCE = "Crowdsourcing Wage Pledge"

_OUTLINE_BGR = (0, 212, 255)  # yellow
_OUTLINE_DARK = (20, 20, 20)
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


class HitsError(ValueError):
    """A batch cannot be made as asked (reported to the user with exit code 2)."""


@dataclass(frozen=True)
class Candidate:
    """One task that may go into a batch, with what the batch needs to show it."""

    task_id: str
    scene_id: str
    category: str  # one of CATEGORIES
    n_relations: int
    relation_1: str
    ambiguous: bool
    program_margin: float
    program: str  # JSON
    before_path: str  # workspace-relative
    after_path: str
    before_box: tuple[int, int, int, int] | None  # the target's box (x0, y0, x1, y1), None if hidden
    after_box: tuple[int, int, int, int] | None
    before_uv: tuple[float, float]
    after_uv: tuple[float, float]

    @property
    def gold_eligible(self) -> bool:
        return self.n_relations == 1 and not self.ambiguous and self.relation_1 in GOLD_RELATIONS


@dataclass
class BatchSummary:
    """What ``build_batch`` made."""

    batch_id: str
    folder: Path
    n_hits: int
    n_pairs: int
    n_gold: int
    gold_requested: int
    categories: dict[str, int]
    cost: dict[str, Any]
    warnings: list[str] = field(default_factory=list)


def category_tag(category: str, comp_star: bool, ambiguous: bool) -> str:
    """The category tag of a task row: "single", "comp", "comp*", each maybe with "/ambiguous"."""
    base = "comp*" if comp_star else category
    return base + ("/ambiguous" if ambiguous else "")


def safe_name(text: str) -> str:
    """A file name safe in URLs: letters, digits, '.', '_' and '-' only."""
    name = _SAFE_NAME.sub("-", text).strip("-.")
    if not name:
        raise HitsError(f"cannot make a file name from {text!r}")
    return name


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


# --- cost -------------------------------------------------------------------------------------


def _cents(value: Decimal) -> Decimal:
    return value.quantize(Decimal("0.01"), rounding=ROUND_HALF_UP)


def cost_estimate(config: HitsConfig, n_hits: int) -> dict[str, Any]:
    """Rewards, MTurk fees and the hourly pay implied at ``seconds_per_pair``; a warning under the fair rate."""
    return pay_estimate(
        reward_usd=config.reward_usd,
        assignments=config.assignments,
        units_per_hit=config.pairs_per_hit,
        seconds_per_unit=config.seconds_per_pair,
        fair_hourly_usd=config.fair_hourly_usd,
        n_hits=n_hits,
    )


def pay_estimate(
    *,
    reward_usd: float,
    assignments: int,
    units_per_hit: int,
    seconds_per_unit: float,
    fair_hourly_usd: float,
    n_hits: int,
    unit: str = "pair",
) -> dict[str, Any]:
    """The cost of a batch of ``n_hits`` HITs of ``units_per_hit`` units (``unit`` names them:
    "pair" for write batches, "unit" for verify batches): rewards, MTurk fees (``FEE_RULE``), the
    hourly pay implied at ``seconds_per_unit`` and, under ``fair_hourly_usd``, a warning naming
    the reward that would meet it."""
    reward = _cents(Decimal(str(reward_usd)))
    fee_rate = Decimal("0.40") if assignments >= 10 else Decimal("0.20")
    fee = max(Decimal("0.01"), _cents(reward * fee_rate))
    total_assignments = n_hits * assignments
    seconds_per_assignment = seconds_per_unit * units_per_hit
    hourly = float(reward) * 3600.0 / seconds_per_assignment
    fair = Decimal(str(fair_hourly_usd))
    fair_reward = (fair * Decimal(str(seconds_per_assignment)) / Decimal(3600)).quantize(
        Decimal("0.01"), rounding=ROUND_CEILING
    )
    warning = None
    if hourly < fair_hourly_usd:
        warning = (
            f"a reward of ${reward} for {units_per_hit} {unit}(s) at {seconds_per_unit:g} s per {unit} "
            f"pays ${hourly:.2f}/h, under the fair rate of ${fair}/h ({FAIR_RATE_SOURCE}); "
            f"a reward of at least ${fair_reward} per assignment would meet it"
        )
    return {
        "currency": "USD",
        "reward_per_assignment": float(reward),
        "assignments_per_hit": assignments,
        "hits": n_hits,
        "assignments": total_assignments,
        "rewards_total": float(reward * total_assignments),
        "fee_rule": FEE_RULE,
        "fee_rate": float(fee_rate),
        "fee_per_assignment": float(fee),
        "fees_total": float(fee * total_assignments),
        "total": float((reward + fee) * total_assignments),
        f"seconds_per_{unit}": seconds_per_unit,
        "seconds_per_assignment": seconds_per_assignment,
        "hourly_pay_usd": round(hourly, 2),
        "fair_hourly_usd": fair_hourly_usd,
        "fair_rate_source": FAIR_RATE_SOURCE,
        "reward_for_fair_pay": float(fair_reward),
        "warning": warning,
    }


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


# --- images ------------------------------------------------------------------------------------


def outline_target(image: np.ndarray, box: tuple[int, int, int, int] | None, point: tuple[float, float]) -> np.ndarray:
    """A copy of ``image`` with a yellow, dark-edged rectangle around ``box`` (x1, y1 exclusive).

    Where the object is hidden (no box) a circle marks its projected position ``point``.
    """
    out = image.copy()
    h, w = out.shape[:2]
    thickness = max(2, round(min(w, h) / 160))
    pad = thickness + 1
    if box is not None:
        x0, y0, x1, y1 = box
        p0 = (max(0, x0 - pad), max(0, y0 - pad))
        p1 = (min(w - 1, x1 - 1 + pad), min(h - 1, y1 - 1 + pad))
        cv2.rectangle(out, p0, p1, _OUTLINE_DARK, thickness + 2, cv2.LINE_AA)
        cv2.rectangle(out, p0, p1, _OUTLINE_BGR, thickness, cv2.LINE_AA)
    else:
        centre = (int(round(min(max(point[0], 0), w - 1))), int(round(min(max(point[1], 0), h - 1))))
        radius = max(6, round(min(w, h) * 0.06))
        cv2.circle(out, centre, radius, _OUTLINE_DARK, thickness + 2, cv2.LINE_AA)
        cv2.circle(out, centre, radius, _OUTLINE_BGR, thickness, cv2.LINE_AA)
    return out


def _write_outlined(
    ws: Workspace, source: str, box: tuple[int, int, int, int] | None, point: tuple[float, float], dest: Path
) -> None:
    image = cv2.imdecode(np.frombuffer(image_store(ws).read(source), np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise HitsError(f"cannot decode the image {source} of the workspace {ws.root}")
    ext = dest.suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext in (".jpg", ".jpeg") else []
    ok, data = cv2.imencode(ext, outline_target(image, box, point), params)
    if not ok:
        raise HitsError(f"cannot encode {dest.name}")
    dest.write_bytes(data.tobytes())


# --- gold checks -------------------------------------------------------------------------------


def _object_words(row: Mapping[str, Any]) -> dict[str, Any]:
    kind = row["kind"]
    return {
        "obj_index": row["obj_index"],
        "kind": kind,
        "colour": row["colour"],
        "size": row["size"],
        "name": row["name"],
        "words": [kind, *kind_synonyms(kind)],
    }


def gold_checks(con, tasks: Iterable[Candidate]) -> dict[str, dict[str, Any]]:
    """What a correct answer to each gold task must name: the target, the relation, the reference."""
    checks = {}
    for c in tasks:
        program = Program.from_json(c.program)
        rows = con.execute(
            "SELECT obj_index, kind, colour, size, name FROM objects WHERE scene_id = ? ORDER BY obj_index",
            [c.scene_id],
        ).fetchall()
        objects = {r[0]: dict(zip(("obj_index", "kind", "colour", "size", "name"), r)) for r in rows}
        clause = program.clauses[0]
        checks[c.task_id] = {
            "target": _object_words(objects[program.target]),
            "relation": clause.relation,
            "relation_words": list(RELATION_PHRASES[clause.relation]),
            "reference": _object_words(objects[clause.refs[0]]),
        }
    return checks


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
            _write_outlined(ws, c.before_path, c.before_box, c.before_uv, folder / unit["before"])
            _write_outlined(ws, c.after_path, c.after_box, c.after_uv, folder / unit["after"])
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


__all__ = [
    "CATEGORIES",
    "EXAMPLE",
    "GOLD_RELATIONS",
    "BatchSummary",
    "Candidate",
    "HitsError",
    "batch_workspace",
    "build_batch",
    "category_tag",
    "choose_tasks",
    "cost_estimate",
    "folder_reference",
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
    "workspace_reference",
    "write_manifest",
]
