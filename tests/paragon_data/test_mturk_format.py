"""MTurk's formats: the results CSV against real exports, Java Date times, HTMLQuestion XML."""

from __future__ import annotations

import csv
import io
import xml.etree.ElementTree as ET
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pandas as pd
import pytest

from paragon_data import mturk_format as mt

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures" / "mturk"
REAL_FILES = ("real_batch_results_transcribe_2015.csv", "real_batch_results_survey_2023.csv")

# The header line of a real export (alignment task, 2016), copied verbatim: the fixed prefix.
REAL_HEADER_2016 = (
    '"HITId","HITTypeId","Title","Description","Keywords","Reward","CreationTime","MaxAssignments",'
    '"RequesterAnnotation","AssignmentDurationInSeconds","AutoApprovalDelayInSeconds","Expiration",'
    '"NumberOfSimilarHITs","LifetimeInSeconds","AssignmentId","WorkerId","AssignmentStatus","AcceptTime",'
    '"SubmitTime","AutoApprovalTime","ApprovalTime","RejectionTime","RequesterFeedback","WorkTimeInSeconds",'
    '"LifetimeApprovalRate","Last30DaysApprovalRate","Last7DaysApprovalRate","Input.pairID","Input.documentID"'
)


def _records(path: Path) -> list[list[str]]:
    with open(path, newline="", encoding="utf-8") as handle:
        return list(csv.reader(handle))


@pytest.mark.parametrize("name", REAL_FILES)
def test_result_columns_are_the_prefix_of_real_exports(name: str) -> None:
    header = _records(FIXTURES / name)[0]
    assert tuple(header[: len(mt.RESULT_COLUMNS)]) == mt.RESULT_COLUMNS
    inputs = [c[len("Input.") :] for c in header if c.startswith("Input.")]
    answers = [c[len("Answer.") :] for c in header if c.startswith("Answer.")]
    assert mt.result_columns(inputs, answers) == header  # Input.*, Answer.*, Approve, Reject in that order


def test_result_columns_match_a_real_header_line_copied_verbatim() -> None:
    header = next(csv.reader([REAL_HEADER_2016]))
    assert tuple(header[:27]) == mt.RESULT_COLUMNS
    line = mt.results_csv_text([], ["pairID", "documentID"], []).split("\r\n")[0]
    assert line.startswith(REAL_HEADER_2016)


@pytest.mark.parametrize("name", REAL_FILES)
def test_our_dialect_reproduces_real_exports_byte_for_byte(name: str) -> None:
    raw = (FIXTURES / name).read_bytes().decode("utf-8")
    buffer = io.StringIO(newline="")
    writer = mt.csv_writer(buffer)
    for record in _records(FIXTURES / name):
        writer.writerow(record)
    # Same quoting of every field, doubled quotes, CRLF; the real files lack a final line end.
    assert buffer.getvalue() == raw + ("" if raw.endswith("\r\n") else "\r\n")


def _row(**values: str) -> dict[str, str]:
    return {"HITId": "b00000001-h0001", "WorkerId": "SIMAAAA", **values}


def test_write_results_csv_quotes_every_field_and_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "results.csv"
    answer = '[{"instruction_1":"Put the \\"red\\" mug left of the bowl, please"}]'
    rows = [
        _row(**{"Input.hit_id": "b00000001-h0001", "Answer.taskAnswers": answer, "WorkTimeInSeconds": 42}),
        _row(**{"Input.hit_id": "b00000001-h0002", "Answer.taskAnswers": 'two\r\nlines, "quoted"'}),
    ]
    header = mt.write_results_csv(path, rows, ["hit_id"])
    assert header == [*mt.RESULT_COLUMNS, "Input.hit_id", "Answer.taskAnswers", "Approve", "Reject"]
    text = path.read_bytes().decode("utf-8")
    assert text.startswith('"HITId","HITTypeId","Title"') and text.endswith('""\r\n')
    records = _records(path)
    assert records[0] == header and all(len(r) == len(header) for r in records)
    assert records[1][header.index("Answer.taskAnswers")] == answer
    assert records[1][header.index("WorkTimeInSeconds")] == "42"
    assert records[2][header.index("Answer.taskAnswers")] == 'two\r\nlines, "quoted"'
    again = io.StringIO(newline="")
    writer = mt.csv_writer(again)
    writer.writerows(records)
    assert again.getvalue() == text  # every field quoted: re-quoting changes nothing
    frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    assert list(frame.columns) == header and len(frame) == 2


