"""The ``paragon-data`` command line: one Typer app, one module per command group."""

from __future__ import annotations

import typer

from paragon_data.cli import generate, init

app = typer.Typer(
    name="paragon-data",
    help="Build, collect, clean and learn from language-conditioned object-placement data.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("init")(init.init)
app.command("generate")(generate.generate)


def main() -> None:
    app()
