"""Loading staged files into the workspace: transactional, idempotent, lossless.

One transaction per file, on the rows ``parse.stage_file`` staged and typed (scratch tables,
``scratch``):

1. **the source**: the file itself is stored in the workspace (``sources.store_source``, written
   while DuckDB types the rows, before the transaction), the lossless copy of every row; the
   database refers to a row by (file sha256, row number). Content-addressed: a file whose
   transaction fails leaves at most that copy, which nothing refers to.
2. **assignments**: keyed by AssignmentId. The last row of an assignment in the file is its
   version there; rows of one assignment that disagree on the answers, worker or HIT refuse the
   file (``_check_repeats``), and exact repeats are read once. A version not seen before is *new*
   (inserted) or *updated* (it replaces the stored one: Submitted -> Approved); a Submitted
   version seen after an Approved/Rejected one is *stale*: kept in ``assignment_history`` with
   ``applied = false``, not applied. Every distinct version goes to ``assignment_history``; a file
   ingested twice, or one overlapping an earlier download, adds nothing.
3. **answers**: pair k of an assignment (fields ``task_id_k``, ``instruction_k``, ``seconds_k``,
   ``pasted_k`` from ``Answer.taskAnswers`` JSON, flattened ``Answer.*`` columns, or, for the task
   id, ``Input.task_id_k``, in that order of precedence) is mapped to its task (``tasks``) and batch
   (answer or Input ``batch_id``, the ``paragon:<channel>:<batch_id>`` RequesterAnnotation, or the
   HIT's units in ``hit_units``). What cannot be mapped goes to ``ingest_quarantine`` with the
   reason and the file line; quarantined answers are mapped again whenever their file is ingested
   again.
4. **verifications**: a row of a verify batch (``hit_batches.kind = 'verify'``) has no pairs
   (its ``Input.task_id_k`` columns name units, never answers) but one unit per ``verify_units``
   row of its HIT (``click_x_k``, ``click_y_k``, ``verdict_k``,
   ``reason_k``, ``seconds_k``): ``paragon_data.verification`` scores each click and stores it in
   ``verifications``, bad units in ``ingest_quarantine``, in the same transaction.

Any error rolls the whole file back. Source and channel: ``simulated`` for rows annotated
``paragon:simulated:`` or from ``SIM`` workers; otherwise ``human``, channel ``serve`` for
``paragon:serve:`` rows and ``mturk`` for everything else.
"""

from __future__ import annotations

import json
import re
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable

import duckdb

from paragon_data import scratch, verification
from paragon_data.ingest.mturk_values import sql_fast_time, sql_macros
from paragon_data.ingest.parse import ROW, STAGE, IngestError, StagedFile, stage_file, stage_line_numbers
from paragon_data.ingest.sources import store_source
from paragon_data.workspace import table_exists

__all__ = ["FileSummary", "ingest_files", "ingest_file"]

_PAIR_FIELD = re.compile(r"^(task_id|instruction|seconds|pasted)_(\d+)$")
_STATUS_RANK = "CASE {} WHEN 'Approved' THEN 2 WHEN 'Rejected' THEN 2 WHEN 'Submitted' THEN 1 ELSE 0 END"
RATE_COLUMNS = ("LifetimeApprovalRate", "Last30DaysApprovalRate", "Last7DaysApprovalRate")
TIME_COLUMNS = {
    "accept_time": "AcceptTime",
    "submit_time": "SubmitTime",
    "auto_approval_time": "AutoApprovalTime",
    "approval_time": "ApprovalTime",
    "rejection_time": "RejectionTime",
}