def test_a_bad_row_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "results.csv"
    mt.write_results_csv(path, [_row()], ["hit_id"])
    before = path.read_bytes()
    with pytest.raises(mt.MTurkFormatError, match="unknown column"):
        mt.write_results_csv(path, [_row(), {"Input.nope": "x"}], ["hit_id"])
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["results.csv"]


def test_duplicate_columns_are_refused() -> None:
    with pytest.raises(mt.MTurkFormatError, match="duplicate"):
        mt.result_columns(["a", "a"])


def test_read_results_csv_pads_the_short_rows_of_real_exports() -> None:
    header, rows = mt.read_results_csv(FIXTURES / "real_batch_results_transcribe_2015.csv")
    assert header[-2:] == ["Approve", "Reject"] and len(rows) == 6
    assert all(set(r) == set(header) and r["Approve"] == "" for r in rows)
    assert sum(r["AssignmentStatus"] == "Rejected" for r in rows) == 2
    assert any("\n" in r["Answer.Rates"] for r in rows)


def test_java_date_is_javas_date_to_string_in_utc() -> None:
    assert mt.java_date(datetime(2016, 9, 14, 20, 25, 2)) == "Wed Sep 14 20:25:02 UTC 2016"
    pdt = timezone(timedelta(hours=-7))
    assert mt.java_date(datetime(2016, 9, 14, 20, 25, 2, tzinfo=pdt)) == "Thu Sep 15 03:25:02 UTC 2016"
    assert mt.java_date(datetime(2026, 1, 5, 7, 8, 9, 999999)) == "Mon Jan 05 07:08:09 UTC 2026"
    text = mt.java_date(datetime(2023, 11, 27, 18, 54, 44))
    assert datetime.strptime(text, "%a %b %d %H:%M:%S UTC %Y") == datetime(2023, 11, 27, 18, 54, 44)


def test_parse_mturk_time_reads_every_zone_of_the_real_exports() -> None:
    for name in REAL_FILES:
        _, rows = mt.read_results_csv(FIXTURES / name)
        for row in rows:
            for column in ("CreationTime", "AcceptTime", "SubmitTime", "AutoApprovalTime", "RejectionTime"):
                if row[column]:
                    assert mt.parse_mturk_time(row[column]).tzinfo is not None
    parsed = mt.parse_mturk_time("Wed Sep 14 20:25:02 PDT 2016")
    assert parsed == datetime(2016, 9, 15, 3, 25, 2, tzinfo=timezone.utc)
    assert mt.parse_mturk_time("2016-09-24 10:47:53 UTC") == datetime(2016, 9, 24, 10, 47, 53, tzinfo=timezone.utc)
    assert mt.parse_mturk_time("") is None
    stamp = datetime(2026, 7, 30, 23, 59, 1, tzinfo=timezone.utc)
    assert mt.parse_mturk_time(mt.java_date(stamp)) == stamp
    with pytest.raises(mt.MTurkFormatError):
        mt.parse_mturk_time("yesterday at noon")


def test_reward_and_rate_formats() -> None:
    assert mt.format_reward(0.2) == "$0.20" and mt.format_reward(1.4) == "$1.40" and mt.format_reward(0) == "$0.00"
    assert mt.format_rate(15, 15) == "100% (15/15)"
    assert mt.format_rate(0, 0) == "0% (0/0)"
    assert mt.format_rate(1, 2) == "50% (1/2)"
    with pytest.raises(mt.MTurkFormatError):
        mt.format_rate(3, 2)


def test_html_question_xml_parses_with_the_namespace_and_keeps_the_page() -> None:
    page = '<!DOCTYPE html><html><body><form action="x"><p>a ]]> b &amp; <b>c</b></p></form></body></html>'
    text = mt.html_question_xml(page, 900)
    root = ET.fromstring(text.encode("utf-8"))
    ns = {"q": mt.HTML_QUESTION_NS}
    assert root.tag == f"{{{mt.HTML_QUESTION_NS}}}HTMLQuestion"
    assert root.find("q:HTMLContent", ns).text == page
    assert root.find("q:FrameHeight", ns).text == "900"
    assert text.startswith('<?xml version="1.0" encoding="UTF-8"?>')


def test_html_question_xml_needs_a_form_and_a_sane_height() -> None:
    with pytest.raises(mt.MTurkFormatError, match="form"):
        mt.html_question_xml("<html><body>no form</body></html>", 600)
    with pytest.raises(mt.MTurkFormatError, match="FrameHeight"):
        mt.html_question_xml("<form></form>", 0)
