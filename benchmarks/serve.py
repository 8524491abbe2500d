"""Benchmark ``serve``: submissions per second from concurrent annotators on loopback.

Usage: python benchmarks/serve.py [--clients 50] [--answers 500] [--batch BATCH_DIR] [--client both|httpx|raw]

Starts the real server (``paragon-data serve``, uvicorn) on a free 127.0.0.1 port, lets
``--clients`` annotators submit ``--answers`` HITs in all (each: GET next.json, POST the form),
then checks the store and a fresh results.csv. Without ``--batch`` it generates a small
workspace and makes a batch of 1-pair HITs with ``--clients`` assignments each; a batch is
copied for every run, so it is never changed.

Two kinds of clients, each against its own fresh server: ``httpx`` (one httpx.AsyncClient per
annotator, as the load test) and ``raw`` (a minimal HTTP/1.1 client, about a tenth of httpx's
CPU per request). On a 2-core machine the clients share the cores with the server, so the raw
run is the one that measures the server. Prints one JSON object: per run, submissions per
second, p50/p95 latency of the submit and next.json requests, lost and duplicated answers, CPU
seconds of the server and of the clients; and the machine's load average (other processes on
the machine take cores from both).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import psutil

from paragon_data.serve.links import LINKS_NAME
from paragon_data.serve.loadgen import run_load, verify


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def make_batch(root: Path, hits_needed: int, assignments: int) -> Path:
    from typer.testing import CliRunner

    from paragon_data.cli import app
    from paragon_data.config import GenerateConfig
    from paragon_data.generate import run_generation
    from paragon_data.workspace import init_workspace

    workspace = init_workspace(root / "ws")
    run_generation(workspace, GenerateConfig(image_width=160, image_height=120, seed=3), scenes=hits_needed, workers=1)
    args = ["make-hits", "-w", str(workspace.root), "--tasks", str(hits_needed), "--pairs-per-hit", "1"]
    args += ["--assignments", str(assignments), "--reward", "0.2", "--out", str(root / "batch")]
    result = CliRunner().invoke(app, args)
    if result.exit_code != 0:
        raise SystemExit(f"make-hits failed: {result.output}")
    return root / "batch"


def cpu_seconds(process: psutil.Process) -> float:
    times = process.cpu_times()
    return times.user + times.system


def run_once(source: Path, root: Path, client: str, clients: int, answers: int, deadline: float) -> dict:
    """One run on a fresh copy of ``source``: a new server process, ``answers`` submissions, the checks."""
    batch_dir = root / f"batch-{client}"
    shutil.copytree(source, batch_dir, ignore=shutil.ignore_patterns("collect.sqlite*", LINKS_NAME, "results.csv"))
    port = free_port()
    command = [sys.executable, "-m", "paragon_data", "serve", str(batch_dir), "--host", "127.0.0.1"]
    command += ["--port", str(port), "--annotators", str(clients)]
    log_path = root / f"serve-{client}.log"
    with log_path.open("w") as log:
        server = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
    try:
        base = f"http://127.0.0.1:{port}"
        for _ in range(400):
            try:
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.05)
        else:
            raise SystemExit(f"the server did not start: {log_path.read_text()}")
        lines = (batch_dir / LINKS_NAME).read_text().splitlines()
        links = dict(line.split("\t", 1) for line in lines if "\t" in line and not line.startswith("#"))
        annotator_of = {httpx.URL(url).path: label for label, url in links.items() if label.startswith("ANN")}
        paths = sorted(annotator_of)[:clients]
        per_client = -(-answers // len(paths))
        shares = [per_client] * len(paths)
        shares[-1] -= per_client * len(paths) - answers  # exactly ``answers`` in all
        server_before, me_before = cpu_seconds(psutil.Process(server.pid)), cpu_seconds(psutil.Process())
        result = asyncio.run(run_load(base, paths, shares, deadline, client=client))
        server_cpu = cpu_seconds(psutil.Process(server.pid)) - server_before
        client_cpu = cpu_seconds(psutil.Process()) - me_before
    finally:
        server.terminate()
        server.wait(timeout=15)
    check = verify(batch_dir, result, annotator_of)
    return {
        **result.summary(),
        "lost": check["lost"],
        "duplicated": check["duplicated"],
        "over_assigned": check["over_assigned"],
        "stored": check["stored"],
        "exported": check["exported"],
        "server_cpu_s": round(server_cpu, 2),
        "server_cpu_ms_per_submission": round(1000 * server_cpu / max(1, len(result.acknowledged)), 2),
        "client_cpu_s": round(client_cpu, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--answers", type=int, default=500, help="submissions in all")
    parser.add_argument("--batch", type=Path, help="an existing batch folder (copied, never changed)")
    parser.add_argument("--client", choices=("both", "httpx", "raw"), default="both")
    parser.add_argument("--deadline", type=float, default=120.0, help="seconds before a run is cut off")
    args = parser.parse_args()
    load_before = round(os.getloadavg()[0], 2)  # other processes on the machine share its cores
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        per_client = -(-args.answers // args.clients)
        source = args.batch or make_batch(root / "made", hits_needed=max(12, per_client + 2), assignments=args.clients)
        kinds = ("httpx", "raw") if args.client == "both" else (args.client,)
        runs = {kind: run_once(source, root, kind, args.clients, args.answers, args.deadline) for kind in kinds}
    report = {
        "clients": args.clients,
        "answers": args.answers,
        "runs": runs,
        "cpus": os.cpu_count(),
        "load_average_1min_before": load_before,
        "load_average_1min_after": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
