"""``paragon-data finetune``, ``report`` and ``demo``: fine-tuning on collected data, reports, the whole loop."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from paragon_data.cli.common import (
    JsonOption,
    WorkspaceOption,
    console,
    err_console,
    load_workspace,
    print_json,
    quiet_transformers,
    user_errors,
)


def finetune(
    workspace: WorkspaceOption = Path("."),
    from_: Annotated[
        str,
        typer.Option("--from", help="The parent checkpoint: a .pt file, a run folder or a run id (RUN/best)."),
    ] = ...,  # type: ignore[assignment]
    recipe: Annotated[
        str, typer.Option("--recipe", "-r", help="A recipe file, or the name of a shipped one (human).")
    ] = "human",
    source: Annotated[
        Optional[str],
        typer.Option(
            help="Override [data] source: human (people), collected (people and the simulated crowd), simulated."
        ),
    ] = None,
    max_steps: Annotated[Optional[int], typer.Option(min=1, help="Override [train] max_steps.")] = None,
    device: Annotated[Optional[str], typer.Option(help="Override [train] device: cpu, cuda, cuda:N.")] = None,
    batch_size: Annotated[Optional[int], typer.Option(min=1, help="Override [train] batch_size.")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Override [train] seed.")] = None,
    set_: Annotated[
        Optional[list[str]],
        typer.Option("--set", help="Override any recipe value: section.key=value (e.g. train.patience=10)."),
    ] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from its checkpoint.")] = False,
    run_name: Annotated[Optional[str], typer.Option(help="Name the run instead of <recipe>-<hash>.")] = None,
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
    as_json: JsonOption = False,
) -> None:
    """Fine-tune a checkpoint on the approved human train split, early stopping on its val split.

    \b
    Example: paragon-data finetune -w ws --from pretrain-1a2b3c --recipe human --source collected
    """
    from paragon import finetune as run_finetune

    ws = load_workspace(workspace)
    quiet_transformers()
    with user_errors():
        result = run_finetune(
            ws,
            from_,
            recipe,
            set_ or [],
            source=source,
            max_steps=max_steps,
            device=device,
            batch_size=batch_size,
            seed=seed,
            resume=resume,
            run_name=run_name,
            progress=progress,
            console=err_console,
        )
    if as_json:
        fields = ("run_id", "checkpoint", "parent", "n_train", "n_val", "already_done", "training", "notes")
        print_json({name: getattr(result, name) for name in fields}, data=result.recipe.data)
        return
    for note in result.notes:
        console.print(f"note: {escape(note)}", highlight=False)
    data = result.recipe.data
    console.print(
        f"fine-tuning data: {data.source}/{data.split} ({result.n_train} examples), "
        f"validation {data.source}/{data.val_split or '-'} ({result.n_val}); parent {escape(result.parent)}",
        highlight=False,
    )
    t = result.training
    if t is not None:
        console.print(
            f"run {t.run_id} (finetune): steps {t.start_step} -> {t.step}, loss {t.final_loss:.4f}"
            + (f", best val loss {t.best_val:.4f}" if t.best_val is not None else "")
            + (", stopped early" if t.stopped_early else ""),
            highlight=False,
        )
    console.print(f"checkpoint {escape(ws.relative(result.checkpoint))}", highlight=False)
    console.print(
        f"next: paragon-data evaluate -w {escape(str(workspace))} --ckpt {escape(result.parent)} "
        f"--ckpt {result.run_id} --source {data.source} --split test",
        highlight=False,
        soft_wrap=True,
    )


def report(
    workspace: WorkspaceOption = Path("."),
    runs: Annotated[
        str,
        typer.Option(
            "--runs",
            help="Comma-separated evaluation ids, training run ids (their latest evaluation per data selection) "
            "or checkpoints; empty = every run's latest evaluations.",
        ),
    ] = "",
    out: Annotated[
        Optional[Path],
        typer.Option("--out", "-o", help="The HTML file (default WS/reports/report.html); JSON and CSV go beside it."),
    ] = None,
    gallery: Annotated[int, typer.Option(min=0, help="Best and worst cases each in the gallery.")] = 4,
    gallery_eval: Annotated[
        Optional[str], typer.Option(help="The evaluation (or run) the gallery shows (default: a fine-tuned one).")
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Write one self-contained HTML report of the runs, with report.json and report_metrics.csv beside it.

    \b
    Example: paragon-data report -w ws --out ws/reports/report.html
    """
    from paragon_data.report import write_report

    ws = load_workspace(workspace)
    with user_errors():
        paths = write_report(ws, [r for r in runs.split(",") if r.strip()], out, gallery, gallery_eval)
    data = paths.data
    if as_json:
        print_json(
            {"html": paths.html, "json": paths.json, "csv": paths.csv, "notes": data["notes"]},
            evaluations=data["evaluations"],
        )
        return
    for note in data["notes"]:
        console.print(f"note: {escape(note)}", highlight=False)
    for ev in data["evaluations"]:
        console.print(
            f"  {ev['eval_id']} {escape(ev['label'])} ({ev['kind']}) on {escape(ev['selection_key'])}: "
            f"{100 * ev['success']:.1f} ± {100 * ev['success_std']:.1f} (n={ev['n_examples']})",
            highlight=False,
        )
    console.print(f"report {escape(str(paths.html))}", highlight=False)
    console.print(f"numbers {escape(str(paths.json))}, {escape(str(paths.csv))}", highlight=False)


