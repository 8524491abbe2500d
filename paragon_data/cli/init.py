"""``paragon-data init``: create a workspace."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from paragon_data.cli.common import console, user_errors
from paragon_data.workspace import CONFIG_NAME, DB_NAME, init_workspace


def init(
    directory: Annotated[Path, typer.Argument(help="Folder to create the workspace in.")] = Path("."),
    images: Annotated[
        Optional[str],
        typer.Option(help="Keep generated images at this URI (s3://bucket/prefix, gs://..., file://...) [storage]."),
    ] = None,
) -> None:
    """Create a workspace: paragon.toml, the DuckDB database and its folders. Safe to re-run.

    \b
    Example: paragon-data init ws
    Images in an object store (docs/scale.md): paragon-data init ws --images s3://bucket/ws
    """
    with user_errors():
        workspace = init_workspace(directory, images)
    where = workspace.config.storage.images or "images/"
    console.print(f"workspace ready at {workspace.root} ({CONFIG_NAME}, {DB_NAME}; images in {where})")
