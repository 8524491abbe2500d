"""Which HIT an annotator gets next, and taking in a submission.

Rules (each enforced inside one write transaction, so concurrent requests cannot break them):

- a HIT goes to at most A distinct annotators (A = ``assignments`` in batch.json): its slots are
  taken by submissions and by leases that have not timed out;
- never to an annotator who wrote one of its instructions (verify batches: ``Hit.written_by``);
- never twice to the same annotator: an annotator who submitted a HIT is never offered it again;
  one who holds an unexpired lease gets the same HIT (same assignment) back when reloading;
- a lease not submitted within the timeout frees its slot and the HIT is offered again;
- a submission is taken only for a HIT leased to its annotator (409 otherwise), and never
  beyond ``max_hits`` submissions per annotator (409): the cap holds whatever a client posts;
- a submission counts once per (annotator, HIT): a second one is acknowledged as a duplicate and
  changes nothing. A late submission (its lease timed out) is still taken while the HIT has a
  free slot; once others hold or filled it, it is refused (409), so no HIT ever gets more than A
  answers.

Leases and submissions are both committed durably (``Store.commit_grouped``): an answer is only
acknowledged for a lease that is on disk, so a power cut cannot turn a lease into a refusal.

HITs are offered in manifest order, so early HITs are finished first.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from enum import Enum
from typing import Callable

from paragon_data.serve.batch import Batch
from paragon_data.serve.store import Store, new_assignment_id


@dataclass(frozen=True)
class Lease:
    assignment_id: str
    hit_id: str
    accepted_at: float
    expires_at: float


@dataclass(frozen=True)
class Next:
    """What an annotator gets: a lease, or none with the number of HITs held by others for now."""

    lease: Lease | None
    submitted: int  # HITs this annotator has submitted
    waiting: int  # HITs not available now only because others hold unexpired leases on them
    free_at: float | None = None  # with ``waiting``: when the first of those leases runs out (Unix seconds)


class Outcome(Enum):
    STORED = "stored"
    DUPLICATE = "duplicate"


class AssignmentError(Exception):
    """A submission that cannot be taken; ``status`` is the HTTP status to answer with."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass(frozen=True)
class Session:
    """Who asks: the annotator, and the Prolific study and session their token was issued for."""

    annotator_id: str
    study_id: str | None = None
    session_id: str | None = None


def next_hit(store: Store, batch: Batch, session: Session, timeout_s: float, max_hits: int = 0) -> Next:
    """The annotator's current lease, or a new one on the first HIT with a free slot.

    ``max_hits`` > 0 caps the HITs one annotator submits (a Prolific study pays for a fixed amount).
    """
    return store.commit_grouped(_lease_work(store, batch, session, timeout_s, max_hits))


async def next_hit_async(store: Store, batch: Batch, session: Session, timeout_s: float, max_hits: int = 0) -> Next:
    """``next_hit`` for the event loop (the transaction runs in the store's writer thread)."""
    return await store.commit_grouped_async(_lease_work(store, batch, session, timeout_s, max_hits))


def _lease_work(
    store: Store, batch: Batch, session: Session, timeout_s: float, max_hits: int
) -> Callable[[sqlite3.Connection], Next]:
    annotator_id = session.annotator_id

    def work(con: sqlite3.Connection) -> Next:
        now = store.clock()
        mine = {
            row["hit_id"]: row
            for row in con.execute("SELECT * FROM assignments WHERE annotator_id = ?", [annotator_id])
        }
        submitted = sum(1 for row in mine.values() if row["submitted_at"] is not None)
        for row in sorted(mine.values(), key=lambda r: r["accepted_at"]):
            if row["submitted_at"] is None and row["expires_at"] > now and batch.hit(row["hit_id"]):
                lease = Lease(row["assignment_id"], row["hit_id"], row["accepted_at"], row["expires_at"])
                return Next(lease, submitted, 0)
        if max_hits and submitted >= max_hits:
            return Next(None, submitted, 0)
        taken: dict[str, int] = dict(
            con.execute(
                "SELECT hit_id, count(*) FROM assignments WHERE annotator_id != ? "
                "AND (submitted_at IS NOT NULL OR expires_at > ?) GROUP BY hit_id",
                [annotator_id, now],
            ).fetchall()
        )
        submitted_by_others: dict[str, int] = dict(
            con.execute(
                "SELECT hit_id, count(*) FROM assignments WHERE annotator_id != ? AND submitted_at IS NOT NULL "
                "GROUP BY hit_id",
                [annotator_id],
            ).fetchall()
        )
        waiting = 0
        for hit in batch.hits:
            own = mine.get(hit.hit_id)
            if (own is not None and own["submitted_at"] is not None) or hit.written_by(annotator_id):
                continue
            if taken.get(hit.hit_id, 0) >= batch.assignments:
                if submitted_by_others.get(hit.hit_id, 0) < batch.assignments:
                    waiting += 1
                continue
            expires = now + timeout_s
            if own is None:
                assignment_id = new_assignment_id()
                con.execute(
                    "INSERT INTO assignments (assignment_id, hit_id, annotator_id, accepted_at, expires_at, "
                    "study_id, session_id) VALUES (?, ?, ?, ?, ?, ?, ?)",
                    [assignment_id, hit.hit_id, annotator_id, now, expires, session.study_id, session.session_id],
                )
            else:  # an expired lease of this annotator on a HIT that still has room: renew it
                assignment_id = own["assignment_id"]
                con.execute(
                    "UPDATE assignments SET accepted_at = ?, expires_at = ?, study_id = ?, session_id = ? "
                    "WHERE assignment_id = ?",
                    [now, expires, session.study_id, session.session_id, assignment_id],
                )
            return Next(Lease(assignment_id, hit.hit_id, now, expires), submitted, 0)
        if not waiting:
            return Next(None, submitted, 0)
        free_at = con.execute(
            "SELECT min(expires_at) FROM assignments WHERE annotator_id != ? AND submitted_at IS NULL "
            "AND expires_at > ? AND hit_id NOT IN "
            "(SELECT hit_id FROM assignments WHERE annotator_id = ? AND submitted_at IS NOT NULL)",
            [annotator_id, now, annotator_id],
        ).fetchone()[0]
        return Next(None, submitted, waiting, free_at)

    return work


