"""Drive a running collection server with many concurrent annotators (the load test and the benchmark).

Each client is one annotator with its own HTTP connection: it asks for its HIT
(``next.json``), answers every pair, and submits, until it has submitted its share or nothing is
left. The whole run is bounded by a deadline, so it always stops by itself. Every answer text is
unique, so a checker can find each acknowledged answer in the store and in ``results.csv``.
"""

from __future__ import annotations

import asyncio
import json
import ssl
import time
from dataclasses import dataclass, field

import httpx

JSON = {"accept": "application/json"}


@dataclass
class LoadResult:
    acknowledged: list[tuple[str, str, str]] = field(default_factory=list)  # (annotator path, hit_id, text of pair 1)
    duplicates: int = 0  # submissions the server answered "duplicate" (none are sent on purpose)
    errors: list[str] = field(default_factory=list)
    submit_latencies: list[float] = field(default_factory=list)  # seconds per POST /submit
    next_latencies: list[float] = field(default_factory=list)  # seconds per GET /next.json
    elapsed: float = 0.0
    timed_out: bool = False

    @staticmethod
    def percentile(values: list[float], q: float) -> float:
        if not values:
            return float("nan")
        ordered = sorted(values)
        return ordered[min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))]

    def summary(self) -> dict:
        return {
            "acknowledged": len(self.acknowledged),
            "elapsed_s": round(self.elapsed, 3),
            "submissions_per_second": round(len(self.acknowledged) / self.elapsed, 1) if self.elapsed else 0.0,
            "submit_p50_ms": round(1000 * self.percentile(self.submit_latencies, 50), 2),
            "submit_p95_ms": round(1000 * self.percentile(self.submit_latencies, 95), 2),
            "next_p50_ms": round(1000 * self.percentile(self.next_latencies, 50), 2),
            "next_p95_ms": round(1000 * self.percentile(self.next_latencies, 95), 2),
            "errors": len(self.errors),
            "timed_out": self.timed_out,
        }


def form_for(hit: dict, text: str) -> dict[str, str]:
    """A valid submission of ``next.json``'s HIT, every instruction built from ``text``."""
    form = {"batch_id": hit["batch_id"], "hit_id": hit["hit_id"]}
    for unit in hit["units"]:
        k = unit["position"]
        form[f"task_id_{k}"] = unit["task_id"]
        form[f"instruction_{k}"] = f"{text} (pair {k})"
        form[f"seconds_{k}"] = "7.5"
        form[f"pasted_{k}"] = "false"
    return form


async def _client(http: httpx.AsyncClient, path: str, answers: int, result: LoadResult) -> None:
    for i in range(answers):
        start = time.perf_counter()
        response = await http.get(f"{path}/next.json")
        result.next_latencies.append(time.perf_counter() - start)
        if response.status_code != 200:
            result.errors.append(f"{path} next.json: {response.status_code} {response.text[:200]}")
            return
        hit = response.json()
        if not hit["hit_id"]:
            return
        text = f"Client {path[-6:]} answer {i}: move the mug to the left of the bowl"
        start = time.perf_counter()
        response = await http.post(f"{path}/submit", data=form_for(hit, text))
        result.submit_latencies.append(time.perf_counter() - start)
        if response.status_code != 200:
            result.errors.append(f"{path} submit: {response.status_code} {response.text[:200]}")
            return
        if response.json()["status"] == "stored":
            result.acknowledged.append((path, hit["hit_id"], f"{text} (pair 1)"))
        else:
            result.duplicates += 1


