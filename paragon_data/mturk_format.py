"""Amazon Mechanical Turk's file formats, written exactly: batch results CSV, times, HTMLQuestion XML.

Every writer of ``results.csv`` in paragon (``simulate-workers``, ``export-results``) goes through
``write_results_csv`` so that the files match what the MTurk Requester UI exports (see
``docs/collection.md``):

* columns ``RESULT_COLUMNS`` (fixed, in MTurk's order), then ``Input.<name>`` for every column of
  the batch's ``input.csv`` in order, then ``Answer.<name>`` (paragon: ``Answer.taskAnswers``,
  crowd-form's JSON list), then ``Approve`` and ``Reject``;
* every field double-quoted (``csv.QUOTE_ALL``), quotes doubled inside fields, CRLF line ends,
  UTF-8 without BOM; newlines inside a field stay inside its quotes;
* times as Java's ``Date.toString()`` (``java_date``): "Wed Sep 14 20:25:02 UTC 2016";
  paragon always writes UTC. ``parse_mturk_time`` reads that format in the zones real exports use
  (PDT, PST, GMT, UTC, ...) and the "2016-09-24 10:47:53 UTC" form seen in ApprovalTime;
* money as "$0.20" (``format_reward``), approval rates as "100% (15/15)" (``format_rate``).

``html_question_xml`` wraps a complete HTML page in the HTMLQuestion (2011-11-11) structure that
``CreateHIT`` takes as its ``Question``.
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import jinja2
from markupsafe import Markup

from hits import templates as hit_templates

RESULT_COLUMNS: tuple[str, ...] = (
    "HITId",
    "HITTypeId",
    "Title",
    "Description",
    "Keywords",
    "Reward",
    "CreationTime",
    "MaxAssignments",
    "RequesterAnnotation",
    "AssignmentDurationInSeconds",
    "AutoApprovalDelayInSeconds",
    "Expiration",
    "NumberOfSimilarHITs",
    "LifetimeInSeconds",
    "AssignmentId",
    "WorkerId",
    "AssignmentStatus",
    "AcceptTime",
    "SubmitTime",
    "AutoApprovalTime",
    "ApprovalTime",
    "RejectionTime",
    "RequesterFeedback",
    "WorkTimeInSeconds",
    "LifetimeApprovalRate",
    "Last30DaysApprovalRate",
    "Last7DaysApprovalRate",
)
REVIEW_COLUMNS: tuple[str, ...] = ("Approve", "Reject")
TASK_ANSWERS = "taskAnswers"  # crowd-form's default: one JSON column Answer.taskAnswers
HTML_QUESTION_NS = "http://mechanicalturk.amazonaws.com/AWSMechanicalTurkDataSchemas/2011-11-11/HTMLQuestion.xsd"
QUESTION_FORM_ANSWERS_NS = (
    "http://mechanicalturk.amazonaws.com/AWSMechanicalTurkDataSchemas/2005-10-01/QuestionFormAnswers.xsd"
)
EXTERNAL_SUBMIT_URL = "https://www.mturk.com/mturk/externalSubmit"
SANDBOX_EXTERNAL_SUBMIT_URL = "https://workersandbox.mturk.com/mturk/externalSubmit"
PREVIEW_ASSIGNMENT_ID = "ASSIGNMENT_ID_NOT_AVAILABLE"  # what MTurk passes while a worker only previews

JAVA_DAYS = ("Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun")
JAVA_MONTHS = ("Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec")
# Zone abbreviations Java prints (it uses the requester's zone; US zones first), hours east of UTC.
# The one table of them: ingest's SQL time parsing is built from it too.
ZONE_OFFSETS: dict[str, int] = {
    "UTC": 0,
    "GMT": 0,
    "Z": 0,
    "PST": -8,
    "PDT": -7,
    "MST": -7,
    "MDT": -6,
    "CST": -6,
    "CDT": -5,
    "EST": -5,
    "EDT": -4,
    "AKST": -9,
    "AKDT": -8,
    "HST": -10,
    "WET": 0,
    "BST": 1,
    "CET": 1,
    "CEST": 2,
    "EET": 2,
    "EEST": 3,
    "JST": 9,
    "KST": 9,
    "AEST": 10,
    "AEDT": 11,
}


class MTurkFormatError(ValueError):
    """A value or row does not fit MTurk's formats."""