def _submit_work(
    store: Store, batch: Batch, session: Session, hit_id: str, answers: dict[str, str], max_hits: int
) -> Callable[[sqlite3.Connection], Outcome]:
    if batch.hit(hit_id) is None:
        raise AssignmentError(400, f"hit_id {hit_id!r} is not a HIT of batch {batch.batch_id}")
    encoded = json.dumps(answers, ensure_ascii=False, sort_keys=True)
    annotator_id = session.annotator_id

    def work(con: sqlite3.Connection) -> Outcome:
        now = store.clock()
        row = con.execute(
            "SELECT * FROM assignments WHERE hit_id = ? AND annotator_id = ?", [hit_id, annotator_id]
        ).fetchone()
        if row is None:
            raise AssignmentError(
                409, f"HIT {hit_id} was not handed to you, so it cannot take your answer. Open your link again."
            )
        if row["submitted_at"] is not None:
            return Outcome.DUPLICATE
        if batch.hit(hit_id).written_by(annotator_id):
            raise AssignmentError(409, f"You wrote one of the requests of HIT {hit_id}, so it cannot take your answer.")
        if max_hits:
            done = con.execute(
                "SELECT count(*) FROM assignments WHERE annotator_id = ? AND submitted_at IS NOT NULL", [annotator_id]
            ).fetchone()[0]
            if done >= max_hits:
                raise AssignmentError(
                    409, f"You have already submitted {done} HITs, the most one person may do here. Thank you!"
                )
        if row["expires_at"] <= now:
            others = con.execute(
                "SELECT count(*) FROM assignments WHERE hit_id = ? AND annotator_id != ? "
                "AND (submitted_at IS NOT NULL OR expires_at > ?)",
                [hit_id, annotator_id, now],
            ).fetchone()[0]
            if others >= batch.assignments:
                raise AssignmentError(
                    409,
                    f"Your time for HIT {hit_id} ran out and it went to other annotators. "
                    "Open your link again for another HIT.",
                )
        con.execute(
            "UPDATE assignments SET submitted_at = ?, answers = ?, study_id = coalesce(?, study_id), "
            "session_id = coalesce(?, session_id) WHERE assignment_id = ?",
            [now, encoded, session.study_id, session.session_id, row["assignment_id"]],
        )
        return Outcome.STORED

    return work


def submit(
    store: Store, batch: Batch, session: Session, hit_id: str, answers: dict[str, str], max_hits: int = 0
) -> Outcome:
    """Store validated answers for (annotator, HIT) in one transaction; on disk when this returns."""
    return store.commit_grouped(_submit_work(store, batch, session, hit_id, answers, max_hits))


async def submit_async(
    store: Store, batch: Batch, session: Session, hit_id: str, answers: dict[str, str], max_hits: int = 0
) -> Outcome:
    """``submit`` for the event loop (the transaction runs in the store's writer thread)."""
    return await store.commit_grouped_async(_submit_work(store, batch, session, hit_id, answers, max_hits))


@dataclass(frozen=True)
class Progress:
    hits: int
    done: int  # HITs with A submissions
    assigned: int  # not done, with at least one unexpired lease
    open: int  # not done, nobody working on them now
    submissions: int
    expected: int  # hits x A
    per_annotator: list[dict]  # annotator_id, kind, submitted, working


def progress(store: Store, batch: Batch) -> Progress:
    now = store.clock()
    with store.read() as con:
        per_hit = {
            row["hit_id"]: (row["submitted"], row["active"])
            for row in con.execute(
                "SELECT hit_id, count(submitted_at) AS submitted, "
                "sum(CASE WHEN submitted_at IS NULL AND expires_at > ? THEN 1 ELSE 0 END) AS active "
                "FROM assignments GROUP BY hit_id",
                [now],
            )
        }
        per_annotator = [
            dict(row)
            for row in con.execute(
                "SELECT a.annotator_id, a.kind, count(s.submitted_at) AS submitted, "
                "sum(CASE WHEN s.assignment_id IS NOT NULL AND s.submitted_at IS NULL AND s.expires_at > ? "
                "THEN 1 ELSE 0 END) AS working "
                "FROM annotators a LEFT JOIN assignments s USING (annotator_id) "
                "GROUP BY a.annotator_id, a.kind ORDER BY a.kind, a.annotator_id",
                [now],
            )
        ]
    done = assigned = 0
    submissions = 0
    for hit in batch.hits:
        submitted, active = per_hit.get(hit.hit_id, (0, 0))
        submissions += submitted
        if submitted >= batch.assignments:
            done += 1
        elif active:
            assigned += 1
    return Progress(
        hits=len(batch.hits),
        done=done,
        assigned=assigned,
        open=len(batch.hits) - done - assigned,
        submissions=submissions,
        expected=len(batch.hits) * batch.assignments,
        per_annotator=per_annotator,
    )
