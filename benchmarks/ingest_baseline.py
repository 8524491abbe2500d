"""The same-job baseline of ``benchmarks/ingest.py``: ingest + QC of a batch-results CSV, done with pandas + SQLite.

``paragon-data ingest`` + ``paragon-data qc`` read an MTurk batch-results CSV, keep every row,
type the assignments, turn ``Answer.taskAnswers`` into one answer per pair, map each to its task
and gold flag, run the QC rules, compute worker statistics and decide every answer and
assignment. A benchmark against ``read_csv`` + ``to_sql`` alone compares that with a job that
does a fraction of the work. :func:`same_job_baseline` is the same job written the common
hand-rolled way: pandas for everything (``.str`` methods, ``explode``, ``merge``, ``groupby``),
SQLite for the result, nothing deliberately slow. Python loops are used only where pandas has
no vectorised equivalent: JSON parsing of ``Answer.taskAnswers`` and the one-typo
(Damerau-Levenshtein <= 1) checks, which run once per distinct (word, term) pair.

The rules, thresholds and decisions follow ``paragon_data.qc`` as it was before issue 29
(``evaluate_rules``, ``store_workers``, ``decide``) and ``QCConfig``; the word lists and target terms are
imported from there and from ``relations``, since they are the rules' definitions. The rules of
issue 29 (``off_topic``, gold units read by meaning, the worker posterior, duplicates of long
unusual text) are not written here: the baseline measures the cost of the earlier job. Left out,
as the benchmark has none: ``qc_overrides``, the quarantine table (an assignment with an
unmapped pair still goes to review), re-ingest versioning (the last row of an assignment is its
version), the model check.

Tables written to ``out_sqlite`` (one transaction): raw_rows, assignments, answers, qc_flags,
qc_workers, qc_answer_decisions, qc_decisions.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import sqlite3
import time
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pandas as pd

from paragon_data.config import QCConfig
from paragon_data.ingest.load import TIME_COLUMNS
from paragon_data.mturk_format import ZONE_OFFSETS
from paragon_data.qc import ENGLISH_WORDS, normalise, target_terms
from paragon_data.relations import RELATION_ATOMS
from paragon_data.relations import RELATION_WORDS as _WORD_ATOMS

# The word groups of each relation as the earlier QC matched them: one group per side it needs.
RELATION_WORDS = {
    rel: tuple(tuple(w for w, a in _WORD_ATOMS.items() if atom in a) for atom in atoms)
    for rel, atoms in RELATION_ATOMS.items()
}

__all__ = ["same_job_baseline", "agreement"]

PAIR_FIELD = re.compile(r"^(task_id|instruction|seconds|pasted)_(\d+)$")
PLACEHOLDERS = ["{}", "n/a", "na", "none", "null", "nil", "-", "."]
ANSWER_COLUMNS = (
    "answer_id", "assignment_id", "position", "task_id", "scene_id", "batch_id", "hit_id", "worker_id", "text",
    "seconds", "pasted", "gold", "source", "channel",
)  # fmt: skip
PAIR_COLUMNS = (
    "assignment_id", "position", "answer_task_id", "input_task_id", "task_id", "hit_id", "given_batch", "worker_id",
    "text", "seconds", "pasted", "source", "channel",
)  # fmt: skip
RATE_COLUMNS = {
    "lifetime": "LifetimeApprovalRate",
    "last30": "Last30DaysApprovalRate",
    "last7": "Last7DaysApprovalRate",
}


# ---------------------------------------------------------------------------------------------
# 1. read


def read_results(path: Path) -> tuple[pd.DataFrame, str]:
    """The CSV, every column as text, and the sha256 of the file."""
    data = path.read_bytes()
    frame = pd.read_csv(io.BytesIO(data), dtype=str, keep_default_na=False, encoding="utf-8")
    return frame, hashlib.sha256(data).hexdigest()


def read_workspace(workspace_db: Path) -> dict[str, pd.DataFrame]:
    """The columns of tasks, objects, hit_units and hit_batches the job needs."""
    with duckdb.connect(str(workspace_db), read_only=True) as con:
        return {
            "tasks": con.execute(
                "SELECT task_id, scene_id, target_index, relation_1 AS relation, signature FROM tasks"
            ).df(),
            "objects": con.execute("SELECT scene_id, obj_index, kind, colour FROM objects").df(),
            "hit_units": con.execute("SELECT hit_id, batch_id, position, task_id, gold FROM hit_units").df(),
            "hit_batches": con.execute("SELECT batch_id, folder, settings FROM hit_batches").df(),
        }


# ---------------------------------------------------------------------------------------------
# 2. assignments and answers


def blank_to_na(values: pd.Series) -> pd.Series:
    """Trimmed text, NA where empty (the loader's ``nullif(trim(x), '')``)."""
    values = values.str.strip()
    return values.mask(values == "")


def column(frame: pd.DataFrame, name: str) -> pd.Series:
    """A CSV column as trimmed text with NA for blanks; all NA when the file lacks it."""
    if name not in frame:
        return pd.Series(pd.NA, index=frame.index, dtype=object)
    return blank_to_na(frame[name])


def parse_mturk_times(values: pd.Series) -> pd.Series:
    """UTC times from Java's ``Date.toString`` ("Wed Sep 14 20:25:02 PDT 2016") or ISO text."""
    if values.isna().all():  # an empty column (RejectionTime of a fresh batch)
        return pd.Series(pd.NaT, index=values.index, dtype="datetime64[us]")
    parts = values.str.rsplit(" ", n=2, expand=True)
    if parts.shape[1] < 3:  # no value has a zone and a year
        return pd.to_datetime(values, errors="coerce", format="ISO8601", utc=True).dt.tz_localize(None)
    local = pd.to_datetime(parts[0] + " " + parts[2], format="%a %b %d %H:%M:%S %Y", errors="coerce")
    offset = pd.to_timedelta(parts[1].str.upper().map(ZONE_OFFSETS), unit="h")
    parsed = local - offset
    rest = values.notna() & parsed.isna()
    if rest.any():  # "2016-09-24 10:47:53 UTC", "2016-09-24T10:47:53Z"
        iso = pd.to_datetime(values[rest].str.replace(" UTC", "Z"), errors="coerce", format="ISO8601", utc=True)
        parsed[rest] = iso.dt.tz_localize(None)
    return parsed


def parse_rate(values: pd.Series) -> pd.DataFrame:
    """``"100% (15/15)"`` -> rate 1.0, approved 15, total 15; the rate is NA for ``"0% (0/0)"``."""
    parts = values.str.extract(r"^\d+(?:\.\d+)?% *\((\d+)/(\d+)\)$")
    approved, total = pd.to_numeric(parts[0]), pd.to_numeric(parts[1])
    return pd.DataFrame({"rate": approved / total.mask(total == 0), "approved": approved, "total": total})


def typed_assignments(frame: pd.DataFrame, sha256: str) -> pd.DataFrame:
    """One typed row per assignment: the last row of each AssignmentId in the file."""
    rows = frame.assign(_row_number=np.arange(1, len(frame) + 1))
    rows = rows[column(rows, "AssignmentId").notna()].drop_duplicates("AssignmentId", keep="last")
    annotation = column(rows, "RequesterAnnotation").str.extract(r"^paragon:(serve|simulated):([A-Za-z0-9_-]+)")
    worker = column(rows, "WorkerId")
    simulated = (annotation[0] == "simulated") | worker.str.startswith("SIM").fillna(False)
    out = pd.DataFrame(
        {
            "assignment_id": column(rows, "AssignmentId"),
            "hit_id": column(rows, "HITId"),
            "hit_type_id": column(rows, "HITTypeId"),
            "worker_id": worker,
            "status": column(rows, "AssignmentStatus"),
            "title": column(rows, "Title"),
            "reward_usd": pd.to_numeric(
                column(rows, "Reward").str.extract(r"^\$? *(\d+(?:\.\d+)?)$")[0], errors="coerce"
            ).round(2),
            "requester_annotation": column(rows, "RequesterAnnotation"),
        }
    )
    for name, source in TIME_COLUMNS.items():
        out[name] = parse_mturk_times(column(rows, source))
    out["requester_feedback"] = column(rows, "RequesterFeedback")
    out["work_time_seconds"] = pd.to_numeric(column(rows, "WorkTimeInSeconds"), errors="coerce")
    for name, source in RATE_COLUMNS.items():
        rate = parse_rate(column(rows, source))
        out[f"{name}_approval_rate"] = rate["rate"]
        if name == "lifetime":
            out["lifetime_approved"], out["lifetime_total"] = rate["approved"], rate["total"]
    out["channel"] = np.where(simulated, "simulated", annotation[0].fillna("mturk"))
    out["source"] = np.where(simulated, "simulated", "human")
    out["_annotation_batch"] = annotation[1]
    out["file_sha256"] = sha256
    out["row_number"] = rows["_row_number"]
    return out


def first_task_answer(text: str) -> dict[str, Any] | None:
    """The first object of ``Answer.taskAnswers`` (a JSON list, or one object); {} when there is none,
    None when the text is not JSON."""
    if not text or not text.strip():
        return {}
    try:
        value = json.loads(text)
    except ValueError:
        return None
    if isinstance(value, list):
        value = value[0] if value else None
    return value if isinstance(value, dict) else {}


def to_bool(values: pd.Series) -> pd.Series:
    return values.astype(str).str.lower().map({"true": True, "false": False, "1": True, "0": False, "t": True})


def answer_pairs(frame: pd.DataFrame, assignments: pd.DataFrame) -> tuple[pd.DataFrame, pd.Series]:
    """One row per (assignment, pair k) of ``Answer.taskAnswers``, with ``Input.task_id_k``; and
    the assignments whose ``Answer.taskAnswers`` is not JSON."""
    rows = frame.loc[assignments.index]
    parsed = rows["Answer.taskAnswers"].map(first_task_answer) if "Answer.taskAnswers" in rows else None
    invalid = assignments.loc[parsed.isna(), "assignment_id"] if parsed is not None else pd.Series(dtype=object)
    fields = pd.DataFrame.from_records(
        [p or {} for p in parsed] if parsed is not None else [{} for _ in range(len(rows))], index=rows.index
    )
    wide = {m.groups(): fields[c] for c in fields.columns if (m := PAIR_FIELD.match(c))}
    for c in rows.columns:
        if (m := re.match(r"^Input\.task_id_(\d+)$", c)) is not None:
            wide[("input_task_id", m.group(1))] = rows[c]
    if not wide:
        return pd.DataFrame(columns=list(PAIR_COLUMNS)), invalid
    long = pd.DataFrame(wide)
    long.columns = pd.MultiIndex.from_tuples([(f, int(k)) for f, k in long.columns], names=["field", "position"])
    long = long.stack(level="position", future_stack=True).reset_index(level="position")
    for name in ("task_id", "instruction", "seconds", "pasted", "input_task_id"):
        if name not in long:
            long[name] = pd.NA
    long["answer_task_id"] = blank_to_na(long["task_id"].astype("string")).astype(object)
    long["input_task_id"] = blank_to_na(long["input_task_id"].astype("string")).astype(object)
    long["instruction"] = long["instruction"].astype(pd.StringDtype("pyarrow"))
    keep = long["answer_task_id"].notna() | long["instruction"].fillna("").ne("") | long["input_task_id"].notna()
    long = long[keep]
    meta = assignments.loc[long.index]
    answer_field = lambda name: (  # noqa: E731
        blank_to_na(fields[name].astype("string")).astype(object).reindex(long.index)
        if name in fields
        else pd.Series(pd.NA, index=long.index, dtype=object)
    )
    return pd.DataFrame(
        {
            "assignment_id": meta["assignment_id"],
            "position": long["position"].astype(int),
            "answer_task_id": long["answer_task_id"],
            "input_task_id": long["input_task_id"],
            "task_id": long["answer_task_id"].fillna(long["input_task_id"]),
            "hit_id": answer_field("hit_id")
            .fillna(column(rows, "Input.hit_id").reindex(long.index))
            .fillna(meta["hit_id"]),
            "given_batch": answer_field("batch_id")
            .fillna(column(rows, "Input.batch_id").reindex(long.index))
            .fillna(meta["_annotation_batch"]),
            "worker_id": meta["worker_id"],
            "text": long["instruction"],
            "seconds": pd.to_numeric(long["seconds"], errors="coerce"),
            "pasted": to_bool(long["pasted"]),
            "source": meta["source"],
            "channel": meta["channel"],
        }
    ).reset_index(drop=True), invalid


def map_pairs(pairs: pd.DataFrame, ws: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Each pair's batch, scene and gold flag, and ``reason`` (NA when it maps) as the loader gives it."""
    units = ws["hit_units"]
    hit_batch = units.groupby("hit_id")["batch_id"].min().rename("hit_batch")
    gold = units.groupby(["batch_id", "task_id"])["gold"].any().rename("unit_gold").reset_index()
    p = pairs.join(hit_batch, on="hit_id")
    p["batch_id"] = p["given_batch"].fillna(p["hit_batch"])
    p = p.merge(ws["tasks"][["task_id", "scene_id"]], on="task_id", how="left")
    p = p.merge(gold, on=["batch_id", "task_id"], how="left")
    p["gold"] = p["unit_gold"].fillna(False).astype(bool)
    k = p["position"].astype(str)
    checks = [
        (p["task_id"].isna(), "pair " + k + ": no task_id_" + k + " in the answer or Input columns"),
        (
            p["answer_task_id"].notna() & p["input_task_id"].notna() & (p["answer_task_id"] != p["input_task_id"]),
            "pair " + k + ": answer task_id " + p["answer_task_id"].fillna("") + " differs from Input.task_id_" + k,
        ),
        (p["scene_id"].isna(), "task " + p["task_id"].fillna("") + " is not in this workspace"),
        (p["batch_id"].isna(), "no batch: no batch_id field, paragon RequesterAnnotation or known HIT"),
        (
            ~p["batch_id"].isin(ws["hit_batches"]["batch_id"]),
            "batch " + p["batch_id"].fillna("") + " was not made in this workspace (no hit_batches row)",
        ),
        (
            p["unit_gold"].isna() & p["batch_id"].isin(units["batch_id"]),
            "task " + p["task_id"].fillna("") + " is not a unit of batch " + p["batch_id"].fillna(""),
        ),
        (p["hit_id"].isna(), "no HIT id"),
    ]
    p["reason"] = pd.Series(np.select([c for c, _ in checks], [r for _, r in checks], default=""), index=p.index)
    p["reason"] = p["reason"].mask(p["reason"] == "")
    return p


def build_answers(
    frame: pd.DataFrame, sha256: str, ws: dict[str, pd.DataFrame]
) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """(assignments, answers, unmapped pairs)."""
    assignments = typed_assignments(frame, sha256)
    pairs, invalid = answer_pairs(frame, assignments)
    pairs = map_pairs(pairs, ws)
    per_assignment = (
        pairs.sort_values("batch_id")  # the least batch id, as min() (which would run per group in Python)
        .groupby("assignment_id")
        .agg(batch_id=("batch_id", "first"), n_pairs=("position", "size"))
    )
    assignments = assignments.join(per_assignment, on="assignment_id")
    assignments["n_pairs"] = assignments["n_pairs"].fillna(0).astype(int)
    mapped = pairs[pairs["reason"].isna()]
    answers = mapped.assign(answer_id=mapped["assignment_id"] + "-" + mapped["position"].astype(str))
    answers = answers[list(ANSWER_COLUMNS)].reset_index(drop=True)
    # What the loader quarantines: unmapped pairs, rows whose answers are not JSON or hold no pair.
    no_pairs = assignments.loc[assignments["n_pairs"] == 0, "assignment_id"]
    unmapped = pd.concat(
        [
            pairs.loc[pairs["reason"].notna(), ["assignment_id", "position", "reason"]],
            pd.DataFrame({"assignment_id": invalid, "position": 0, "reason": "Answer.taskAnswers is not valid JSON"}),
            pd.DataFrame({"assignment_id": no_pairs[~no_pairs.isin(invalid)], "position": 0, "reason": "no pairs"}),
        ],
        ignore_index=True,
    )
    return assignments.drop(columns="_annotation_batch"), answers, unmapped


# ---------------------------------------------------------------------------------------------
# 3. QC


def within_one_edit(a: str, b: str) -> bool:
    """Damerau-Levenshtein distance <= 1: equal, or one insertion, deletion, substitution or adjacent swap."""
    if a == b:
        return True
    if abs(len(a) - len(b)) > 1:
        return False
    if len(a) == len(b):
        diff = [i for i in range(len(a)) if a[i] != b[i]]
        return len(diff) == 1 or (
            len(diff) == 2 and diff[1] == diff[0] + 1 and a[diff[0]] == b[diff[1]] and a[diff[1]] == b[diff[0]]
        )
    short, long = (a, b) if len(a) < len(b) else (b, a)
    i = 0
    while i < len(short) and short[i] == long[i]:
        i += 1
    return short[i:] == long[i + 1 :]


def typo_match(pairs: pd.DataFrame, left: str, right: str) -> pd.Series:
    """Whether ``left`` is within one edit of ``right`` (both of 4+ letters) for each row of ``pairs``."""
    long_enough = (pairs[left].str.len() >= 4) & (pairs[right].str.len() >= 4)
    return pd.Series(
        [ok and within_one_edit(a, b) for ok, a, b in zip(long_enough, pairs[left], pairs[right])],
        index=pairs.index,
        dtype=bool,
    )


def batch_examples(batches: pd.DataFrame, root: Path) -> pd.DataFrame:
    """(batch_id, example, text) of every batch's worked and bad examples, as ``paragon_data.qc.batch_examples``."""
    rows = []
    for batch_id, folder, settings in batches[["batch_id", "folder", "settings"]].itertuples(index=False):
        try:
            example = json.loads(settings or "{}").get("example")
        except (TypeError, ValueError):
            example = None
        if example is None and folder:
            path = Path(folder) if Path(folder).is_absolute() else root / folder
            try:
                example = json.loads((path / "batch.json").read_text(encoding="utf-8")).get("example")
            except (OSError, ValueError):
                example = None
        if example is None:
            from paragon_data.hits import EXAMPLE

            example = EXAMPLE
        texts = [example.get("text")] if isinstance(example, dict) else [example]
        if isinstance(example, dict):
            texts += [b.get("text") if isinstance(b, dict) else b for b in example.get("bad", [])]
        rows += [(batch_id, t) for t in texts if isinstance(t, str) and t.strip()]
    frame = pd.DataFrame(rows, columns=["batch_id", "text"])
    frame["example"] = np.arange(len(frame))
    return frame


def eval_frame(answers: pd.DataFrame, assignments: pd.DataFrame, ws: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """One row per answer with its target, relation, time and normalised text, in "earlier" order."""
    targets = ws["tasks"].merge(
        ws["objects"], left_on=["scene_id", "target_index"], right_on=["scene_id", "obj_index"], how="left"
    )[["task_id", "kind", "colour", "relation", "signature"]]
    times = assignments[["assignment_id", "submit_time", "work_time_seconds", "n_pairs"]]
    e = answers.merge(times, on="assignment_id", how="left").merge(targets, on="task_id", how="left")
    # pyarrow strings: the regular expressions below run in RE2, as the SQL of paragon_data.qc does.
    e["text"] = e["text"].fillna("").astype(pd.StringDtype("pyarrow"))
    e["norm"] = e["text"].str.lower().str.replace(r"[^\p{L}\p{N}]+", " ", regex=True).str.strip()
    e["seconds_estimated"] = e["seconds"].isna()
    e["seconds"] = e["seconds"].fillna(e["work_time_seconds"] / e["n_pairs"].replace(0, np.nan))
    e["submit_time"] = e["submit_time"].fillna(pd.Timestamp("1970-01-01"))
    e["task_sig"] = e["kind"].fillna("") + "|" + e["colour"].fillna("") + "|" + e["signature"].fillna(e["task_id"])
    # "Earlier" is by SubmitTime, then answer id.
    e = e.sort_values(["submit_time", "answer_id"], kind="stable").reset_index(drop=True)
    e["n_words"] = np.where(e["norm"] == "", 0, e["norm"].str.count(" ") + 1)
    # Letters counted as the length removed by deleting them (faster than str.count here).
    length = e["text"].str.len()
    e["n_letters"] = length - e["text"].str.replace(r"\p{L}+", "", regex=True).str.len()
    e["n_ascii_letters"] = length - e["text"].str.replace(r"[A-Za-z]+", "", regex=True).str.len()
    return e


def token_table(e: pd.DataFrame) -> tuple[pd.DataFrame, pd.Index]:
    """(row, tok) for every word of every answer (``tok`` a code into the returned vocabulary)."""
    words = e["norm"].str.split().explode().dropna()
    codes, vocab = pd.factorize(words)
    return pd.DataFrame({"row": words.index.to_numpy(), "tok": codes}), pd.Index(vocab)


def names_target(e: pd.DataFrame, tokens: pd.DataFrame, vocab: pd.Index) -> pd.Series:
    """``missing_target``'s test: a word of the answer is a target term, or one typo from one (4+ letters)."""
    known = e[["kind", "colour"]].dropna().drop_duplicates()
    terms = pd.DataFrame(
        [(k, c, t) for k, c in known.itertuples(index=False) for t in target_terms(k, c)],
        columns=["kind", "colour", "term"],
    )
    keys = e.groupby(["kind", "colour"], dropna=False).ngroup().rename("tkey")
    key_of = pd.concat([e[["kind", "colour"]], keys], axis=1).drop_duplicates(["kind", "colour"])
    terms = terms.merge(key_of, on=["kind", "colour"])[["tkey", "term"]]
    terms["tok"] = vocab.get_indexer(terms["term"])
    tok = tokens.assign(tkey=keys.to_numpy()[tokens["row"].to_numpy()])
    exact = tok.merge(terms[terms["tok"] >= 0][["tkey", "tok"]], on=["tkey", "tok"])["row"].unique()
    named = pd.Series(False, index=e.index)
    named[exact] = True
    # Typos: the words of answers that named nothing, against their target's terms.
    missing = tok[~named.to_numpy()[tok["row"].to_numpy()]]
    missing = missing[vocab.str.len().to_numpy()[missing["tok"].to_numpy()] >= 4]
    candidates = missing[["tkey", "tok"]].drop_duplicates().merge(terms[["tkey", "term"]], on="tkey")
    candidates["word"] = vocab[candidates["tok"].to_numpy()]
    hits = candidates[typo_match(candidates, "word", "term")][["tkey", "tok"]].drop_duplicates()
    named[missing.merge(hits, on=["tkey", "tok"])["row"].unique()] = True
    return named


def relation_ok(e: pd.DataFrame, tokens: pd.DataFrame, vocab: pd.Index) -> pd.Series:
    """Gold units: every word group of the task's relation (``RELATION_WORDS``) matched, one typo allowed."""
    groups = pd.DataFrame(
        [(rel, g, w) for rel, gs in RELATION_WORDS.items() for g, words in enumerate(gs) for w in words],
        columns=["relation", "grp", "rel_word"],
    )
    gold = tokens[e["gold"].to_numpy()[tokens["row"].to_numpy()]]
    distinct = pd.DataFrame({"tok": gold["tok"].unique()})
    distinct["word"] = vocab[distinct["tok"].to_numpy()]
    cross = distinct.merge(groups, how="cross")
    cross = cross[(cross["word"] == cross["rel_word"]) | typo_match(cross, "word", "rel_word")]
    matched = gold.merge(cross[["tok", "relation", "grp"]].drop_duplicates(), on="tok")
    matched = matched[matched["relation"].to_numpy() == e["relation"].to_numpy()[matched["row"].to_numpy()]]
    n_matched = matched.drop_duplicates(["row", "grp"]).groupby("row").size()
    n_needed = e["relation"].map(groups.groupby("relation")["grp"].nunique())
    return (e["gold"] & n_matched.reindex(e.index, fill_value=0).eq(n_needed)).astype(bool)


def earlier_differs(e: pd.DataFrame, keys: list[str], value: str) -> pd.Series:
    """Whether an earlier row of the same ``keys`` group has a different (non-null) ``value``.

    The window ``min/max(value) OVER (PARTITION BY keys ... 1 PRECEDING)`` of the SQL, without a
    quadratic self-join: a row differs from its group's first value, or an earlier row did.
    """
    first = e.groupby(keys, sort=False)[value].transform("first")
    differs = (e[value].notna() & first.notna() & (e[value] != first)).astype(int)
    return e[value].notna() & (differs.groupby([e[k] for k in keys], sort=False).cumsum() > 0)


def near_duplicates(e: pd.DataFrame, words: pd.DataFrame, n_distinct: pd.Series) -> pd.DataFrame:
    """Best word-set Jaccard of each answer with an earlier, different answer by another worker of its task."""
    side = pd.DataFrame(
        {"row": e.index, "task_id": e["task_id"], "worker": e["worker_id"].fillna("\0"), "norm": e["norm"]}
    )[e["norm"] != ""]
    cand = side.merge(side, on="task_id", suffixes=("", "_other"))
    cand = cand[(cand["row_other"] < cand["row"]) & (cand["worker"] != cand["worker_other"])]
    cand = cand[cand["norm"] != cand["norm_other"]][["row", "row_other"]]
    # Intersection sizes: each word of the answer, looked up in the other answer's word set.
    per_word = cand.merge(words, on="row")
    n_vocab = int(words["tok"].max()) + 1 if len(words) else 1
    word_keys = words["row"].to_numpy() * n_vocab + words["tok"].to_numpy()
    per_word["hit"] = pd.Index(per_word["row_other"].to_numpy() * n_vocab + per_word["tok"].to_numpy()).isin(word_keys)
    inter = per_word.groupby(["row", "row_other"], sort=False)["hit"].sum().rename("i").reset_index()
    inter = inter[inter["i"] > 0]
    na, nb = n_distinct.to_numpy()[inter["row"]], n_distinct.to_numpy()[inter["row_other"]]
    inter["score"] = inter["i"] / (na + nb - inter["i"])
    best = inter.loc[inter.groupby("row")["score"].idxmax()]
    return pd.DataFrame(
        {"near_score": best["score"].to_numpy(), "near_of": e["answer_id"].to_numpy()[best["row_other"]]},
        index=best["row"].to_numpy(),
    )


def example_scores(e: pd.DataFrame, words: pd.DataFrame, vocab: pd.Index, examples: pd.DataFrame) -> pd.Series:
    """Best word-set Jaccard of each answer with one of its batch's examples."""
    ex = examples.assign(token=examples["text"].map(lambda t: normalise(t).split())).explode("token")
    ex = ex.dropna(subset=["token"]).drop_duplicates(["batch_id", "example", "token"])
    n_example = ex.groupby("example").size().rename("n_example")
    ex["tok"] = vocab.get_indexer(ex["token"])
    ex = ex[ex["tok"] >= 0]
    shared = words[words["tok"].isin(ex["tok"])]
    shared = shared.assign(batch_id=e["batch_id"].to_numpy()[shared["row"].to_numpy()])
    inter = shared.merge(ex[["batch_id", "tok", "example"]], on=["batch_id", "tok"])
    inter = inter.groupby(["row", "example"]).size().rename("i").reset_index().join(n_example, on="example")
    n_answer = words.groupby("row").size()
    inter["score"] = inter["i"] / (n_answer.reindex(inter["row"]).to_numpy() + inter["n_example"] - inter["i"])
    return inter.groupby("row")["score"].max().reindex(e.index)


def evaluate(e: pd.DataFrame, config: QCConfig, examples: pd.DataFrame) -> pd.DataFrame:
    """Every rule's failure (columns ``f_<rule>``) and what the reasons need, for each answer."""
    tokens, vocab = token_table(e)
    common = vocab.isin(ENGLISH_WORDS)
    unseen = vocab.isin([w.lower() for w in config.unseen_words])
    e["n_common"] = (
        pd.Series(common[tokens["tok"].to_numpy()]).groupby(tokens["row"].to_numpy()).sum().reindex(e.index)
    ).fillna(0)
    seen = tokens[unseen[tokens["tok"].to_numpy()]].drop_duplicates()
    e["unseen"] = seen.assign(word=vocab[seen["tok"].to_numpy()]).groupby("row")["word"].agg(", ".join).reindex(e.index)
    e["names_target"] = names_target(e, tokens, vocab)
    e["relation_ok"] = relation_ok(e, tokens, vocab)
    e["dup_other_task"] = earlier_differs(e, ["norm"], "task_sig")
    e["dup_other_worker"] = earlier_differs(e, ["norm", "task_id"], "worker_id")
    words = tokens.drop_duplicates()
    n_distinct = words.groupby("row").size().reindex(e.index, fill_value=0)
    e = e.join(near_duplicates(e, words, n_distinct))
    e["example_score"] = example_scores(e, words, vocab, examples)

    text = e["norm"] != ""
    e["f_empty"] = ~text | e["text"].str.strip(" ").str.lower().isin(PLACEHOLDERS)
    e["f_too_short"] = text & (e["n_words"] < config.min_words)
    e["f_too_long"] = e["n_words"] > config.max_words
    e["f_not_english"] = text & (
        (e["n_letters"] == 0)
        | (e["n_ascii_letters"] < config.min_ascii_letter_share * e["n_letters"])
        | (e["n_common"] < config.min_common_word_share * e["n_words"])
    )
    e["f_missing_target"] = text & ~e["names_target"]
    e["f_mentions_unseen"] = e["unseen"].notna()
    e["f_duplicate"] = (e["n_words"] >= config.duplicate_min_words) & (
        e["dup_other_task"] | ((e["n_words"] >= config.duplicate_same_task_min_words) & e["dup_other_worker"])
    )
    e["f_near_duplicate"] = e["near_score"].fillna(0) >= config.near_duplicate_jaccard
    e["f_copy_of_example"] = e["example_score"].fillna(0) >= config.copy_example_jaccard
    e["f_too_fast"] = e["seconds"].notna() & (e["seconds"] < config.min_seconds_per_pair)
    e["f_failed_gold"] = e["gold"] & text & ~(e["names_target"] & e["relation_ok"])
    return e


def rounded(values: pd.Series, digits: int = 0) -> pd.Series:
    """SQL's ``round``: halves away from zero (pandas rounds them to even), for the reasons' numbers."""
    scale = 10**digits
    return np.sign(values) * np.floor(values.abs() * scale + 0.5) / scale


def percent(values: pd.Series) -> pd.Series:
    return rounded(100 * values).astype(int).astype(str)


def reasons(e: pd.DataFrame, rule: str, config: QCConfig) -> pd.Series:
    """The readable reason of ``rule`` for the rows of ``e`` (those that fail it)."""
    n = e["n_words"].astype(str)
    if rule == "empty":
        return pd.Series("empty answer", index=e.index)
    if rule == "too_short":
        plural = np.where(e["n_words"] == 1, "", "s")
        return "too short: " + n + " word" + plural + f" (at least {config.min_words})"
    if rule == "too_long":
        return "too long: " + n + f" words (at most {config.max_words})"
    if rule == "not_english":
        ascii_low = e["n_ascii_letters"] < config.min_ascii_letter_share * e["n_letters"]
        share = percent(e["n_ascii_letters"] / e["n_letters"].clip(lower=1)) + "% of letters are a-z"
        common = e["n_common"].astype(int).astype(str) + " of " + n + " words are common English words"
        return "not English-like: " + share.where(ascii_low, common)
    if rule == "missing_target":
        colour = (e["colour"] + " ").fillna("")
        return "does not name the moved object (" + colour + e["kind"].fillna("?") + ")"
    if rule == "mentions_unseen":
        return "mentions what the robot cannot see: " + e["unseen"]
    if rule == "duplicate":
        return "duplicate of an earlier answer" + np.where(
            e["dup_other_task"], " for a different task", " by another worker"
        )
    if rule == "near_duplicate":
        return (
            "near-duplicate ("
            + percent(e["near_score"])
            + "% similar) of answer "
            + e["near_of"]
            + " by another worker"
        )
    if rule == "copy_of_example":
        return "copies the HIT's example (" + percent(e["example_score"]) + "% similar)"
    if rule == "too_fast":
        estimated = np.where(e["seconds_estimated"], " (WorkTimeInSeconds / pairs)", "")
        return (
            "too fast: "
            + rounded(e["seconds"], 1).astype(str)
            + " s for the pair"
            + estimated
            + (f" (at least {config.min_seconds_per_pair})")
        )
    if rule == "failed_gold":
        return "failed gold unit: " + (
            ("does not say " + e["relation"].fillna("?")).where(
                e["names_target"], "does not name the " + e["kind"].fillna("target")
            )
        )
    raise ValueError(f"unknown rule {rule!r}")


def flags(e: pd.DataFrame, config: QCConfig) -> pd.DataFrame:
    """``qc_flags``: one row per (answer, failed rule) of the active rules the baseline implements
    (the rules of issue 29 are not among them, see the module docstring)."""
    parts = []
    for rule, action in config.active_rules.items():
        if f"f_{rule}" not in e:
            continue
        failed = e[e[f"f_{rule}"]]
        parts.append(
            pd.DataFrame(
                {
                    "answer_id": failed["answer_id"],
                    "assignment_id": failed["assignment_id"],
                    "rule": rule,
                    "action": action,
                    "reason": reasons(failed, rule, config),
                }
            )
        )
    columns = ["answer_id", "assignment_id", "rule", "action", "reason"]
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=columns)


def concat_ws(sep: str, parts: list[pd.Series]) -> pd.Series:
    """SQL's ``concat_ws``: the non-null parts of each row joined by ``sep`` ('' when none)."""
    out = parts[0]
    for part in parts[1:]:
        both = out.notna() & part.notna()
        out = out.where(both | out.notna(), part).mask(both, out + sep + part)
    return out.fillna("")


def join_per_key(values: pd.Series, keys: pd.Series, sep: str) -> pd.Series:
    """SQL's ``string_agg``: the non-null values of each key joined by ``sep``, in the order given.

    Pivoted to one column per rank within the key and joined column by column (an ``agg(sep.join)``
    would call Python once per group).
    """
    present = values.notna()
    values, keys = values[present], keys[present]
    rank = values.groupby(keys).cumcount()
    wide = pd.DataFrame({"key": keys, "rank": rank, "value": values}).pivot(index="key", columns="rank", values="value")
    return concat_ws(sep, [wide[c] for c in wide.columns]) if len(wide.columns) else pd.Series(dtype=object)


def workers(e: pd.DataFrame, qc_flags: pd.DataFrame, config: QCConfig) -> pd.DataFrame:
    """``qc_workers``: per-worker statistics and whether the worker is flagged."""
    failed = qc_flags.loc[qc_flags["action"] == "reject", "answer_id"]
    gold_failed = qc_flags.loc[qc_flags["rule"] == "failed_gold", "answer_id"]
    a = e[e["worker_id"].notna()].assign(
        failed=lambda x: x["answer_id"].isin(failed),
        gold_passed=lambda x: x["gold"] & ~x["answer_id"].isin(gold_failed) & ~x["f_empty"],
    )
    w = a.groupby("worker_id").agg(
        source=("source", "first"),
        n_assignments=("assignment_id", "nunique"),
        n_answers=("answer_id", "size"),
        n_failed=("failed", "sum"),
        median_seconds=("seconds", "median"),
        n_gold=("gold", "sum"),
        n_gold_passed=("gold_passed", "sum"),
    )
    w["failure_rate"] = w["n_failed"] / w["n_answers"]
    w["gold_agreement"] = (w["n_gold_passed"] / w["n_gold"]).where(w["n_gold"] > 0)
    enough = w["n_answers"] >= config.worker_min_answers
    high_failure = enough & (w["failure_rate"] > config.worker_max_failure_rate)
    low_gold = (w["n_gold"] >= config.worker_min_gold) & (w["gold_agreement"] < config.worker_min_gold_agreement)
    too_fast = enough & (w["median_seconds"] < config.worker_min_median_seconds)
    max_failure = round(100 * config.worker_max_failure_rate)
    w["flagged"] = high_failure | low_gold | too_fast
    w["flag_reasons"] = concat_ws(
        "; ",
        [
            ("failure rate " + percent(w["failure_rate"]) + f"% (more than {max_failure}%)").where(high_failure),
            ("gold agreement " + w["n_gold_passed"].astype(str) + "/" + w["n_gold"].astype(str)).where(low_gold),
            (
                "median "
                + rounded(w["median_seconds"], 1).astype(str)
                + f" s per pair (under {config.worker_min_median_seconds} s)"
            ).where(too_fast),
        ],  # fmt: skip
    )
    return w.reset_index()


def answer_decisions(e: pd.DataFrame, qc_flags: pd.DataFrame, qc_workers: pd.DataFrame) -> pd.DataFrame:
    """Per answer: reject on a reject-level flag, review on a review-level one or a flagged worker."""
    ordered = qc_flags.sort_values(["action", "rule"]).assign(
        rejected=lambda f: f["action"] == "reject", reviewed=lambda f: f["action"] == "review"
    )
    per_answer = ordered.groupby("answer_id").agg(rejected=("rejected", "any"), reviewed=("reviewed", "any"))
    per_answer["reasons"] = join_per_key(ordered["reason"], ordered["answer_id"], "; ")
    worker = qc_workers.set_index("worker_id")[["flagged", "flag_reasons"]]
    d = e[["answer_id", "assignment_id", "position", "worker_id"]].join(per_answer, on="answer_id")
    d = d.join(worker, on="worker_id")
    flagged = d["flagged"].fillna(False).astype(bool)
    rejected = d["rejected"].fillna(False).astype(bool)
    reviewed = d["reviewed"].fillna(False).astype(bool) | flagged
    d["decision"] = np.select([rejected, reviewed], ["reject", "review"], default="approve")
    d["reasons"] = concat_ws("; ", [d["reasons"], ("worker flagged: " + d["flag_reasons"]).where(flagged)])
    return d


def assignment_decisions(
    d: pd.DataFrame, qc_workers: pd.DataFrame, assignments: pd.DataFrame, unmapped: pd.DataFrame, config: QCConfig
) -> pd.DataFrame:
    """Per assignment: reject when ``assignment_reject_share`` of its answers are, review when any
    answer is not approved, a pair was not mapped, nothing was mapped or the worker is flagged."""
    pair_reason = ("pair " + d["position"].astype(str) + ": " + d["reasons"]).where(d["decision"] != "approve")
    counts = (
        d.assign(rejected=d["decision"] == "reject", review=d["decision"] == "review")
        .groupby("assignment_id")
        .agg(n_answers=("answer_id", "size"), n_rejected=("rejected", "sum"), n_review=("review", "sum"))
    )
    by_position = d["position"].sort_values(kind="stable").index
    counts["pair_reasons"] = join_per_key(pair_reason[by_position], d["assignment_id"][by_position], " | ")
    worker = qc_workers.set_index("worker_id")[["flagged", "flag_reasons"]]
    s = assignments[["assignment_id", "worker_id"]].join(counts, on="assignment_id").join(worker, on="worker_id")
    for c in ("n_answers", "n_rejected", "n_review"):
        s[c] = s[c].fillna(0).astype(int)
    flagged = s["flagged"].fillna(False).astype(bool)
    has_unmapped = s["assignment_id"].isin(unmapped["assignment_id"])
    none = s["n_answers"] == 0
    rejected = ~none & (s["n_rejected"] >= config.assignment_reject_share * s["n_answers"])
    review = none | (s["n_rejected"] + s["n_review"] > 0) | has_unmapped | flagged
    s["decision"] = np.select([rejected, review], ["reject", "review"], default="approve")
    s["reasons"] = concat_ws(
        " | ",
        [
            pd.Series("no answer could be mapped to a task", index=s.index).where(none),
            (s["n_rejected"].astype(str) + " of " + s["n_answers"].astype(str) + " answers rejected").where(rejected),
            s["pair_reasons"],
            pd.Series("a pair could not be mapped", index=s.index).where(has_unmapped),
            ("worker flagged: " + s["flag_reasons"]).where(flagged),
        ],
    )
    return s[["assignment_id", "decision", "reasons", "n_answers", "n_rejected", "n_review"]]


def decide(
    e: pd.DataFrame, qc_flags: pd.DataFrame, qc_workers: pd.DataFrame, assignments: pd.DataFrame,
    unmapped: pd.DataFrame, config: QCConfig,
) -> tuple[pd.DataFrame, pd.DataFrame]:  # fmt: skip
    """(``qc_answer_decisions``, ``qc_decisions``) with the logic of ``paragon_data.qc.decisions.decide``."""
    d = answer_decisions(e, qc_flags, qc_workers)
    decisions = assignment_decisions(d, qc_workers, assignments, unmapped, config)
    # Every answer of a rejected assignment is rejected too.
    rejected = decisions.loc[decisions["decision"] == "reject", "assignment_id"]
    follow = d["assignment_id"].isin(rejected) & (d["decision"] != "reject")
    d.loc[follow, "reasons"] = concat_ws(
        "; ", [d.loc[follow, "reasons"].replace("", None), pd.Series("assignment rejected", index=d.index[follow])]
    )
    d.loc[follow, "decision"] = "reject"
    return d[["answer_id", "assignment_id", "decision", "reasons"]], decisions


def run_rules(
    answers: pd.DataFrame, assignments: pd.DataFrame, unmapped: pd.DataFrame, ws: dict[str, pd.DataFrame],
    config: QCConfig, root: Path,
) -> dict[str, pd.DataFrame]:  # fmt: skip
    """Every QC table, from the answers."""
    e = evaluate(eval_frame(answers, assignments, ws), config, batch_examples(ws["hit_batches"], root))
    qc_flags = flags(e, config)
    qc_workers = workers(e, qc_flags, config)
    answer_decisions, decisions = decide(e, qc_flags, qc_workers, assignments, unmapped, config)
    return {
        "qc_flags": qc_flags,
        "qc_workers": qc_workers,
        "qc_answer_decisions": answer_decisions,
        "qc_decisions": decisions,
    }


# ---------------------------------------------------------------------------------------------
# 4. SQLite


class _OneTransaction(sqlite3.Connection):
    """pandas commits after every ``to_sql``; this connection keeps them in one transaction."""

    def commit(self) -> None:  # pandas' per-table commit: deferred
        pass

    def commit_all(self) -> None:
        sqlite3.Connection.commit(self)


def write_sqlite(out: Path, tables: dict[str, pd.DataFrame]) -> None:
    """Every table into a fresh SQLite file, in one transaction."""
    out.unlink(missing_ok=True)
    con = sqlite3.connect(out, factory=_OneTransaction, isolation_level=None)
    try:
        con.execute("BEGIN")
        for name, frame in tables.items():
            frame.to_sql(name, con, index=False, if_exists="replace")
        con.commit_all()
    except BaseException:
        con.rollback()
        raise
    finally:
        con.close()


# ---------------------------------------------------------------------------------------------


def same_job_baseline(results_csv: Path, workspace_db: Path, out_sqlite: Path, config: QCConfig) -> dict[str, Any]:
    """Ingest + QC of ``results_csv`` with pandas, into ``out_sqlite``; wall times and decisions."""
    started = time.perf_counter()
    frame, sha256 = read_results(Path(results_csv))
    ws = read_workspace(Path(workspace_db))
    t_read = time.perf_counter()
    assignments, answers, unmapped = build_answers(frame, sha256, ws)
    t_answers = time.perf_counter()
    qc = run_rules(answers, assignments, unmapped, ws, config, Path(workspace_db).parent)
    t_qc = time.perf_counter()
    raw_rows = frame.assign(file_sha256=sha256, row_number=np.arange(1, len(frame) + 1))
    write_sqlite(Path(out_sqlite), {"raw_rows": raw_rows, "assignments": assignments, "answers": answers, **qc})
    done = time.perf_counter()
    decisions = qc["qc_decisions"]
    counts = decisions["decision"].value_counts()
    return {
        "seconds": round(done - started, 3),
        "read_s": round(t_read - started, 3),
        "answers_s": round(t_answers - t_read, 3),
        "qc_s": round(t_qc - t_answers, 3),
        "sqlite_s": round(done - t_qc, 3),
        "rows": len(frame),
        "answers": len(answers),
        "unmapped": len(unmapped),  # pairs or rows the loader would quarantine
        "decisions": {k: int(counts.get(k, 0)) for k in ("approve", "reject", "review")},
        "workers_flagged": int(qc["qc_workers"]["flagged"].sum()),
        "flags": {str(k): int(v) for k, v in qc["qc_flags"]["rule"].value_counts().sort_index().items()},
        "assignment_decisions": dict(zip(decisions["assignment_id"], decisions["decision"])),
    }


def agreement(ours: dict[str, str], theirs: dict[str, str]) -> float:
    """Share of assignments (in either) with the same decision in both."""
    keys = set(ours) | set(theirs)
    if not keys:
        return 1.0
    return sum(ours.get(k) == theirs.get(k) for k in keys) / len(keys)
