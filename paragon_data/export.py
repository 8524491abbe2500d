"""``export``: the dataset out of paragon, as one Parquet or JSON-lines file or a Hugging Face folder.

Every format holds the same rows, one per task: the task (ids, category, comp_star, ambiguous,
the structured split, the human split), the program in object indices (``target_index``,
``clauses``) and in words (``program_text``), the objects of the scene (catalog id and name,
kind, colour, size, table position, box and visible pixels before and after), the camera
(intrinsics, pose and matrices), the target's before/after positions, and ``instructions``: a
list of ``{instruction_id, text, source, split, worker_id, batch_id, gold, qc_decision,
qc_reasons}``, the templated ones (``source = 'template'``, structured split, no decision) and
every collected one QC decided (``human`` / ``simulated``, their human split, NULL until
``split``; filter on ``qc_decision = 'approve'`` for the clean set). Tasks without any
instruction are left out. A reader needs no paragon:

    duckdb -c "SELECT task_id, unnest(instructions).text FROM 'dataset.parquet'"

The Parquet and JSON-lines files name their images by paths relative to the workspace. The
Hugging Face folder (``--format hf``) stands alone: ``data/<split>-00000-of-00001.parquet`` per
structured split with the before/after images embedded as ``Image`` features (the features are
in each file's ``huggingface`` schema metadata, which ``datasets`` reads), and a dataset card
``README.md`` with the Hub's YAML header (splits and sizes, features, a licence for the owner to
set) and the provenance, QC summary and simulated share. ``datasets.load_dataset("parquet",
data_dir=DIR)`` reads it without paragon.

Worker ids: ``--anonymize`` (always on for ``hf``, which is made to be shared) replaces every
worker id with ``W`` + the first 16 hex digits of ``sha256(salt || worker_id)``: stable across
exports with the same salt, so one worker's answers stay linked, but not reversible without it.
The salt is made once per workspace and kept in ``workspace_secrets`` (key ``export_salt``), or
given with ``--salt``.
"""

from __future__ import annotations

import json
import secrets
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from paragon_data import __version__
from paragon_data.instructions import RELATION_PHRASES
from paragon_data.storage import image_store
from paragon_data.workspace import Workspace, WorkspaceError

__all__ = ["ExportSummary", "export_dataset", "workspace_salt", "FORMATS", "hf_features"]

FORMATS = ("parquet", "jsonl", "hf")
IMAGE_COLUMNS = ("before_image", "after_image")
HF_ROWS_PER_GROUP = 100  # rows of embedded images per Parquet row group (as datasets writes them)
HF_CARD = "README.md"


@dataclass
class ExportSummary:
    path: Path
    format: str
    tasks: int
    instructions: int
    anonymized: bool
    splits: dict[str, int] = field(default_factory=dict)  # rows per structured split (hf)


def workspace_salt(con) -> str:
    """The workspace's anonymisation salt, made (and stored) on first use."""
    row = con.execute("SELECT value FROM workspace_secrets WHERE key = 'export_salt'").fetchone()
    if row:
        return row[0]
    salt = secrets.token_hex(16)
    con.execute("INSERT INTO workspace_secrets VALUES ('export_salt', ?)", [salt])
    return salt