# --- columns and values ------------------------------------------------------------------------


def result_columns(input_columns: Sequence[str], answer_columns: Sequence[str] = (TASK_ANSWERS,)) -> list[str]:
    """The full header of a batch-results file: fixed prefix, ``Input.*``, ``Answer.*``, Approve, Reject.

    ``input_columns`` and ``answer_columns`` are bare names ("hit_id", "taskAnswers"); a name that
    already carries its ``Input.``/``Answer.`` prefix is kept as it is.
    """
    inputs = [c if c.startswith("Input.") else f"Input.{c}" for c in input_columns]
    answers = [c if c.startswith("Answer.") else f"Answer.{c}" for c in answer_columns]
    columns = [*RESULT_COLUMNS, *inputs, *answers, *REVIEW_COLUMNS]
    if len(set(columns)) != len(columns):
        raise MTurkFormatError(f"duplicate result columns: {sorted(c for c in columns if columns.count(c) > 1)}")
    return columns


def _utc(dt: datetime) -> datetime:
    """``dt`` in UTC; a naive datetime is taken to be UTC already (as paragon stores times)."""
    return dt.replace(tzinfo=timezone.utc) if dt.tzinfo is None else dt.astimezone(timezone.utc)


def java_date(dt: datetime) -> str:
    """Java's ``Date.toString()`` in UTC: "Wed Sep 14 20:25:02 UTC 2016" (English names, any locale)."""
    t = _utc(dt)
    return f"{JAVA_DAYS[t.weekday()]} {JAVA_MONTHS[t.month - 1]} {t.day:02d} {t:%H:%M:%S} UTC {t.year:04d}"


def parse_mturk_time(text: str) -> datetime | None:
    """A timezone-aware datetime from a time field of a results file; None for an empty field.

    Reads Java's ``Date.toString()`` ("Wed Sep 14 20:25:02 PDT 2016", zones in ``ZONE_OFFSETS``)
    and the ISO-like "2016-09-24 10:47:53 UTC".

    Raises:
        MTurkFormatError: anything else.
    """
    text = text.strip()
    if not text:
        return None
    parts = text.split()
    try:
        if len(parts) == 6 and parts[0] in JAVA_DAYS and parts[1] in JAVA_MONTHS:
            _, month, day, clock, zone, year = parts
            naive = datetime.strptime(f"{year}-{JAVA_MONTHS.index(month) + 1:02d}-{day} {clock}", "%Y-%m-%d %H:%M:%S")
        elif len(parts) == 3:
            date, clock, zone = parts
            naive = datetime.strptime(f"{date} {clock}", "%Y-%m-%d %H:%M:%S")
        else:
            raise ValueError(text)
        offset = ZONE_OFFSETS[zone]
    except (ValueError, KeyError) as error:
        raise MTurkFormatError(f"not an MTurk time: {text!r}") from error
    return naive.replace(tzinfo=timezone(timedelta(hours=offset)))


def format_reward(usd: float) -> str:
    """MTurk's money format: 0.2 -> "$0.20"."""
    if usd < 0:
        raise MTurkFormatError(f"negative reward {usd}")
    return f"${usd:.2f}"


def format_rate(approved: int, total: int) -> str:
    """An approval rate as MTurk shows it: "100% (15/15)", "0% (0/0)" when there is no history."""
    if not 0 <= approved <= total:
        raise MTurkFormatError(f"approval rate {approved}/{total}: need 0 <= approved <= total")
    percent = 100 * approved // total if total else 0
    return f"{percent}% ({approved}/{total})"


# --- the results CSV ---------------------------------------------------------------------------


