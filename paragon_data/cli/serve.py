"""``paragon-data serve`` and ``paragon-data export-results``: collect a batch's answers without MTurk."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from paragon_data.cli.common import console, err_console, user_errors, with_options
from paragon_data.config import ConfigError, ServeConfig, load_config

BatchDirArgument = Annotated[
    Path, typer.Argument(help="The batch folder written by make-hits (holds batch.json).", show_default=False)
]


def serve_config_for(batch_dir: Path) -> ServeConfig:
    """``[serve]`` of the workspace the batch came from (batch.json names it), else the defaults."""
    import json

    from paragon_data.hits import batch_workspace

    try:
        manifest = json.loads((batch_dir / "batch.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return ServeConfig()
    if not manifest.get("workspace"):
        return ServeConfig()
    toml = batch_workspace(batch_dir, manifest) / "paragon.toml"
    return load_config(toml).serve if toml.is_file() else ServeConfig()


def serve(
    batch_dir: BatchDirArgument,
    port: Annotated[
        Optional[int], typer.Option(help="TCP port (default: the workspace config serve.port, 8000).")
    ] = None,
    host: Annotated[Optional[str], typer.Option(help="Address to listen on (default 127.0.0.1).")] = None,
    annotators: Annotated[
        Optional[int], typer.Option(min=0, help="Link annotators to have; more are added on a restart.")
    ] = None,
    timeout_minutes: Annotated[
        Optional[float], typer.Option(help="A HIT not submitted this long after it was handed out is offered again.")
    ] = None,
    completion_url: Annotated[
        str, typer.Option(help="Prolific completion URL; turns Prolific entry (/p?PROLIFIC_PID=...) on.")
    ] = "",
    completion_code: Annotated[
        str, typer.Option(help="Completion code to send Prolific participants with (default: stored or random).")
    ] = "",
    max_hits: Annotated[
        Optional[int], typer.Option(min=0, help="HITs one annotator may submit (0 = no limit).")
    ] = None,
    public_url: Annotated[
        str, typer.Option(help="Base URL annotators reach the server at, if not http://HOST:PORT (a proxy).")
    ] = "",
    prolific_study: Annotated[
        str, typer.Option(help="Prolific STUDY_ID: Prolific entry then takes participants of this study only.")
    ] = "",
    access_log: Annotated[
        bool, typer.Option(help="Log every request (the log then holds annotators' tokens).")
    ] = False,
) -> None:
    """Serve a batch's HITs to annotators over HTTP and store every answer durably.

    Links go to BATCH_DIR/serve_links.txt (private, 0600); answers to BATCH_DIR/collect.sqlite.
    Stop with Ctrl-C; a restart continues where it stopped.

    \b
    Example: paragon-data serve ws/hits/b1a2b3c4d --port 8000
    """
    from paragon_data.serve.app import ServeSettings, create_app
    from paragon_data.serve.links import prepare_links
    from paragon_data.serve.server import base_url, is_loopback, listen, make_server

    batch_dir = batch_dir.resolve()
    with user_errors():
        config = with_options(
            serve_config_for(batch_dir),
            "serve",
            port=("--port", port),
            host=("--host", host),
            annotators=("--annotators", annotators),
            timeout_minutes=("--timeout-minutes", timeout_minutes),
            max_hits_per_annotator=("--max-hits", max_hits),
        )
        settings = ServeSettings(
            timeout_minutes=config.timeout_minutes,
            completion_url=completion_url,
            completion_code=completion_code,
            max_hits_per_annotator=config.max_hits_per_annotator,
            recent_answers=config.recent_answers,
            prolific_study_id=prolific_study,
            prolific_new_per_address=config.prolific_new_per_address,
            prolific_new_per_minute=config.prolific_new_per_minute,
        )
        links_base = base_url(config.host, config.port, public_url)
        sock = listen(config.host, config.port)  # before any link is printed: a busy port stops here
        try:
            app = create_app(batch_dir, settings)
        except RuntimeError as error:  # StoreError: the store belongs to another batch
            sock.close()
            raise ConfigError(str(error)) from error
        collector = app.state.collector
        links = prepare_links(collector.store, batch_dir, links_base, config.annotators, bool(completion_url))
    batch = collector.batch
    console.print(
        f"{'verify ' if batch.kind == 'verify' else ''}batch {batch.batch_id}: {len(batch.hits)} HITs x "
        f"{batch.assignments} assignments, {batch.pairs_per_hit} {'units' if batch.kind == 'verify' else 'pairs'} "
        f"per HIT; answers go to {collector.store.path}",
        highlight=False,
        soft_wrap=True,
    )
    console.print(f"links (also in {links.path}, keep it private):", highlight=False, soft_wrap=True)
    for line in links.lines():
        label, url = line.split("\t", 1)
        console.print(f"  {label:<9} {url}", highlight=False, soft_wrap=True)
    if completion_url:
        console.print(f"Prolific completion code: {collector.completion_code}", highlight=False)
    if not is_loopback(config.host):
        err_console.print(
            f"[bold yellow]warning:[/] serving plain HTTP on {config.host}, which other machines reach: the "
            "tokens in the links travel unencrypted. Listen on 127.0.0.1 behind a TLS reverse proxy "
            "(docs/serve.md).",
            highlight=False,
            soft_wrap=True,
        )
    shown_host = f"[{config.host}]" if ":" in config.host else config.host
    console.print(f"serving on http://{shown_host}:{config.port} (Ctrl-C to stop)", highlight=False)
    make_server(app, access_log).run(sockets=[sock])


def export_results(
    batch_dir: BatchDirArgument,
    out: Annotated[Optional[Path], typer.Option(help="Where to write (default: BATCH_DIR/results.csv).")] = None,
) -> None:
    """Write the answers collected by serve as MTurk batch results (BATCH_DIR/results.csv).

    Safe while the server runs: it reads a consistent snapshot of the store.

    \b
    Example: paragon-data export-results ws/hits/b1a2b3c4d
    """
    from paragon_data.serve.batch import load_batch
    from paragon_data.serve.export import export_results as write
    from paragon_data.serve.store import STORE_NAME, Store

    with user_errors():
        batch = load_batch(batch_dir)
        store_path = batch.folder / STORE_NAME
        if not store_path.is_file():
            raise ValueError(
                f"{store_path} does not exist: nothing was collected; start with: paragon-data serve {batch_dir}"
            )
        try:
            store = Store(store_path, batch.batch_id)
        except RuntimeError as error:
            raise ConfigError(str(error)) from error
        try:
            path, rows = write(batch, store, out)
        finally:
            store.close()
    console.print(f"wrote {rows} answers to {path}", highlight=False)