@dataclass
class FileSummary:
    """What ingesting one file did."""

    file: str
    sha256: str
    format: str
    rows: int
    assignments_new: int = 0
    assignments_updated: int = 0
    assignments_unchanged: int = 0
    assignments_stale: int = 0
    answers: int = 0  # answers of this file's assignments now in the answers table
    answers_new: int = 0
    quarantined: int = 0  # quarantine entries for this file's rows
    verifications: int = 0  # verify units of this file's assignments now in the verifications table
    verifications_new: int = 0
    unparsed_values: int = 0  # non-empty times/rewards/rates that did not parse (kept raw)
    stored_path: str = ""  # the workspace's byte-for-byte copy of the file
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def _q(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _ident(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _col(columns: set[str], name: str) -> str:
    """The staged column ``name`` as an expression (NULL when the file lacks it)."""
    return f"nullif(trim({_ident(name)}), '')" if name in columns else "CAST(NULL AS VARCHAR)"


def ingest_files(con: duckdb.DuckDBPyConnection, paths: Iterable[Path], root: Path) -> list[FileSummary]:
    """Ingest each file in its own transaction; stops at the first file that fails (earlier ones stay)."""
    return [ingest_file(con, Path(p), root=root) for p in paths]


def ingest_file(con: duckdb.DuckDBPyConnection, path: Path, root: Path) -> FileSummary:
    """Ingest one file into the workspace at ``root`` in one transaction; on any error the database is as it was.

    Raises:
        IngestError: the file is malformed (names file, line and column).
    """
    started = time.perf_counter()
    con.execute(sql_macros())
    try:
        # Staging and mapping only make scratch tables: a failed read must not abort the
        # transaction, and they are built faster outside one.
        staged = stage_file(con, path)
        with ThreadPoolExecutor(max_workers=1) as pool:
            # The copy is written while DuckDB types the rows (a file write lets go of the GIL).
            stored = pool.submit(store_source, root, staged.name, staged.sha256, staged.data)
            positions = _build_rows(con, staged, set(staged.columns))
            _check_repeats(con, staged)
            verification.stage_verify_rows(con)
            _build_pairs(con, positions)
            stored_path = stored.result()
        con.execute("BEGIN TRANSACTION")
        try:
            summary = _load_staged(con, staged, root, stored_path)
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise
    finally:
        scratch.drop(con, STAGE, "ingest_rows", "ingest_pairs", "ingest_current", "ingest_verify_rows")
        for table in (
            "ingest_mapped",
            "ingest_old_quarantine",
            "ingest_lines",
        ):
            con.execute(f"DROP TABLE IF EXISTS temp.{table}")
    summary.seconds = round(time.perf_counter() - started, 4)
    return summary


def _display_path(path: Path, root: Path) -> str:
    path = path.resolve()
    try:
        return path.relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(path)


def _load_staged(con: duckdb.DuckDBPyConnection, staged: StagedFile, root: Path, stored_path: str) -> FileSummary:
    now = datetime.now(timezone.utc).replace(tzinfo=None)
    summary = FileSummary(file=staged.name, sha256=staged.sha256, format=staged.format, rows=staged.n_rows)
    summary.notes.extend(staged.notes)
    summary.unparsed_values = con.execute("SELECT coalesce(sum(_unparsed), 0) FROM ingest_rows").fetchone()[0]

    summary.stored_path = stored_path

    rank_new, rank_old = _STATUS_RANK.format("c.status"), _STATUS_RANK.format("a.status")
    scratch.keep(
        con,
        "ingest_current",
        f"""SELECT c.*, a.first_ingested_at AS _first_ingested_at, coalesce(b.batch_id, vr.batch_id) AS batch_id,
                   coalesce(b.n_pairs, vr.n_units, 0) AS n_pairs,
                   CASE WHEN a.assignment_id IS NULL THEN 'new'
                        WHEN a.version_hash = c._version THEN 'unchanged'
                        WHEN c._version IN (SELECT version_hash FROM assignment_history h
                                            WHERE h.assignment_id = c.assignment_id) THEN 'seen'
                        WHEN {rank_new} >= {rank_old} THEN 'updated'
                        ELSE 'stale' END AS _outcome
            FROM (SELECT COLUMNS(lambda name: NOT regexp_matches(name, '^_p[0-9]+_')) FROM ingest_rows
                  WHERE _row_number IN {_last_rows("assignment_id")}) c  -- the pairs stay in ingest_rows
            LEFT JOIN assignments a USING (assignment_id)
            LEFT JOIN (SELECT _row_number, min(batch_id) AS batch_id, count(*) FILTER (WHERE position > 0) AS n_pairs
                       FROM ingest_pairs GROUP BY 1) b USING (_row_number)
            LEFT JOIN ingest_verify_rows vr USING (_row_number)""",
    )
    outcomes = dict(con.execute("SELECT _outcome, count(*) FROM ingest_current GROUP BY 1").fetchall())
    summary.assignments_new = outcomes.get("new", 0)
    summary.assignments_updated = outcomes.get("updated", 0)
    summary.assignments_unchanged = outcomes.get("unchanged", 0) + outcomes.get("seen", 0)
    summary.assignments_stale = outcomes.get("stale", 0)

    # History: every version not seen before, in file order.
    con.execute(
        f"""INSERT INTO assignment_history
           SELECT r.assignment_id,
                  coalesce(m.version, 0) + row_number() OVER (PARTITION BY r.assignment_id ORDER BY r._row_number),
                  r._version, r.status, r.approval_time, r.rejection_time, r.requester_feedback, ?,
                  r._row_number, coalesce(c._outcome IN ('new', 'updated') AND c._row_number = r._row_number, false), ?
           FROM (SELECT * FROM ingest_rows
                 WHERE _row_number IN {_last_rows("assignment_id, _version")}) r
           LEFT JOIN ingest_current c USING (assignment_id)
           LEFT JOIN (SELECT assignment_id, max(version) AS version FROM assignment_history GROUP BY 1) m
             USING (assignment_id)
           WHERE c._outcome <> 'unchanged'
             AND NOT EXISTS (SELECT 1 FROM assignment_history h
                             WHERE h.assignment_id = r.assignment_id AND h.version_hash = r._version)""",
        [staged.sha256, now],
    )

    # Assignments: insert new versions, replace updated ones.
    con.execute(
        "DELETE FROM assignments WHERE assignment_id IN "
        "(SELECT assignment_id FROM ingest_current WHERE _outcome = 'updated')"
    )
    con.execute(
        """INSERT INTO assignments
           SELECT assignment_id, hit_id, hit_type_id, batch_id, worker_id, status, title, reward_usd,
                  requester_annotation, accept_time, submit_time, auto_approval_time, approval_time,
                  rejection_time, requester_feedback, work_time_seconds, lifetime_approval_rate,
                  lifetime_approved, lifetime_total, last30_approval_rate, last7_approval_rate, channel, source,
                  n_pairs, _version, ?, _row_number, coalesce(_first_ingested_at, ?), ?
           FROM ingest_current WHERE _outcome IN ('new', 'updated')""",
        [staged.sha256, now, now],
    )

    # Answers and quarantine: redone for every assignment whose stored version is this file's
    # (so quarantined answers are mapped again), added for new ones.
    con.execute(
        """CREATE TEMP TABLE ingest_mapped AS
           SELECT assignment_id, _outcome FROM ingest_current WHERE _outcome IN ('new', 'updated', 'unchanged')"""
    )
    redo = "(SELECT assignment_id FROM ingest_mapped WHERE _outcome <> 'new')"
    before = con.execute(f"SELECT count(*) FROM answers WHERE assignment_id IN {redo}").fetchone()[0]
    if before:
        con.execute(f"DELETE FROM answers WHERE assignment_id IN {redo}")
    row_keys = "(SELECT 'row:' || _row_key FROM ingest_rows WHERE assignment_id IS NULL)"
    con.execute(
        f"""CREATE TEMP TABLE ingest_old_quarantine AS
            SELECT quarantine_key, position, quarantined_at FROM ingest_quarantine
            WHERE quarantine_key IN {redo} OR quarantine_key IN {row_keys}"""
    )
    con.execute(f"DELETE FROM ingest_quarantine WHERE quarantine_key IN {redo} OR quarantine_key IN {row_keys}")
    summary.answers = con.execute(
        """INSERT INTO answers
           SELECT p.assignment_id || '-' || CAST(p.position AS VARCHAR), p.assignment_id, p.position, p.task_id,
                  p.scene_id, p.batch_id, p.map_hit_id, p.worker_id, p.instruction, p.seconds, p.pasted, p.gold,
                  p.source, p.channel
           FROM ingest_pairs p JOIN ingest_current c USING (_row_number)
           WHERE p.reason IS NULL AND c._outcome IN ('new', 'updated', 'unchanged')"""
    ).fetchone()[0]
    summary.answers_new = max(0, summary.answers - before)
    if con.execute("SELECT count(*) FROM ingest_pairs WHERE reason IS NOT NULL").fetchone()[0]:
        stage_line_numbers(con, staged, "ingest_lines")
        con.execute(
            """INSERT INTO ingest_quarantine
               SELECT q.*, coalesce(o.quarantined_at, ?) FROM (
                   SELECT coalesce(p.assignment_id, 'row:' || p._row_key) AS quarantine_key, p.position,
                          p.assignment_id, p.task_id, p.reason, p._row_key, ?, p._row_number, l._line_number
                   FROM ingest_pairs p LEFT JOIN ingest_current c USING (_row_number)
                   JOIN ingest_lines l USING (_row_number)
                   WHERE p.reason IS NOT NULL
                     AND (p.assignment_id IS NULL OR c._outcome IN ('new', 'updated', 'unchanged'))
                   QUALIFY row_number() OVER (PARTITION BY coalesce(p.assignment_id, 'row:' || p._row_key), p.position
                                              ORDER BY p._row_number DESC) = 1) q
               LEFT JOIN ingest_old_quarantine o USING (quarantine_key, position)""",
            [now, staged.sha256],
        )
    summary.quarantined = con.execute(
        """SELECT count(*) FROM ingest_pairs p LEFT JOIN ingest_current c USING (_row_number)
           WHERE p.reason IS NOT NULL AND (p.assignment_id IS NULL OR c._outcome IS NOT NULL)"""
    ).fetchone()[0]
    if con.execute("SELECT count(*) FROM ingest_verify_rows").fetchone()[0]:
        stage_line_numbers(con, staged, "ingest_lines")
        verified = verification.load_verifications(
            con, staged.columns, staged.sha256, now, line_numbers="ingest_lines", old_quarantine="ingest_old_quarantine"
        )
        summary.verifications, summary.verifications_new = verified.verifications, verified.verifications_new
        summary.quarantined += verified.quarantined

    path = staged.path
    con.execute(
        """INSERT INTO ingest_files VALUES (?, ?, ?, ?, ?, ?, ?, ?, 1, ?, ?)
           ON CONFLICT (file_sha256) DO UPDATE SET file_name = excluded.file_name, path = excluded.path,
               last_ingested_at = excluded.last_ingested_at, times_ingested = ingest_files.times_ingested + 1,
               summary = excluded.summary, stored_path = excluded.stored_path""",
        [
            staged.sha256,
            staged.name,
            _display_path(path, root),
            staged.format,
            json.dumps(staged.columns, ensure_ascii=False),
            staged.n_rows,
            now,
            now,
            json.dumps({k: v for k, v in summary.as_dict().items() if k not in ("notes", "seconds")}),
            stored_path,
        ],
    )
    return summary


def _check_repeats(con: duckdb.DuckDBPyConnection, staged: StagedFile) -> None:
    """Refuse a file that gives one AssignmentId different answers; note exact repeats.

    Rows of one assignment that differ only in status, times or feedback are its versions in file
    order (a download joined to a later one). Rows that differ in the answers, the worker or the
    HIT contradict each other: neither is picked, the file is refused with their lines. A row that
    repeats another's version exactly is read once.
    """
    rows, assignments, versions = con.execute(
        """SELECT count(assignment_id), count(DISTINCT assignment_id), count(DISTINCT (assignment_id, _version))
           FROM ingest_rows WHERE assignment_id IS NOT NULL"""
    ).fetchall()[0]  # fetched to the end: unregistering a scratch table waits for no open result
    if rows > versions:
        staged.notes.append(
            f"{rows - versions} row(s) repeat an earlier row of their assignment exactly "
            "(same status, times and answers): read once"
        )
    if versions > assignments:  # some assignment has several versions: do they agree on the answers?
        _refuse_conflicts(con, staged)


def _refuse_conflicts(con: duckdb.DuckDBPyConnection, staged: StagedFile) -> None:
    """Raise IngestError for the first AssignmentId whose rows disagree on the answers, worker or HIT."""
    fields = ["WorkerId", "HITId", *(n for n in staged.columns if n.startswith("Answer."))]
    stage_line_numbers(con, staged, "ingest_lines")
    rows = con.execute(
        f"""SELECT r.assignment_id, l._line_number, {", ".join(f"s.{_ident(n)}" for n in fields)}
            FROM ingest_rows r JOIN {STAGE} s ON s.{ROW} = r._row_number
            JOIN ingest_lines l ON l._row_number = r._row_number
            WHERE r.assignment_id IN (SELECT assignment_id FROM ingest_rows WHERE assignment_id IS NOT NULL
                                      GROUP BY 1 HAVING count(DISTINCT _version) > 1)
            ORDER BY r._row_number"""
    ).fetchall()
    first: dict[str, tuple] = {}
    conflicts: dict[str, tuple[list[int], str]] = {}
    for assignment_id, line, *values in rows:
        seen = first.setdefault(assignment_id, (line, values))
        differs = next((f for f, a, b in zip(fields, seen[1], values) if (a or "").strip() != (b or "").strip()), None)
        if differs:
            lines, column = conflicts.setdefault(assignment_id, ([seen[0]], differs))
            lines.append(line)
    if conflicts:
        (assignment_id, (lines, column)), *more = conflicts.items()
        raise IngestError(
            str(staged.path),
            lines[1],
            column,
            f"AssignmentId {assignment_id} is on lines {', '.join(map(str, lines))} with different {column}: "
            "a results file holds each assignment once, so neither row is picked; remove the wrong one"
            + (f" ({len(more)} more assignment(s) like it)" if more else ""),
        )


def _last_rows(key: str) -> str:
    """SQL set of the row numbers that are the last row of each ``key`` group (rows with an AssignmentId).

    A grouped ``max`` over two narrow columns and a semi-join: cheaper than a window over the wide
    rows (which carry the raw JSON), with the same result as ``row_number() ... DESC = 1``.
    """
    return f"(SELECT max(_row_number) FROM ingest_rows WHERE assignment_id IS NOT NULL GROUP BY {key})"


def _pair_positions(con: duckdb.DuckDBPyConnection, staged: StagedFile) -> list[int]:
    """Every pair index k named by the header (``Answer.*_k``, ``Input.task_id_k``) or, for files
    without such columns (API answers), by the keys of ``Answer.taskAnswers``."""
    positions = set()
    for name in staged.columns:
        for prefix in ("Answer.", "Input."):
            if name.startswith(prefix):
                match = _PAIR_FIELD.match(name[len(prefix) :])
                if match and (prefix == "Answer." or match.group(1) == "task_id"):
                    positions.add(int(match.group(2)))
    if not positions and "Answer.taskAnswers" in staged.columns:
        keys = con.execute(
            f"""SELECT DISTINCT unnest(json_keys(try(CAST(CASE WHEN ltrim(t)[1] = '[' THEN t END AS JSON)->0)))
                FROM (SELECT {_ident("Answer.taskAnswers")} AS t FROM {STAGE})"""
        ).fetchall()
        keys += con.execute(
            f"""SELECT DISTINCT unnest(json_keys(try(CAST(CASE WHEN ltrim(t)[1] = '{{' THEN t END AS JSON))))
                FROM (SELECT {_ident("Answer.taskAnswers")} AS t FROM {STAGE})"""
        ).fetchall()
        for (key,) in keys:
            match = _PAIR_FIELD.match(key or "")
            if match:
                positions.add(int(match.group(2)))
    return sorted(positions)


def _build_rows(con: duckdb.DuckDBPyConnection, staged: StagedFile, columns: set[str]) -> list[int]:
    """``ingest_rows`` (a scratch table): one typed row per staged row, its version hash and its pairs;
    the pair positions k.

    Pair k's fields are flat columns ``_p<k>_task`` (answer task id), ``_p<k>_input`` (Input task
    id), ``_p<k>_text``, ``_p<k>_seconds``, ``_p<k>_pasted`` and ``_p<k>_given`` (the row has pair k
    at all): plain column expressions, which DuckDB vectorises (a list of structs per row does not).
    """
    c = lambda name: _col(columns, name)  # noqa: E731
    positions = _pair_positions(con, staged)
    fields = ["batch_id", "hit_id"] + [
        f"{f}_{k}" for k in positions for f in ("task_id", "instruction", "seconds", "pasted")
    ]
    index = {name: i + 1 for i, name in enumerate(fields)}
    if "Answer.taskAnswers" in columns:
        ta = _ident("Answer.taskAnswers")
        paths = "[" + ", ".join(_q(f"$[0].{f}") for f in fields) + "]"
        # Anchored patterns look at the first characters only (trim would copy every answer).
        task_answers = (
            f"CASE WHEN regexp_matches({ta}, '^\\s*$') THEN NULL "
            f"WHEN regexp_matches({ta}, '^\\s*\\{{') THEN '[' || {ta} || ']' ELSE {ta} END"
        )
        values = f"try(json_extract_string(_ta, {paths}))"
    else:
        task_answers, values = "CAST(NULL AS VARCHAR)", "CAST(NULL AS VARCHAR[])"

    def answer(name: str) -> str:
        flat = _col(columns, f"Answer.{name}")
        return f"coalesce(nullif(_av[{index[name]}], ''), {flat})" if name in index else flat

    pair_cols = []
    for k in positions:
        pair_cols += [
            f"nullif(trim({answer(f'task_id_{k}')}), '') AS _p{k}_task",
            f"{c(f'Input.task_id_{k}')} AS _p{k}_input",
            f"coalesce(_av[{index[f'instruction_{k}']}], {_raw_col(columns, f'Answer.instruction_{k}')}) AS _p{k}_text",
            f"TRY_CAST({answer(f'seconds_{k}')} AS DOUBLE) AS _p{k}_seconds",
            f"TRY_CAST({answer(f'pasted_{k}')} AS BOOLEAN) AS _p{k}_pasted",
        ]
    given = [
        f"(_p{k}_task IS NOT NULL OR nullif(_p{k}_text, '') IS NOT NULL OR _p{k}_input IS NOT NULL)" for k in positions
    ]
    pair_given = "".join(f", {g} AS _p{k}_given" for k, g in zip(positions, given))
    n_given = " + ".join(f"CAST(_p{k}_given AS INTEGER)" for k in positions) or "0"
    pair_names = "".join(
        f", _p{k}_{f}" for k in positions for f in ("task", "input", "text", "seconds", "pasted", "given")
    )
    # What makes a version: the status, its times and feedback, and the answers as written.
    # (The long taskAnswers JSON is hashed on its own: concatenating it first would copy it.)
    answer_text = [f"md5({ta})"] if "Answer.taskAnswers" in columns else []
    answer_text += [_ident(n) for n in staged.columns if n.startswith("Answer.") and n != "Answer.taskAnswers"]
    answer_text += [_ident(f"Input.task_id_{k}") for k in positions if f"Input.task_id_{k}" in columns]
    version_parts = [
        c(n) for n in ("AssignmentStatus", "HITId", "WorkerId", *TIME_COLUMNS.values(), "RequesterFeedback")
    ]
    version = f"md5(concat_ws(chr(31), {', '.join(version_parts + answer_text)}))"
    time_exprs = []
    for dst, src in TIME_COLUMNS.items():
        samples = []
        if src in columns:
            samples = [
                r[0]
                for r in con.execute(
                    f"SELECT {_ident(src)} FROM {STAGE} WHERE {_ident(src)} <> '' LIMIT 200"
                ).fetchall()
            ]
        time_exprs.append(f"{sql_fast_time(c(src), samples)} AS _tf_{dst}")
    times = ", ".join(time_exprs)  # the fast path; the times themselves are made from it in u
    full_times = "".join(f", mturk_time_or(_tf_{dst}, _t_{src}) AS {dst}" for dst, src in TIME_COLUMNS.items())
    checks = [
        f"({src} IS NOT NULL AND {dst} IS NULL)"
        for dst, src in zip(TIME_COLUMNS, ("_t_" + v for v in TIME_COLUMNS.values()))
    ]
    checks.append("(_t_Reward IS NOT NULL AND reward_usd IS NULL)")
    checks += [
        f"(_t_{r} IS NOT NULL AND TRY_CAST(nullif(_rp_{r}['total'], '') AS INTEGER) IS NULL)" for r in RATE_COLUMNS
    ]
    # Each rate is matched once (a struct of its regex groups) and read several times.
    rate_parts = ", ".join(f"mturk_rate_parts({c(r)}) AS _rp_{r}" for r in RATE_COLUMNS)
    unparsed = " + ".join(f"CAST({check} AS INTEGER)" for check in checks)
    text_cols = ", ".join(f"{c(src)} AS _t_{src}" for src in (*TIME_COLUMNS.values(), "Reward", *RATE_COLUMNS))
    sim = (
        f"(coalesce(mturk_channel({c('RequesterAnnotation')}) = 'simulated', false) "
        f"OR coalesce(starts_with({c('WorkerId')}, 'SIM'), false))"
    )
    every = ", ".join(_ident(n) for n in staged.columns)
    scratch.keep(
        con,
        "ingest_rows",
        f"""WITH t AS (
                SELECT {ROW} AS _row_number,
                       {c("AssignmentId")} AS assignment_id, {c("HITId")} AS hit_id, {c("HITTypeId")} AS hit_type_id,
                       -- a row without AssignmentId is known by the hash of its fields
                       CASE WHEN {c("AssignmentId")} IS NULL THEN md5(concat_ws(chr(31), {every})) END AS _row_key,
                       {c("WorkerId")} AS worker_id, {c("AssignmentStatus")} AS status, {c("Title")} AS title,
                       mturk_reward({c("Reward")}) AS reward_usd, {c("RequesterAnnotation")} AS requester_annotation,
                       {times}, {c("RequesterFeedback")} AS requester_feedback,
                       TRY_CAST({c("WorkTimeInSeconds")} AS DOUBLE) AS work_time_seconds,
                       {rate_parts},
                       mturk_rate_of(_rp_LifetimeApprovalRate) AS lifetime_approval_rate,
                       TRY_CAST(nullif(_rp_LifetimeApprovalRate['approved'], '') AS INTEGER) AS lifetime_approved,
                       TRY_CAST(nullif(_rp_LifetimeApprovalRate['total'], '') AS INTEGER) AS lifetime_total,
                       mturk_rate_of(_rp_Last30DaysApprovalRate) AS last30_approval_rate,
                       mturk_rate_of(_rp_Last7DaysApprovalRate) AS last7_approval_rate,
                       CASE WHEN {sim} THEN 'simulated'
                            ELSE coalesce(mturk_channel({c("RequesterAnnotation")}), 'mturk') END AS channel,
                       CASE WHEN {sim} THEN 'simulated' ELSE 'human' END AS source,
                       mturk_batch({c("RequesterAnnotation")}) AS _annotation_batch,
                       {c("Input.batch_id")} AS _input_batch, {c("Input.hit_id")} AS _input_hit,
                       {text_cols},
                       {version} AS _version,
                       {task_answers} AS _ta,
                       {values} AS _av,
                       {every}
                FROM {STAGE}
            ), u AS (
                SELECT *, {", ".join(pair_cols) + "," if pair_cols else ""}
                       nullif(trim({answer("batch_id")}), '') AS _answer_batch,
                       nullif(trim({answer("hit_id")}), '') AS _answer_hit,
                       (_ta IS NOT NULL AND _av IS NULL) AS _task_answers_invalid{full_times}
                FROM t
            ), v AS (
                SELECT *{pair_given} FROM u
            )
            SELECT _row_number, _row_key, assignment_id, hit_id, hit_type_id, worker_id,
                   status, title, reward_usd, requester_annotation, {", ".join(TIME_COLUMNS)}, requester_feedback,
                   work_time_seconds, lifetime_approval_rate, lifetime_approved, lifetime_total, last30_approval_rate,
                   last7_approval_rate, channel, source, _annotation_batch, _input_batch, _input_hit, _answer_batch,
                   _answer_hit, _task_answers_invalid, {unparsed} AS _unparsed, _version, {n_given} AS _n_given
                   {pair_names}
            FROM v""",
    )
    return positions


def _raw_col(columns: set[str], name: str) -> str:
    """The staged column ``name`` untrimmed (answer texts are kept exactly as written)."""
    return _ident(name) if name in columns else "CAST(NULL AS VARCHAR)"


def _build_pairs(con: duckdb.DuckDBPyConnection, positions: list[int]) -> None:
    """``ingest_pairs`` (a scratch table): one row per (row, k) mapped to task and batch, or with the reason
    it is not."""
    has_units = table_exists(con, "hit_units")
    has_batches = table_exists(con, "hit_batches")
    units = (
        "(SELECT batch_id, task_id, bool_or(gold) AS gold FROM hit_units GROUP BY ALL)"
        if has_units
        else "(SELECT NULL::VARCHAR AS batch_id, NULL::VARCHAR AS task_id, NULL::BOOLEAN AS gold WHERE false)"
    )
    hit_batch = (
        "(SELECT hit_id, min(batch_id) AS batch_id FROM hit_units GROUP BY ALL)"
        if has_units
        else "(SELECT NULL::VARCHAR AS hit_id, NULL::VARCHAR AS batch_id WHERE false)"
    )
    batch_check = (
        "WHEN p.batch_id NOT IN (SELECT batch_id FROM hit_batches) "
        "THEN 'batch ' || p.batch_id || ' was not made in this workspace (no hit_batches row)' "
        if has_batches
        else ""
    )
    unit_check = (
        "WHEN u.task_id IS NULL AND p.batch_id IN (SELECT batch_id FROM units) "
        "THEN 'task ' || p.task_id || ' is not a unit of batch ' || p.batch_id || ' (hit_units)' "
        if has_units
        else ""
    )
    common = (
        "_row_number, _row_key, assignment_id, worker_id, source, channel, "
        "coalesce(_answer_hit, _input_hit, hit_id) AS map_hit_id, "
        "coalesce(_answer_batch, _input_batch, _annotation_batch) AS given_batch"
    )
    pairs = " UNION ALL ".join(
        f"SELECT {common}, {k} AS position, _p{k}_task AS answer_task_id, _p{k}_input AS input_task_id, "
        f"_p{k}_text AS instruction, _p{k}_seconds AS seconds, _p{k}_pasted AS pasted "
        f"FROM ingest_rows WHERE _p{k}_given AND _row_number NOT IN (SELECT _row_number FROM ingest_verify_rows)"
        for k in positions
    ) or (
        f"SELECT {common}, 0 AS position, NULL::VARCHAR AS answer_task_id, NULL::VARCHAR AS input_task_id, "
        "NULL::VARCHAR AS instruction, NULL::DOUBLE AS seconds, NULL::BOOLEAN AS pasted FROM ingest_rows WHERE false"
    )
    scratch.keep(
        con,
        "ingest_pairs",
        f"""WITH units AS {units}, hit_batch AS {hit_batch},
            p0 AS ({pairs}),
            p AS (
                SELECT p0.* EXCLUDE (given_batch), coalesce(p0.answer_task_id, p0.input_task_id) AS task_id,
                       coalesce(given_batch, hb.batch_id) AS batch_id
                FROM p0 LEFT JOIN hit_batch hb ON hb.hit_id = p0.map_hit_id
            )
            SELECT p.*, t.scene_id, coalesce(u.gold, false) AS gold,
                   CASE WHEN p.task_id IS NULL
                          THEN 'pair ' || p.position || ': no task_id_' || p.position
                               || ' in the answer or Input columns'
                        WHEN p.answer_task_id <> p.input_task_id
                          THEN 'pair ' || p.position || ': answer task_id ' || p.answer_task_id
                               || ' differs from Input.task_id_' || p.position || ' ' || p.input_task_id
                        WHEN t.task_id IS NULL THEN 'task ' || p.task_id || ' is not in this workspace'
                        WHEN p.batch_id IS NULL
                          THEN 'no batch: no batch_id field, paragon RequesterAnnotation or known HIT'
                        {batch_check}
                        {unit_check}
                        WHEN p.map_hit_id IS NULL THEN 'no HIT id'
                   END AS reason
            FROM p
            LEFT JOIN tasks t ON t.task_id = p.task_id
            LEFT JOIN units u ON u.batch_id = p.batch_id AND u.task_id = p.task_id
            UNION ALL
            SELECT _row_number, _row_key, assignment_id, worker_id, source, channel, hit_id,
                   0, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL, false,
                   CASE WHEN assignment_id IS NULL THEN 'row has no AssignmentId'
                        WHEN _task_answers_invalid THEN 'Answer.taskAnswers is not valid JSON'
                        ELSE 'no paragon answer fields (task_id_k / instruction_k): not a paragon HIT' END
            FROM ingest_rows
            WHERE assignment_id IS NULL OR _task_answers_invalid
               OR (_n_given = 0 AND _row_number NOT IN (SELECT _row_number FROM ingest_verify_rows))""",
    )