def csv_writer(handle: io.TextIOBase):
    """A ``csv.writer`` in MTurk's dialect: every field double-quoted, quotes doubled, CRLF line ends."""
    return csv.writer(handle, quoting=csv.QUOTE_ALL, lineterminator="\r\n")


def results_csv_text(
    rows: Iterable[Mapping[str, object]],
    input_columns: Sequence[str],
    answer_columns: Sequence[str] = (TASK_ANSWERS,),
) -> str:
    """The text of a batch-results file (see ``write_results_csv``)."""
    columns = result_columns(input_columns, answer_columns)
    known = set(columns)
    buffer = io.StringIO(newline="")
    writer = csv_writer(buffer)
    writer.writerow(columns)
    for number, row in enumerate(rows, start=1):
        unknown = sorted(set(row) - known)
        if unknown:
            raise MTurkFormatError(f"row {number}: unknown column(s) {unknown}; columns are {columns}")
        writer.writerow(["" if row.get(c) is None else str(row.get(c)) for c in columns])
    return buffer.getvalue()


def write_results_csv(
    path: Path,
    rows: Iterable[Mapping[str, object]],
    input_columns: Sequence[str],
    answer_columns: Sequence[str] = (TASK_ANSWERS,),
) -> list[str]:
    """Write MTurk's batch-results CSV atomically; returns the header written.

    ``rows`` map full column names (``"HITId"``, ``"Input.hit_id"``, ``"Answer.taskAnswers"``,
    ``"Approve"``) to values; a missing column or None is written as "" and every value as
    ``str(value)``, so callers format times, rewards and rates with the helpers above. A name
    not in the header is an error, so a typo cannot drop data silently. Readers see the old file
    or the new one, never half of it.
    """
    text = results_csv_text(rows, input_columns, answer_columns)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(text.encode("utf-8"))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return result_columns(input_columns, answer_columns)


def read_results_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """The header and rows (as dicts) of a batch-results file, MTurk's or paragon's.

    Tolerates real exports' quirks: rows shorter than the header (trailing Approve/Reject left
    out) get "" for the missing fields; a UTF-8 BOM is dropped; fields may span lines.
    """
    with open(path, newline="", encoding="utf-8-sig") as handle:
        reader = csv.reader(handle)
        header = next(reader, [])
        rows = []
        for record in reader:
            if not record:
                continue
            if len(record) > len(header):
                raise MTurkFormatError(f"{path}: a row has {len(record)} fields, the header {len(header)}")
            rows.append(dict(zip(header, record + [""] * (len(header) - len(record)))))
    return header, rows


# --- HTMLQuestion ------------------------------------------------------------------------------

_XML_ENV = jinja2.Environment(
    loader=jinja2.FunctionLoader(lambda name: hit_templates().joinpath(name).read_text(encoding="utf-8")),
    autoescape=True,
    undefined=jinja2.StrictUndefined,
    keep_trailing_newline=True,
)


def cdata(text: str) -> str:
    """``text`` as CDATA section(s): a "]]>" inside it is split across two sections."""
    return "<![CDATA[" + text.replace("]]>", "]]]]><![CDATA[>") + "]]>"


def html_question_xml(html: str, frame_height: int) -> str:
    """The HTMLQuestion (2011-11-11) XML of a complete HTML page, shown in a frame ``frame_height`` px high.

    The page must hold its own ``<form>`` posting to MTurk's externalSubmit with the
    ``assignmentId`` (``hits/form.html.j2`` does); it goes into ``HTMLContent`` as CDATA unchanged.
    """
    if not 1 <= int(frame_height) <= 10000:
        raise MTurkFormatError(f"FrameHeight {frame_height}: expected 1..10000 pixels")
    if "<form" not in html.lower():
        raise MTurkFormatError("an HTMLQuestion page needs a <form> that posts to MTurk's externalSubmit")
    template = _XML_ENV.get_template("question.xml.j2")
    return template.render(namespace=HTML_QUESTION_NS, content=Markup(cdata(html)), frame_height=int(frame_height))
