"""``paragon-data make-hits`` and ``paragon-data simulate-workers``: crowd batches and a simulated crowd."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Optional

import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from paragon_data.cli.common import (
    EXIT_USAGE,
    JsonOption,
    WorkspaceOption,
    console,
    err_console,
    error,
    load_workspace,
    print_json,
    user_errors,
    with_options,
)


def make_hits(
    workspace: WorkspaceOption = Path("."),
    kind: Annotated[
        str, typer.Option("--kind", help="write: people describe moves; verify: people follow collected instructions.")
    ] = "write",
    tasks: Annotated[
        Optional[int],
        typer.Option(
            "--tasks", min=1, help="Pairs in the batch, a multiple of --pairs-per-hit (required for write batches)."
        ),
    ] = None,
    pairs_per_hit: Annotated[
        Optional[int], typer.Option("--pairs-per-hit", "-k", help="K: pairs per HIT (default: [hits]).")
    ] = None,
    assignments: Annotated[
        Optional[int], typer.Option("--assignments", "-a", help="A: distinct workers per HIT (default: [hits]).")
    ] = None,
    reward: Annotated[
        Optional[float], typer.Option("--reward", help="US dollars per assignment, whole cents (default: [hits]).")
    ] = None,
    gold_fraction: Annotated[
        Optional[float], typer.Option("--gold-fraction", help="Share of pairs that are gold units (default: [hits]).")
    ] = None,
    image_base_url: Annotated[
        Optional[str],
        typer.Option("--image-base-url", help="URL the batch's images/ folder will be served from (default: none)."),
    ] = None,
    seconds_per_pair: Annotated[
        Optional[float], typer.Option("--seconds-per-pair", help="Assumed seconds per pair, for the pay estimate.")
    ] = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed of task choice and order (default: [hits]).")] = None,
    out: Annotated[
        Optional[Path], typer.Option("--out", "-o", help="Batch folder to create (default: WS/hits/<batch_id>).")
    ] = None,
    split: Annotated[
        str, typer.Option("--split", help="Draw tasks of this structured split only: train, test or all.")
    ] = "all",
    units_per_hit: Annotated[
        Optional[int], typer.Option("--units-per-hit", help="Verify: instructions per HIT (default: [verify]).")
    ] = None,
    verifiers: Annotated[
        Optional[int],
        typer.Option("--verifiers", help="Verify: distinct people per instruction = assignments (default: [verify])."),
    ] = None,
    from_batch: Annotated[
        Optional[list[str]],
        typer.Option("--from-batch", help="Verify: instructions of this write batch only (repeatable; default: all)."),
    ] = None,
    seconds_per_unit: Annotated[
        Optional[float],
        typer.Option("--seconds-per-unit", help="Verify: assumed seconds per unit, for the pay estimate."),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Make a HIT batch: MTurk layout, input CSV, HTMLQuestion XML, preview.

    Write batches (the default) show tasks not yet in any batch; verify batches (--kind verify)
    show collected instructions (approved or in review) for other people to follow by clicking.

    \b
    Example: paragon-data make-hits -w ws --tasks 150 --pairs-per-hit 5 --assignments 3 --reward 1.40
    Example: paragon-data make-hits -w ws --kind verify --verifiers 2 --units-per-hit 5 --from-batch b1a2b3c4d
    """
    from paragon_data.hits import build_batch

    ws = load_workspace(workspace)
    write_only = {"--tasks": tasks, "--pairs-per-hit": pairs_per_hit, "--assignments": assignments}
    write_only.update({"--seconds-per-pair": seconds_per_pair, "--split": None if split == "all" else split})
    verify_only = {"--units-per-hit": units_per_hit, "--verifiers": verifiers, "--from-batch": from_batch}
    verify_only["--seconds-per-unit"] = seconds_per_unit
    if kind not in ("write", "verify"):
        _usage_error(f"--kind {kind}: expected write or verify")
    other = write_only if kind == "verify" else verify_only
    given = [name for name, value in other.items() if value is not None]
    if given:
        _usage_error(f"{', '.join(given)}: not an option of {kind} batches (see paragon-data make-hits --help)")
    if kind == "verify":
        shared = dict(reward=reward, gold_fraction=gold_fraction, image_base_url=image_base_url, seed=seed, out=out)
        _make_verify_hits(ws, verify_only, shared, as_json)
        return
    if tasks is None:
        _usage_error("--tasks N is required for write batches: the number of pairs in the batch")
    if split not in ("train", "test", "all"):
        _usage_error(f"--split {split}: expected train, test or all")
    with user_errors():
        config = with_options(
            ws.config.hits,
            "hits",
            pairs_per_hit=("--pairs-per-hit", pairs_per_hit),
            assignments=("--assignments", assignments),
            reward_usd=("--reward", reward),
            gold_fraction=("--gold-fraction", gold_fraction),
            image_base_url=("--image-base-url", image_base_url),
            seconds_per_pair=("--seconds-per-pair", seconds_per_pair),
            seed=("--seed", seed),
        )
        summary = build_batch(ws, config, tasks, out=out, split=None if split == "all" else split)
    if as_json:
        print_json(summary)
        return
    console.print(
        f"batch {summary.batch_id}: {summary.n_hits} HITs x {config.pairs_per_hit} pairs, "
        f"{config.assignments} assignments each, {summary.n_gold} gold units -> {escape(str(summary.folder))}",
        highlight=False,
    )
    for category, count in sorted(summary.categories.items()):
        console.print(f"  {category}: {count}", highlight=False)
    _print_cost(summary.cost, summary.warnings, "pair")