class RawHTTP:
    """A minimal HTTP/1.1 keep-alive client on one loopback connection: a tenth of httpx's CPU per
    request, so that a benchmark on a small machine measures the server more than its clients."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def request(self, method: str, path: str, body: bytes = b"") -> tuple[int, bytes]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        head = f"{method} {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nAccept: application/json\r\n"
        if body:
            head += f"Content-Type: application/x-www-form-urlencoded\r\nContent-Length: {len(body)}\r\n"
        self.writer.write(head.encode("ascii") + b"\r\n" + body)
        status_line = await self.reader.readline()
        status = int(status_line.split()[1])
        length = 0
        while (line := await self.reader.readline()) not in (b"\r\n", b""):
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        return status, await self.reader.readexactly(length)

    async def aclose(self) -> None:
        if self.writer is not None:
            self.writer.close()


async def _raw_client(http: RawHTTP, path: str, answers: int, result: LoadResult) -> None:
    from urllib.parse import urlencode

    for i in range(answers):
        start = time.perf_counter()
        status, body = await http.request("GET", f"{path}/next.json")
        result.next_latencies.append(time.perf_counter() - start)
        if status != 200:
            result.errors.append(f"{path} next.json: {status} {body[:200]!r}")
            return
        hit = json.loads(body)
        if not hit["hit_id"]:
            return
        text = f"Client {path[-6:]} answer {i}: move the mug to the left of the bowl"
        start = time.perf_counter()
        status, body = await http.request("POST", f"{path}/submit", urlencode(form_for(hit, text)).encode())
        result.submit_latencies.append(time.perf_counter() - start)
        if status != 200:
            result.errors.append(f"{path} submit: {status} {body[:200]!r}")
            return
        if json.loads(body)["status"] == "stored":
            result.acknowledged.append((path, hit["hit_id"], f"{text} (pair 1)"))
        else:
            result.duplicates += 1


async def run_load(
    base_url: str,
    paths: list[str],
    answers_per_client: int | list[int],
    deadline_s: float = 60.0,
    client: str = "httpx",
) -> LoadResult:
    """Every annotator link path in ``paths`` submits up to its share of HITs, all at once.

    ``answers_per_client``: one share for all, or one per path. The clients (one connection each)
    are made before the clock starts: an ``httpx.AsyncClient`` loads the system's CA certificates
    when made (about 50 ms of CPU), so they share one SSL context, unused on plain http.
    ``client="raw"`` uses ``RawHTTP`` instead of httpx (plain http only).
    """
    shares = answers_per_client if isinstance(answers_per_client, list) else [answers_per_client] * len(paths)
    result = LoadResult()
    context = ssl.create_default_context()
    limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
    if client == "raw":
        url = httpx.URL(base_url)
        clients: list = [RawHTTP(url.host, url.port or 80) for _ in paths]
        work = _raw_client
    else:
        clients = [
            httpx.AsyncClient(base_url=base_url, headers=JSON, timeout=30.0, verify=context, limits=limits)
            for _ in paths
        ]
        work = _client
    try:
        start = time.perf_counter()
        tasks = [
            asyncio.ensure_future(work(http, path, share, result)) for http, path, share in zip(clients, paths, shares)
        ]
        done, pending = await asyncio.wait(tasks, timeout=deadline_s)
        result.elapsed = time.perf_counter() - start
        for task in pending:
            task.cancel()
        if pending:
            result.timed_out = True
            await asyncio.gather(*pending, return_exceptions=True)
        for task in done:
            if task.exception() is not None:
                result.errors.append(repr(task.exception()))
    finally:
        await asyncio.gather(*(http.aclose() for http in clients))
    return result


def verify(batch_dir, result: LoadResult, annotator_of_path: dict[str, str]) -> dict:
    """Compare what was acknowledged with the store and with a fresh ``results.csv``.

    lost: acknowledged answers missing from the store or the CSV (by annotator, HIT and text);
    duplicated: (annotator, HIT) pairs or AssignmentIds appearing more than once;
    over_assigned: HITs with more submissions than the batch's assignments.
    """
    import json
    from collections import Counter
    from pathlib import Path

    from paragon_data import mturk_format as mt
    from paragon_data.serve.batch import load_batch
    from paragon_data.serve.export import export_results
    from paragon_data.serve.store import STORE_NAME, Store

    batch = load_batch(Path(batch_dir))
    store = Store(batch.folder / STORE_NAME, batch.batch_id)
    try:
        rows = store.submitted()
        path, _ = export_results(batch, store)
    finally:
        store.close()
    stored = {(r["annotator_id"], r["hit_id"]): json.loads(r["answers"]).get("instruction_1") for r in rows}
    _, csv_rows = mt.read_results_csv(path)
    exported = {
        (r["WorkerId"], r["HITId"]): json.loads(r["Answer.taskAnswers"])[0].get("instruction_1") for r in csv_rows
    }
    expected = {(annotator_of_path[p], hit_id): text for p, hit_id, text in result.acknowledged}
    lost_store = sum(1 for key, text in expected.items() if stored.get(key) != text)
    lost_csv = sum(1 for key, text in expected.items() if exported.get(key) != text)
    pair_counts = Counter((r["WorkerId"], r["HITId"]) for r in csv_rows)
    assignment_counts = Counter(r["AssignmentId"] for r in csv_rows)
    per_hit = Counter(r["HITId"] for r in csv_rows)
    return {
        "acknowledged": len(result.acknowledged),
        "acknowledged_twice": len(result.acknowledged) - len(expected),
        "stored": len(rows),
        "exported": len(csv_rows),
        "lost": max(lost_store, lost_csv),
        "duplicated": sum(c - 1 for c in pair_counts.values()) + sum(c - 1 for c in assignment_counts.values()),
        "over_assigned": sum(1 for c in per_hit.values() if c > batch.assignments),
    }
