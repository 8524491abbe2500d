"""The ``paragon-data`` command line: one Typer app, one module per command group."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from paragon_data import __version__
from paragon_data.cli import data, generate, init, serve, stats
from paragon_data.cli import hits as hits_cli
from paragon_data.cli import model as model_cli
from paragon_data.cli import prolific as prolific_cli
from paragon_data.cli import report as report_cli

app = typer.Typer(
    name="paragon-data",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts name config tables, "[qc]": plain text, not Rich markup
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"paragon-data {__version__}")
        raise typer.Exit()


@app.callback()
def _options(
    ctx: typer.Context,
    version: Annotated[
        Optional[bool],
        typer.Option("--version", callback=_print_version, is_eager=True, help="Print the version and exit."),
    ] = None,
    no_wait: Annotated[
        bool,
        typer.Option(
            "--no-wait",
            envvar="PARAGON_NO_WAIT",
            help="When another process holds the workspace database, fail at once (exit code 75) instead of waiting.",
        ),
    ] = False,
) -> None:
    """Build, collect, clean and learn from language-conditioned object-placement data.

    \b
    Example: paragon-data init ws && paragon-data generate -w ws --scenes 50
    """
    from paragon_data.workspace import fail_when_busy

    fail_when_busy(no_wait)
    ctx.call_on_close(lambda: fail_when_busy(False))  # the setting lasts one command (tests run many)


app.command("init")(init.init)
app.command("generate")(generate.generate)
app.command("make-hits")(hits_cli.make_hits)
app.command("simulate-workers")(hits_cli.simulate_workers)
app.command("serve")(serve.serve)
app.command("export-results")(serve.export_results)
app.command("ingest")(data.ingest)
app.command("raw")(data.raw)
app.command("qc")(data.qc)
app.command("workers")(data.workers)
app.command("decisions")(data.decisions)
app.command("split")(data.split)
app.command("export")(data.export)
app.command("stats")(stats.stats)
app.command("train")(model_cli.train)
app.command("evaluate")(model_cli.evaluate)
app.command("predict")(model_cli.predict)
app.command("export-weights")(model_cli.export_weights)
app.command("finetune")(report_cli.finetune)
app.command("report")(report_cli.report)
app.command("demo")(report_cli.demo)
app.add_typer(prolific_cli.app, name="prolific")


def main() -> None:
    app()