def _usage_error(message: str) -> None:
    error(message)
    raise typer.Exit(code=EXIT_USAGE)


def _make_verify_hits(ws, options: dict[str, Any], shared: dict[str, Any], as_json: bool) -> None:
    """``make-hits --kind verify``: the verify batch of the workspace's collected instructions."""
    from paragon_data.verify_hits import build_verify_batch

    with user_errors():
        hits_config = with_options(
            ws.config.hits,
            "hits",
            gold_fraction=("--gold-fraction", shared["gold_fraction"]),
            image_base_url=("--image-base-url", shared["image_base_url"]),
            seed=("--seed", shared["seed"]),
        )
        config = with_options(
            ws.config.verify,
            "verify",
            units_per_hit=("--units-per-hit", options["--units-per-hit"]),
            verifiers=("--verifiers", options["--verifiers"]),
            reward_usd=("--reward", shared["reward"]),
            seconds_per_unit=("--seconds-per-unit", options["--seconds-per-unit"]),
        )
        summary = build_verify_batch(ws, hits_config, config, options["--from-batch"] or (), out=shared["out"])
    if as_json:
        print_json(summary)
        return
    console.print(
        f"verify batch {summary.batch_id}: {summary.n_hits} HITs x {config.units_per_hit} units "
        f"({summary.n_instructions} instructions, {summary.n_gold} gold), {summary.verifiers} verifiers each, "
        f"from {', '.join(summary.source_batches)} -> {escape(str(summary.folder))}",
        highlight=False,
    )
    _print_cost(summary.cost, summary.warnings, "unit")


def _print_cost(cost: dict[str, Any], warnings: list[str], unit: str) -> None:
    """The cost and pay lines of a batch summary, then its warnings."""
    console.print(
        f"cost: {cost['assignments']} assignments x ${cost['reward_per_assignment']:.2f} = ${cost['rewards_total']:.2f}"
        f" + MTurk fees ${cost['fees_total']:.2f} ({cost['fee_rate']:.0%}) = ${cost['total']:.2f}",
        highlight=False,
    )
    console.print(
        f"pay: ${cost['hourly_pay_usd']:.2f}/h at {cost[f'seconds_per_{unit}']:g} s per {unit} "
        f"(fair: ${cost['fair_hourly_usd']:.2f}/h)",
        highlight=False,
    )
    for warning in warnings:
        err_console.print(f"[bold yellow]warning:[/] {escape(warning)}", highlight=False, soft_wrap=True)


def simulate_workers(
    batch_dir: Annotated[Path, typer.Argument(help="A batch folder made by make-hits.")],
    workers: Annotated[Optional[int], typer.Option("--workers", help="Simulated workers in the pool.")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed of the simulated crowd (default: [crowd]).")] = None,
    bad_fraction: Annotated[
        Optional[float], typer.Option("--bad-fraction", help="Share of bad workers (default: [crowd]).")
    ] = None,
    workspace: Annotated[
        Optional[Path],
        typer.Option("--workspace", "-w", help="The batch's workspace (default: the one batch.json names)."),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Replace a results.csv that holds non-simulated answers.")
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """Fill every assignment of a batch with a simulated crowd: results.csv (MTurk format), simulated_workers.json.

    A verify batch (make-hits --kind verify) gets simulated verifiers: clicks near a place where
    the instruction holds, "cannot follow" where its words cannot be followed, bad verifiers.

    \b
    Example: paragon-data simulate-workers ws/hits/b1a2b3c4d --workers 40 --seed 0
    """
    from paragon_data.crowd import simulate_batch
    from paragon_data.crowd_verify import simulate_verify_batch
    from paragon_data.hits import batch_workspace, load_manifest

    with user_errors():
        manifest = load_manifest(batch_dir)
    simulate = simulate_verify_batch if manifest.get("kind") == "verify" else simulate_batch
    ws = load_workspace(workspace if workspace is not None else batch_workspace(batch_dir, manifest))
    with user_errors():
        config = with_options(
            ws.config.crowd,
            "crowd",
            workers=("--workers", workers),
            seed=("--seed", seed),
            bad_fraction=("--bad-fraction", bad_fraction),
        )
        columns = (TextColumn("simulating"), BarColumn(), MofNCompleteColumn(), TextColumn("HITs"), TimeElapsedColumn())
        with Progress(*columns, console=err_console, transient=True) as progress:
            bar = progress.add_task("hits", total=len(manifest["hits"]))
            summary = simulate(
                batch_dir, ws, config, force=force, on_hit=lambda done, total: progress.update(bar, completed=done)
            )
    if as_json:
        print_json(summary)
        return
    kinds = ", ".join(f"{kind} {count}" for kind, count in sorted(summary.kinds.items()))
    console.print(
        f"batch {summary.batch_id}: {summary.assignments} simulated assignments by {summary.workers_used} of "
        f"{config.workers} workers ({kinds}) -> {escape(str(summary.results))}",
        highlight=False,
    )
    console.print(f"  by kind: {json.dumps(summary.assignments_by_kind, sort_keys=True)}", highlight=False)