def demo(
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder of the demo (workspace OUT/ws).")] = Path(
        "paragon-demo"
    ),
    scenes: Annotated[Optional[int], typer.Option(min=10, help="Scenes to generate (default 300).")] = None,
    pretrain: Annotated[
        bool,
        typer.Option(
            "--pretrain", help="Pretrain a small model on the workspace instead of fine-tuning the shipped checkpoint."
        ),
    ] = False,
    pretrain_steps: Annotated[
        Optional[int], typer.Option(min=1, help="Pretraining steps with --pretrain (default 400).")
    ] = None,
    finetune_steps: Annotated[
        Optional[int], typer.Option(min=1, help="Fine-tuning steps at most (default 200).")
    ] = None,
    repeats: Annotated[Optional[int], typer.Option(min=1, help="Evaluation repeats (default 3).")] = None,
    processes: Annotated[
        Optional[int], typer.Option("--processes", min=1, help="Generator processes (default 2).")
    ] = None,
    threads: Annotated[Optional[int], typer.Option(min=0, help="Torch threads (default 1; 0 = torch default).")] = None,
    size: Annotated[Optional[str], typer.Option(help="Image size WIDTHxHEIGHT (default 320x240).")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed of every stage (default 0).")] = None,
    progress: Annotated[bool, typer.Option(help="Show the training progress bars.")] = True,
) -> None:
    """The whole loop with embedded defaults: generate, HITs, simulated crowd, ingest, QC, verification
    round, split, fine-tune the shipped checkpoint (or --pretrain a small model first), evaluate, report.
    Re-running resumes.

    \b
    Example: paragon-data demo --out paragon-demo
    """
    from dataclasses import replace

    from paragon_data.demo import STAGES, DemoConfig, run_demo

    quiet_transformers()
    with user_errors():
        changes = {
            "scenes": scenes,
            "pretrain_steps": pretrain_steps,
            "finetune_steps": finetune_steps,
            "repeats": repeats,
            "generate_workers": processes,
            "threads": threads,
            "seed": seed,
        }
        if pretrain:
            changes["pretrained"] = ""
        elif pretrain_steps is not None:
            raise ValueError("--pretrain-steps sets the steps of --pretrain: pass both, or neither")
        if size:
            width, _, height = size.lower().partition("x")
            if not (width.isdigit() and height.isdigit()):
                raise ValueError(f"--size {size!r}: expected WIDTHxHEIGHT, e.g. 320x240")
            changes.update(width=int(width), height=int(height))
        config = replace(DemoConfig(), **{k: v for k, v in changes.items() if v is not None})
        console.print(f"paragon demo in {escape(str(out.resolve()))}", highlight=False)

        def on_stage(i: int, name: str) -> None:
            console.print(f"[bold][{i}/{len(STAGES)}] {name}[/] ...", highlight=False)

        def on_done(i: int, stage) -> None:
            tag = "already done: " if stage.skipped else ""
            console.print(f"      {tag}{escape(stage.message)} [dim]({stage.seconds:.1f} s)[/]", highlight=False)

        start = time.perf_counter()
        try:
            result = run_demo(out, config, on_stage, on_done, progress=progress, console=console)
        except KeyboardInterrupt:
            err_console.print("interrupted: run the same command again to resume")
            raise typer.Exit(code=130) from None
    console.print(f"done in {time.perf_counter() - start:.0f} s; report: {escape(str(result.report))}", highlight=False)
