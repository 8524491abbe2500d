"""Checking a submitted HIT form against the contract's answer fields.

Write batches (docs/collection.md):
For each pair k of the HIT: ``task_id_k`` (must equal the HIT's task), ``instruction_k``
(one line of text, length within bounds), ``seconds_k`` (a non-negative number) and
``pasted_k`` (``true``/``false``); plus ``batch_id`` and ``hit_id``. The clean values, as
strings, are what is stored and exported (as MTurk's crowd-form would give them); an instruction
is stored exactly as sent (its length is counted without leading and trailing spaces).

Verify batches (the verification contract), for each unit k: ``verdict_k`` (``placed``,
``cannot_follow`` or ``several_fit``), ``click_x_k``/``click_y_k`` (decimal pixels with at most
one decimal inside the unit's native image size when placed, empty otherwise), ``reason_k``
(optional, one line, bounded) and ``seconds_k``; plus ``batch_id`` and ``hit_id``.
"""

from __future__ import annotations

import math
import re
import unicodedata
from typing import Mapping, Sequence

from paragon_data.serve.batch import Batch, Hit

SECONDS = re.compile(r"^[0-9]{1,7}(\.[0-9]{1,6})?$")
PIXELS = re.compile(r"^[0-9]{1,5}(\.[0-9])?$")
VERDICTS = ("placed", "cannot_follow", "several_fit")  # paragon_data.verify_hits.VERDICTS
MAX_SECONDS = 7 * 24 * 3600.0
# Unicode categories refused in an instruction: control characters (tabs, CR, LF, NUL...) and the
# line and paragraph separators U+2028/U+2029, which break the one-line contract as a newline does.
LINE_BREAKING = frozenset({"Cc", "Zl", "Zp"})


class AnswerError(ValueError):
    """The submission is malformed; the message lists every problem."""


def answer_bounds(batch: Batch, default_min: int = 20, default_max: int = 300) -> tuple[int, int]:
    """The shortest and longest accepted instruction: the batch's own settings (``make-hits``
    records ``min_answer_chars``/``max_answer_chars``), else the defaults."""

    def setting(name: str, default: int) -> int:
        value = batch.setting(name, default=default)
        return int(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else default

    return setting("min_answer_chars", default_min), setting("max_answer_chars", default_max)


class _Form:
    """The fields of one submission, read one at a time; every problem is collected."""

    def __init__(self, form: Mapping[str, Sequence[str]]) -> None:
        self.form = form
        self.problems: list[str] = []

    def one(self, name: str) -> str | None:
        """The one value sent for ``name``; None (and a problem) when it is missing or repeated."""
        values = self.form.get(name) or []
        if len(values) > 1:
            self.problems.append(f"{name} was sent {len(values)} times")
            return None
        if not values:
            self.problems.append(f"{name} is missing")
            return None
        return values[0]

    def ids(self, batch: Batch, hit: Hit) -> dict[str, str]:
        """batch_id and hit_id, which must name this batch and HIT."""
        clean = {}
        for name, expected in (("batch_id", batch.batch_id), ("hit_id", hit.hit_id)):
            value = self.one(name)
            if value is not None and value != expected:
                self.problems.append(f"{name} is {value[:40]!r}, expected {expected!r}")
            clean[name] = expected
        return clean

    def seconds(self, name: str, clean: dict[str, str]) -> None:
        value = self.one(name)
        if value is not None:
            value = value.strip()
            if not SECONDS.match(value) or not math.isfinite(float(value)) or float(value) > MAX_SECONDS:
                self.problems.append(f"{name} is {value[:20]!r}, expected a number of seconds")
            clean[name] = value

    def one_line(self, name: str, text: str, what: str) -> None:
        if any(unicodedata.category(ch) in LINE_BREAKING for ch in text):
            self.problems.append(f"{name} must be a single line of {what} (no line breaks, tabs or control characters)")

    def check(self) -> None:
        if self.problems:
            raise AnswerError("; ".join(self.problems))


def validate_answers(
    form: Mapping[str, Sequence[str]], batch: Batch, hit: Hit, min_chars: int, max_chars: int
) -> dict[str, str]:
    """The clean answer fields of ``hit``, or AnswerError naming every bad or missing field.

    ``form`` maps each field name to all the values sent for it (a multi-dict's lists).
    """
    fields = _Form(form)
    problems = fields.problems
    clean = fields.ids(batch, hit)
    for unit in hit.units:
        k = unit.position
        task_id = fields.one(f"task_id_{k}")
        if task_id is not None and task_id != unit.task_id:
            problems.append(f"task_id_{k} is {task_id[:40]!r}, not this HIT's task {unit.task_id!r}")
        clean[f"task_id_{k}"] = unit.task_id

        text = fields.one(f"instruction_{k}")
        if text is not None:
            fields.one_line(f"instruction_{k}", text, "text")
            length = len(text.strip())
            if length < min_chars:
                problems.append(f"instruction_{k} has {length} characters; write at least {min_chars}")
            elif length > max_chars:
                problems.append(f"instruction_{k} has {length} characters; at most {max_chars} are allowed")
            clean[f"instruction_{k}"] = text

        fields.seconds(f"seconds_{k}", clean)

        pasted = fields.one(f"pasted_{k}")
        if pasted is not None:
            if pasted not in ("true", "false"):
                problems.append(f"pasted_{k} is {pasted[:20]!r}, expected 'true' or 'false'")
            clean[f"pasted_{k}"] = pasted
    for k in range(len(hit.units) + 1, batch.pairs_per_hit + 1):
        if any((form.get(f"{field}_{k}") or [""])[0] for field in ("instruction", "task_id")):
            problems.append(f"this HIT has {len(hit.units)} pairs; pair {k} does not exist")
    fields.check()
    return clean


def validate_verify_answers(
    form: Mapping[str, Sequence[str]], batch: Batch, hit: Hit, max_reason_chars: int
) -> dict[str, str]:
    """The clean answer fields of a verify ``hit``, or AnswerError naming every bad or missing field."""
    fields = _Form(form)
    problems = fields.problems
    clean = fields.ids(batch, hit)
    for unit in hit.units:
        k = unit.position
        verdict = fields.one(f"verdict_{k}")
        if verdict is not None and verdict not in VERDICTS:
            shown = repr(verdict[:20]) if verdict else "empty"
            problems.append(f"verdict_{k} is {shown}: click on table {k} or choose one of the two buttons")
        clean[f"verdict_{k}"] = verdict or ""
        width, height = unit.image_size or (0, 0)
        for axis, limit in (("x", width), ("y", height)):
            name = f"click_{axis}_{k}"
            value = (fields.one(name) or "").strip()
            if verdict == "placed":
                if not PIXELS.match(value) or float(value) > limit:
                    problems.append(
                        f"{name} is {value[:20]!r}, expected a pixel from 0 to {limit} with at most one decimal"
                    )
            elif value:
                problems.append(f"{name} must be empty unless verdict_{k} is 'placed'")
            clean[name] = value
        reason = fields.one(f"reason_{k}")
        if reason is not None:
            fields.one_line(f"reason_{k}", reason, "text")
            if len(reason.strip()) > max_reason_chars:
                problems.append(
                    f"reason_{k} has {len(reason.strip())} characters; at most {max_reason_chars} are allowed"
                )
            clean[f"reason_{k}"] = reason
        fields.seconds(f"seconds_{k}", clean)
    fields.check()
    return clean
