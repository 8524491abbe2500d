"""Load on loopback: 500 answers from 50 concurrent clients against the real server process,
none lost or duplicated, in the store and in results.csv. Bounded: 500 answers, 60 s at most."""

from __future__ import annotations

import asyncio
import json
import sqlite3
from pathlib import Path

import httpx
import pytest

from paragon_data.serve.loadgen import JSON, form_for, run_load, verify

from .conftest import make_hits_batch

pytestmark = pytest.mark.slow

CLIENTS, PER_CLIENT = 50, 10


@pytest.fixture(scope="module")
def load_batch(generated_workspace: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every generated task in 1-pair HITs with 50 assignments each: room for 50 x (number of tasks) answers."""
    return make_hits_batch(generated_workspace, tmp_path_factory.mktemp("load"), tasks=12, pairs=1, assignments=50)


def test_500_answers_from_50_concurrent_clients_none_lost_or_duplicated(load_batch: Path, serve_process) -> None:
    manifest = json.loads((load_batch / "batch.json").read_text())
    assert len(manifest["hits"]) * manifest["settings"]["assignments"] >= CLIENTS * PER_CLIENT
    server = serve_process(load_batch, "--annotators", str(CLIENTS))
    links = server.links()
    annotator_of = {httpx.URL(url).path: label for label, url in links.items() if label.startswith("ANN")}
    assert len(annotator_of) == CLIENTS

    result = asyncio.run(run_load(server.url, sorted(annotator_of), PER_CLIENT, deadline_s=60.0))
    assert not result.timed_out and not result.errors, result.errors[:5]
    assert len(result.acknowledged) == CLIENTS * PER_CLIENT and result.duplicates == 0

    # every client sends one of its answers again, all at once: acknowledged as duplicates, stored once
    async def resend() -> list[str]:
        hits = {h["hit_id"]: {"batch_id": manifest["batch_id"], **h} for h in manifest["hits"]}
        firsts: dict[str, str] = {}
        for path, hit_id, _ in result.acknowledged:
            firsts.setdefault(path, hit_id)
        async with httpx.AsyncClient(base_url=server.url, headers=JSON) as http:
            sends = [
                http.post(f"{p}/submit", data=form_for(hits[h], "the same HIT, sent again")) for p, h in firsts.items()
            ]
            replies = await asyncio.gather(*sends)
        return [reply.json()["status"] for reply in replies]

    assert asyncio.run(resend()) == ["duplicate"] * CLIENTS

    check = verify(load_batch, result, annotator_of)
    assert check == {
        "acknowledged": 500,
        "acknowledged_twice": 0,
        "stored": 500,
        "exported": 500,
        "lost": 0,
        "duplicated": 0,
        "over_assigned": 0,
    }
    with sqlite3.connect(load_batch / "collect.sqlite") as con:
        assert con.execute("SELECT count(*) FROM assignments WHERE submitted_at IS NOT NULL").fetchone()[0] == 500
        assert (
            con.execute(
                "SELECT count(DISTINCT assignment_id) FROM assignments WHERE submitted_at IS NOT NULL"
            ).fetchone()[0]
            == 500
        )
        per_hit = con.execute("SELECT max(n) FROM (SELECT count(*) AS n FROM assignments GROUP BY hit_id)").fetchone()
    assert per_hit[0] <= 50