def _sql_str(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _relation_words() -> str:
    """A DuckDB MAP from relation name to its plain phrase ("left" -> "to the left of")."""
    pairs = ", ".join(f"{_sql_str(r)}: {_sql_str(words[0])}" for r, words in RELATION_PHRASES.items())
    return f"MAP {{{pairs}}}"


def _camera_struct() -> str:
    """The stored camera JSON (``scenes.camera``) as a typed struct."""
    vectors = ("eye", "target", "up")
    fields = [f"{v} := CAST(s.camera->'{v}' AS DOUBLE[])" for v in vectors]
    fields += [f"{k} := CAST(s.camera->>'{k}' AS DOUBLE)" for k in ("fov_deg", "near", "far")]
    fields += [f"{k} := CAST(s.camera->>'{k}' AS INTEGER)" for k in ("width", "height")]
    fields += ["intrinsics := CAST(s.camera->'intrinsics' AS DOUBLE[][])"]
    fields += [f"{k} := CAST(s.camera->'{k}' AS DOUBLE[])" for k in ("view_matrix", "projection_matrix")]
    fields += ["frame_right := s.frame_right", "frame_away := s.frame_away"]
    return "CASE WHEN s.scene_id IS NULL THEN NULL ELSE struct_pack(" + ", ".join(fields) + ") END"


def _rows_query(worker: str) -> str:
    """One row per task with instructions; ``worker`` is the SQL of the worker id to export."""
    return f"""
        WITH collected AS (
            SELECT a.task_id, a.answer_id AS instruction_id, a.text, a.source, hs.split,
                   {worker} AS worker_id, a.batch_id, a.gold, d.decision AS qc_decision, d.reasons AS qc_reasons
            FROM answers a JOIN qc_answer_decisions d USING (answer_id)
            LEFT JOIN human_split_scenes hs ON hs.scene_id = a.scene_id
        ), template AS (
            SELECT i.task_id, i.instruction_id, i.text, i.source, t.split, NULL::VARCHAR AS worker_id,
                   NULL::VARCHAR AS batch_id, false AS gold, NULL::VARCHAR AS qc_decision,
                   NULL::VARCHAR AS qc_reasons
            FROM instructions i JOIN tasks t USING (task_id)
        ), ins AS (
            SELECT task_id, list({{'instruction_id': instruction_id, 'text': text, 'source': source,
                                  'split': split, 'worker_id': worker_id, 'batch_id': batch_id, 'gold': gold,
                                  'qc_decision': qc_decision, 'qc_reasons': qc_reasons}}
                                 ORDER BY source DESC, instruction_id) AS instructions
            FROM (SELECT * FROM template UNION ALL SELECT * FROM collected)
            GROUP BY task_id
        ), objs AS (
            SELECT t.task_id,
                   list({{'index': o.obj_index, 'catalog_id': o.catalog_id, 'name': o.name, 'kind': o.kind,
                         'colour': o.colour, 'size': o.size, 'x': o.x, 'y': o.y, 'dims': o.dims,
                         'is_target': o.is_target,
                         'box_before': CASE WHEN bb.image_id IS NULL THEN NULL ELSE [bb.x0, bb.y0, bb.x1, bb.y1] END,
                         'pixels_before': coalesce(bb.pixels, 0),
                         'box_after': CASE WHEN ba.image_id IS NULL THEN NULL ELSE [ba.x0, ba.y0, ba.x1, ba.y1] END,
                         'pixels_after': coalesce(ba.pixels, 0)}}
                        ORDER BY o.obj_index) AS objects,
                   map_from_entries(list((o.obj_index, o.name))) AS names
            FROM tasks t JOIN objects o USING (scene_id)
            LEFT JOIN boxes bb ON bb.image_id = t.task_id || '-before' AND bb.obj_index = o.obj_index
            LEFT JOIN boxes ba ON ba.image_id = t.task_id || '-after' AND ba.obj_index = o.obj_index
            GROUP BY t.task_id
        ), cl AS (
            SELECT c.task_id,
                   list({{'relation': c.relation,
                         'refs': CASE WHEN c.ref_2 IS NULL THEN [c.ref_1] ELSE [c.ref_1, c.ref_2] END,
                         'candidates': CASE WHEN c.ref_2 IS NULL THEN [c.ref_1_candidates]
                                            ELSE [c.ref_1_candidates, c.ref_2_candidates] END}}
                        ORDER BY c.clause_index) AS clauses,
                   string_agg({_relation_words()}[c.relation] || ' the ' || objs.names[c.ref_1]
                              || ' (object ' || c.ref_1 || ')'
                              || coalesce(' and the ' || objs.names[c.ref_2] || ' (object ' || c.ref_2 || ')', ''),
                              ' and ' ORDER BY c.clause_index) AS words
            FROM task_clauses c JOIN objs USING (task_id)
            GROUP BY c.task_id
        )
        SELECT t.task_id, t.scene_id, t.category, t.comp_star, t.ambiguous, t.split AS structured_split,
               hs.split AS human_split, t.signature, t.n_relations, t.relation_1, t.relation_2, t.relation_3,
               CAST(t.program AS VARCHAR) AS program, t.target_index, cl.clauses,
               'move the ' || objs.names[t.target_index] || ' (object ' || t.target_index || ') ' || cl.words
                   AS program_text,
               t.before_x, t.before_y, t.after_x, t.after_y, t.before_u, t.before_v, t.after_u, t.after_v,
               objs.objects, {_camera_struct()} AS camera,
               (SELECT path FROM images WHERE image_id = t.task_id || '-before') AS before_image,
               (SELECT path FROM images WHERE image_id = t.task_id || '-after') AS after_image,
               ins.instructions
        FROM tasks t JOIN ins USING (task_id)
        LEFT JOIN human_split_scenes hs ON hs.scene_id = t.scene_id
        LEFT JOIN scenes s ON s.scene_id = t.scene_id
        LEFT JOIN objs USING (task_id)
        LEFT JOIN cl USING (task_id)
        ORDER BY t.split, t.task_id"""


def _check_out(out: Path, fmt: str) -> None:
    """Refuse an ``--out`` that names the wrong kind of thing, before anything is written."""
    if fmt == "hf":
        if out.exists() and not out.is_dir():
            raise WorkspaceError(f"--out {out} is a file: --format hf writes a folder")
        if out.is_dir() and any(out.iterdir()) and not (out / HF_CARD).is_file():
            raise WorkspaceError(f"--out {out} is a folder that holds something other than an export: give a new one")
    elif out.is_dir():
        raise WorkspaceError(f"--out {out} is a folder: give a file name, e.g. {out / f'dataset.{fmt}'}")


def export_dataset(
    workspace: Workspace, fmt: str, out: Path | None = None, anonymize: bool = False, salt: str | None = None
) -> ExportSummary:
    """Write the dataset to ``out`` (default ``WS/exports/dataset.<parquet|jsonl>`` or ``WS/exports/hf``),
    atomically: a reader sees the previous export or the new one, never half of one."""
    if fmt not in FORMATS:
        raise ValueError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    anonymize = anonymize or fmt == "hf"
    default = "hf" if fmt == "hf" else f"dataset.{fmt}"
    out = Path(out) if out is not None else workspace.root / "exports" / default
    _check_out(out, fmt)
    out.parent.mkdir(parents=True, exist_ok=True)
    with workspace.connect() as con:
        if anonymize:
            key = salt if salt is not None else workspace_salt(con)
            hashed = f"'W' || left(sha256({_sql_str(key)} || a.worker_id), 16)"
            worker = f"CASE WHEN a.worker_id IS NULL THEN NULL ELSE {hashed} END"
        else:
            worker = "a.worker_id"
        query = _rows_query(worker)
        ((tasks, instructions),) = con.execute(
            f"SELECT count(*), coalesce(sum(len(instructions)), 0) FROM ({query})"
        ).fetchall()
        if fmt == "hf":
            if not tasks:
                raise WorkspaceError("nothing to export: no task has an instruction yet (run paragon-data generate)")
            splits = _write_hf(workspace, con, query, out)
        else:
            splits = {}
            tmp = out.with_name(f".{out.name}.tmp")
            options = "FORMAT parquet" if fmt == "parquet" else "FORMAT json"
            con.execute(f"COPY ({query}) TO {_sql_str(str(tmp))} ({options})")
            tmp.replace(out)
    return ExportSummary(out, fmt, tasks, instructions, anonymize, splits)


# --- the Hugging Face folder -------------------------------------------------------------------

_VALUE_TYPES = {
    pa.string(): "string",
    pa.large_string(): "large_string",
    pa.bool_(): "bool",
    pa.int32(): "int32",
    pa.int64(): "int64",
    pa.float32(): "float32",
    pa.float64(): "float64",
}


def _feature(arrow_type: pa.DataType) -> dict:
    """The ``datasets`` feature (its JSON form) of an Arrow type."""
    if pa.types.is_struct(arrow_type):
        return {f.name: _feature(f.type) for f in arrow_type}
    if pa.types.is_list(arrow_type) or pa.types.is_large_list(arrow_type):
        return {"feature": _feature(arrow_type.value_type), "_type": "List"}
    if arrow_type not in _VALUE_TYPES:
        raise TypeError(f"no datasets feature for Arrow type {arrow_type}")
    return {"dtype": _VALUE_TYPES[arrow_type], "_type": "Value"}


def hf_features(schema: pa.Schema) -> dict:
    """The features of an export's rows as ``datasets`` stores them (``Features.to_dict()``)."""
    return {f.name: {"_type": "Image"} if f.name in IMAGE_COLUMNS else _feature(f.type) for f in schema}


def _yaml_feature(feature: dict) -> dict:
    """One feature in the dataset card's YAML form (as ``datasets`` writes ``dataset_info``)."""
    kind = feature.get("_type")
    if kind == "Value":
        return {"dtype": feature["dtype"]}
    if kind == "Image":
        return {"dtype": "image"}
    if kind == "List":
        inner = _yaml_feature(feature["feature"])
        simple = list(inner) == ["dtype"] and not isinstance(inner["dtype"], dict)
        return {"list": inner["dtype"] if simple else inner.get("struct", inner)}
    return {"struct": [{"name": name, **_yaml_feature(sub)} for name, sub in feature.items()]}


_IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _with_images(workspace: Workspace, batch: pa.RecordBatch) -> pa.RecordBatch:
    """``batch`` with its image paths replaced by the images' bytes (``Image`` features)."""
    columns, names = [], []
    for name in batch.schema.names:
        column = batch.column(name)
        if name in IMAGE_COLUMNS:
            column = pa.array([_image_cell(workspace, path) for path in column.to_pylist()], type=_IMAGE_TYPE)
        columns.append(column)
        names.append(name)
    return pa.RecordBatch.from_arrays(columns, names=names)


def _image_cell(workspace: Workspace, path: str | None) -> dict | None:
    if path is None:
        return None
    return {"bytes": image_store(workspace).read(path), "path": PurePosixPath(path).name}


def _write_hf(workspace: Workspace, con, query: str, out: Path) -> dict[str, int]:
    """Write the folder beside ``out`` and swap it into place; returns the rows per split."""
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    try:
        (staging / "data").mkdir()
        reader = con.sql(query).to_arrow_reader(HF_ROWS_PER_GROUP)
        schema = pa.schema(
            [pa.field(f.name, _IMAGE_TYPE if f.name in IMAGE_COLUMNS else f.type) for f in reader.schema]
        )
        features = hf_features(reader.schema)
        schema = schema.with_metadata({"huggingface": json.dumps({"info": {"features": features}})})
        writers: dict[str, pq.ParquetWriter] = {}
        rows: dict[str, int] = {}
        for batch in reader:
            for split in sorted(set(batch.column("structured_split").to_pylist())):
                part = batch.filter(pc.equal(batch.column("structured_split"), split))
                if split not in writers:
                    path = staging / "data" / f"{split}-00000-of-00001.parquet"
                    writers[split] = pq.ParquetWriter(path, schema)
                writers[split].write_batch(_with_images(workspace, part).cast(schema))
                rows[split] = rows.get(split, 0) + part.num_rows
        for writer in writers.values():
            writer.close()
        sizes = {s: (staging / "data" / f"{s}-00000-of-00001.parquet").stat().st_size for s in rows}
        card = dataset_card(_card_facts(con), features, rows, sizes)
        (staging / HF_CARD).write_text(card, encoding="utf-8")
        _swap_into_place(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return rows


def _swap_into_place(staging: Path, out: Path) -> None:
    """Replace the folder ``out`` (if any) by ``staging`` with renames, the old one removed last."""
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{secrets.token_hex(4)}")
        out.rename(old)
    staging.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@dataclass
class CardFacts:
    """What the dataset card reports about where the data came from and how it was cleaned."""

    runs: list[tuple[str, int, int]]  # (run_id, seed, scenes)
    sources: dict[str, int]  # exported instructions per source
    decisions: dict[str, int]  # QC decisions of the exported collected instructions
    renderers: list[str]
    image_size: tuple[int, int] | None


def _card_facts(con) -> CardFacts:
    runs = con.execute(
        "SELECT r.run_id, r.seed, count(s.scene_id) FROM generation_runs r LEFT JOIN scenes s USING (run_id) "
        "GROUP BY ALL ORDER BY r.run_id"
    ).fetchall()
    sources = dict(
        con.execute(
            "SELECT source, count(*) FROM (SELECT source FROM instructions UNION ALL SELECT a.source FROM answers a "
            "JOIN qc_answer_decisions USING (answer_id)) GROUP BY 1 ORDER BY 1"
        ).fetchall()
    )
    decisions = dict(con.execute("SELECT decision, count(*) FROM qc_answer_decisions GROUP BY 1 ORDER BY 1").fetchall())
    renderers = [r for (r,) in con.execute("SELECT DISTINCT renderer FROM images ORDER BY 1").fetchall()]
    size = con.execute("SELECT width, height FROM images GROUP BY ALL ORDER BY count(*) DESC LIMIT 1").fetchone()
    return CardFacts(runs, sources, decisions, renderers, tuple(size) if size else None)


def _size_category(n: int) -> str:
    for limit, name in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M")):
        if n < limit:
            return name
    return "n>1M"


def dataset_card(facts: CardFacts, features: dict, rows: dict[str, int], sizes: dict[str, int]) -> str:
    """The card: the Hub's YAML header, then what the data is, where it came from and how it was cleaned."""
    import yaml

    total = sum(rows.values())
    header = {
        "license": "other",
        "pretty_name": "paragon object-placement pairs",
        "language": ["en"],
        "task_categories": ["robotics"],
        "tags": ["spatial-relations", "object-placement", "pybullet", "synthetic"],
        "size_categories": [_size_category(total)],
        "configs": [
            {
                "config_name": "default",
                "data_files": [{"split": s, "path": f"data/{s}-*.parquet"} for s in sorted(rows)],
            }
        ],
        "dataset_info": {
            "features": [{"name": name, **_yaml_feature(f)} for name, f in features.items()],
            "splits": [{"name": s, "num_bytes": sizes[s], "num_examples": rows[s]} for s in sorted(rows)],
            "download_size": sum(sizes.values()),
            "dataset_size": sum(sizes.values()),
        },
    }
    collected = {k: v for k, v in facts.sources.items() if k != "template"}
    n_collected = sum(collected.values())
    simulated = collected.get("simulated", 0)
    share = f"{100 * simulated / n_collected:.1f}%" if n_collected else "none collected"
    size = f"{facts.image_size[0]}x{facts.image_size[1]}" if facts.image_size else "-"
    lines = [
        "---",
        "# license: set the licence you release this data under (an SPDX id such as cc-by-4.0), not 'other'",
        yaml.safe_dump(header, sort_keys=False, allow_unicode=True).rstrip(),
        "---",
        "",
        "# paragon object-placement pairs",
        "",
        "Tabletop scenes simulated in PyBullet, one object moved to a place described by spatial relations,",
        "rendered before and after, with the instructions that describe the move. One row per pair:",
        "`before_image` / `after_image`, the scene's `objects` (catalog name, kind, colour, size, table",
        "position in metres, pixel box `[x0, y0, x1, y1]` and visible pixels before and after), the `camera`",
        "(intrinsics, pose, OpenGL view and projection matrices), the program in object indices",
        "(`target_index`, `clauses`) and in words (`program_text`), and `instructions`, each with its",
        "`source`, `split`, `qc_decision` and a salted hash of its `worker_id`.",
        "",
        "```python",
        "from datasets import load_dataset",
        'ds = load_dataset("parquet", data_dir="PATH/TO/THIS/FOLDER")',
        "```",
        "",
        "## Splits",
        "",
        "| split | pairs | bytes |",
        "|---|---|---|",
        *(f"| {s} | {rows[s]} | {sizes[s]} |" for s in sorted(rows)),
        "",
        "The splits are the structured ones (by scene; held-out relation compositions, `comp_star`, and",
        "colours only in test). Collected instructions also carry their human split (`human_split`,",
        "`instructions.split`: train / val / test by scene, empty until one was made).",
        "",
        "## Provenance",
        "",
        f"Made with paragon {__version__}; images {size} from PyBullet's "
        f"{' and '.join(facts.renderers) or '-'} renderer.",
        "",
        "| generation run | seed | scenes |",
        "|---|---|---|",
        *(f"| {run} | {seed} | {n} |" for run, seed, n in facts.runs),
        "",
        "## Instructions and quality control",
        "",
        "| source | instructions |",
        "|---|---|",
        *(f"| {s} | {n} |" for s, n in facts.sources.items()),
        "",
        f"Simulated share of the collected instructions: {share} (`source = 'simulated'`: written by",
        "paragon's simulated crowd, not by people). Templated instructions (`source = 'template'`) are",
        "generated from the program.",
        "",
        "QC decisions of the collected instructions: "
        + (", ".join(f"{d} {n}" for d, n in facts.decisions.items()) or "none yet")
        + ". Keep `qc_decision = 'approve'` for the clean set.",
        "",
        "## Licence",
        "",
        "Set `license` in the header above before you share this folder.",
        "",
    ]
    return "\n".join(lines)
