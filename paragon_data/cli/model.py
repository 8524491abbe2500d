"""``paragon-data train``, ``evaluate``, ``predict`` and ``export-weights``: the ParaGon model on a workspace."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from paragon_data.cli.common import (
    AddressOption,
    BackendOption,
    JsonOption,
    WorkspaceOption,
    console,
    counting_progress,
    err_console,
    load_workspace,
    print_json,
    quiet_transformers,
    user_errors,
)


def _workspace_for_rank(path: Path):
    """The workspace; under torchrun only rank 0 opens it for writing (DuckDB allows one writer)."""
    if int(os.environ.get("RANK", "0")) == 0:
        return load_workspace(path)
    from paragon_data.config import load_config
    from paragon_data.workspace import CONFIG_NAME, Workspace

    root = path.resolve()
    with user_errors():
        return Workspace(root=root, config=load_config(root / CONFIG_NAME))


def train(
    workspace: WorkspaceOption = Path("."),
    recipe: Annotated[
        str,
        typer.Option("--recipe", "-r", help="A recipe file, or the name of a shipped one (pretrain, pretrain_gpu)."),
    ] = "pretrain",
    max_steps: Annotated[Optional[int], typer.Option(min=1, help="Override [train] max_steps.")] = None,
    device: Annotated[Optional[str], typer.Option(help="Override [train] device: cpu, cuda, cuda:N.")] = None,
    batch_size: Annotated[Optional[int], typer.Option(min=1, help="Override [train] batch_size.")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Override [train] seed.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run from its latest checkpoint.")] = False,
    set_: Annotated[
        Optional[list[str]],
        typer.Option("--set", help="Override any recipe value: section.key=value (e.g. model.num_particles=16)."),
    ] = None,
    run_name: Annotated[Optional[str], typer.Option(help="Name the run instead of <recipe>-<hash>.")] = None,
    from_: Annotated[
        Optional[str],
        typer.Option("--from", help="Start from a checkpoint's weights and config (e.g. pretrained), not afresh."),
    ] = None,
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
    as_json: JsonOption = False,
) -> None:
    """Train the ParaGon model on the workspace's structured training split, as a recipe says.

    \b
    Example: paragon-data train -w ws --recipe pretrain --max-steps 300
    Go on from the shipped checkpoint on your own scenes: paragon-data train -w ws --from pretrained
    """
    from paragon import load_recipe
    from paragon import train as run_training

    ws = _workspace_for_rank(workspace)
    quiet_transformers()
    with user_errors():
        resolved = load_recipe(recipe, set_ or []).with_overrides(
            max_steps=max_steps, device=device, batch_size=batch_size, seed=seed
        )
        result = run_training(
            ws, resolved, resume=resume, parent=from_, run_name=run_name, progress=progress, console=err_console
        )
    if int(os.environ.get("RANK", "0")) != 0:
        return
    if as_json:
        print_json(result, checkpoint_relative=ws.relative(result.checkpoint))
        return
    console.print(
        f"run {result.run_id}: steps {result.start_step} -> {result.step} on {result.n_examples} examples, "
        f"loss {result.final_loss:.4f}, {result.samples_per_s:.1f} samples/s"
        + (", stopped early" if result.stopped_early else "")
        + (f", stopped at the {resolved.train.max_minutes:g}-minute limit (--resume continues)" * result.out_of_time)
    )
    console.print(f"checkpoint {ws.relative(result.checkpoint)}")


def evaluate(
    workspace: WorkspaceOption = Path("."),
    ckpt: Annotated[
        list[str], typer.Option("--ckpt", "-c", help="Checkpoint: a .pt file, a run folder or a run id (repeatable).")
    ] = ...,  # type: ignore[assignment]
    split: Annotated[str, typer.Option(help="The split to evaluate on ('all' for every split).")] = "test",
    source: Annotated[str, typer.Option(help="Instructions: template, human, or another source.")] = "template",
    repeats: Annotated[int, typer.Option(min=1, help="Forward passes with different seeds.")] = 5,
    seed: Annotated[int, typer.Option(help="Base seed of the repeats.")] = 0,
    limit: Annotated[int, typer.Option(min=0, help="At most this many examples (0 = all).")] = 0,
    batch_size: Annotated[int, typer.Option(min=1, help="Examples per forward pass.")] = 64,
    device: Annotated[str, typer.Option(help="cpu, cuda or cuda:N.")] = "cpu",
    relations: Annotated[bool, typer.Option(help="Also print success per relation.")] = True,
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
    set_: Annotated[
        Optional[list[str]],
        typer.Option(
            "--set",
            help="Override an inference setting of the checkpoints: model.key=value "
            "(eval_particles, alpha_eval, free_space_eval_temperature, free_space_sampling, eval_exclude_subject, "
            "eval_close_duplicates, eval_free_space).",
        ),
    ] = None,
    backend: BackendOption = "local",
    address: AddressOption = None,
    as_json: JsonOption = False,
) -> None:
    """success, top1 and placeable per category (single / comp / comp* x ambiguity) and per relation,
    each as mean ± std over repeats with a 95% bootstrap interval over tasks.

    \b
    Example: paragon-data evaluate -w ws --ckpt pretrain-1a2b3c --split test --repeats 5
    """
    from paragon import DataSelection, inference_overrides
    from paragon import evaluate as run_evaluation
    from paragon_data.cluster import session_for

    ws = load_workspace(workspace)
    quiet_transformers()
    with user_errors():
        cluster = session_for(backend, address)
    with user_errors(), cluster, counting_progress("evaluating {task.description}", show=progress) as bar:
        inference = inference_overrides(set_ or [])
        selection = DataSelection(split=None if split == "all" else split, source=source, limit=limit)
        results = []
        for c in ckpt:
            task = bar.add_task(escape(c), total=None)

            def on_progress(done: int, total: int, task: int = task) -> None:
                bar.update(task, completed=done, total=total)

            results.append(
                run_evaluation(
                    ws,
                    c,
                    selection,
                    repeats,
                    seed,
                    batch_size,
                    device,
                    on_progress=on_progress,
                    inference=inference,
                    backend=backend,
                    address=address,
                )
            )
    if as_json:
        print_json({"source": source, "split": split, "evaluations": [_evaluation_record(r) for r in results]})
        return
    title = f"metrics (%) on {source}/{split}: mean ± std over {repeats} repeats [95% bootstrap interval over tasks]"
    for result in results:
        console.print(_metrics_table(result, title, relations))
    if inference:
        console.print("inference settings: " + ", ".join(f"{k}={v}" for k, v in sorted(inference.items())))
    console.print("stored in evaluation_runs, evaluation_metrics and predictions")


def _evaluation_record(result) -> dict:
    """What ``evaluate --json`` prints of one evaluation (its metrics, not the per-example successes)."""
    fields = ("eval_id", "checkpoint", "n_examples", "repeats", "seeds", "seconds", "inference", "metrics")
    return {name: getattr(result, name) for name in fields}


GROUPS = (
    ("overall", "all"),
    ("category", "single"),
    ("category", "comp"),
    ("category", "comp*"),
    *(("cell", f"{c}/{a}") for a in ("unambiguous", "ambiguous") for c in ("single", "comp", "comp*")),
    ("colours", "seen"),
    ("colours", "held-out"),
)


def _metrics_table(result, title: str, relations: bool) -> Table:
    """One checkpoint's table: one row per group (overall, category, category x ambiguity,
    relation), one column per metric."""
    table = Table(title=f"{title}\n{result.eval_id}: {result.checkpoint.parent.name}/{result.checkpoint.stem}")
    table.add_column("group")
    table.add_column("n", justify="right")
    names = list(result.metrics[0].stats)  # paragon_data.programs.METRICS, in order
    for metric in names:
        table.add_column(metric, justify="right")
    groups = list(GROUPS)
    if relations:
        groups += sorted({(m.group_kind, m.group_name) for m in result.metrics if m.group_kind == "relation"})
    for kind, name in groups:
        m = next((m for m in result.metrics if m.group_kind == kind and m.group_name == name), None)
        if m is not None:
            cells = [_stat_cell(m.stats[metric]) for metric in names]
            label = {"relation": f"relation {name}", "colours": f"colours {name}"}.get(kind, name)
            table.add_row(label, str(m.n_examples), *cells)
    return table


def _stat_cell(stat) -> str:
    """``mean ± std [low, high]`` in percent."""
    return f"{100 * stat.mean:.1f} ± {100 * stat.std:.1f} [{100 * stat.ci_low:.1f}, {100 * stat.ci_high:.1f}]"


def predict(
    workspace: WorkspaceOption = Path("."),
    ckpt: Annotated[str, typer.Option("--ckpt", "-c", help="Checkpoint: a .pt file, a run folder or a run id.")] = ...,  # type: ignore[assignment]
    task: Annotated[str, typer.Option("--task", "-t", help="The task id (its scene and before image).")] = ...,  # type: ignore[assignment]
    instruction: Annotated[str, typer.Option("--instruction", "-i", help="The instruction to follow.")] = ...,  # type: ignore[assignment]
    out: Annotated[
        Optional[Path], typer.Option(help="PNG to write (default: reports/predict/<task>-<hash>.png).")
    ] = None,
    top: Annotated[int, typer.Option(min=1, help="Placements to print.")] = 5,
    seed: Annotated[int, typer.Option(help="Seed of the particle draws.")] = 0,
    device: Annotated[str, typer.Option(help="cpu, cuda or cuda:N.")] = "cpu",
) -> None:
    """Print the top placements for one task and instruction, and draw the particles on its before image.

    \b
    Example: paragon-data predict -w ws --ckpt pretrain-1a2b3c --task TASK_ID -i "put the mug left of the bowl"
    """
    from paragon import predict as run_predict

    ws = load_workspace(workspace)
    quiet_transformers()
    with user_errors():
        result = run_predict(ws, ckpt, task, instruction, out=out, seed=seed, device=device)
    table = Table(title=f"top {min(top, len(result.placements))} of {len(result.placements)} particles")
    for column in ("rank", "x (m)", "y (m)", "u (px)", "v (px)", "weight", "satisfies"):
        table.add_column(column, justify="right")
    for rank, p in enumerate(result.placements[:top], start=1):
        table.add_row(
            str(rank),
            f"{p.x:.3f}",
            f"{p.y:.3f}",
            f"{p.u:.0f}",
            f"{p.v:.0f}",
            f"{p.weight:.3f}",
            "yes" if p.satisfies else "no",
        )
    console.print(table)
    console.print(f"success {100 * result.success:.1f}% (weight of the particles where every relation holds)")
    if not result.tokens:
        console.print("the instruction is empty: the placements come from the scene alone")
    if result.dropped:
        console.print(
            f"the model read the first {len(result.tokens)} tokens of the instruction; "
            f"{result.dropped} more were cut (model.max_tokens)"
        )
    if result.attention is not None and result.tokens:
        tokens = result.tokens

        def top(weights) -> str:
            k = int(weights.argmax())
            return f"{tokens[k]!r} ({weights[k]:.2f})"

        console.print(f"parser: subject {top(result.attention['subject'])}", highlight=False)
        for n, (obj, rel) in enumerate(zip(result.attention["objects"], result.attention["relations"]), start=1):
            console.print(f"  slot {n}: object {top(obj)}, relation {top(rel)}", highlight=False)
    if result.image is not None:
        console.print(f"image {result.image}")


def export_weights(
    workspace: WorkspaceOption = Path("."),
    ckpt: Annotated[str, typer.Option("--ckpt", "-c", help="Checkpoint: a .pt file, a run folder or a run id.")] = ...,  # type: ignore[assignment]
    out: Annotated[Path, typer.Option("--out", "-o", help="The .pt file to write.")] = ...,  # type: ignore[assignment]
    name: Annotated[str, typer.Option(help="The run id the exported checkpoint carries.")] = "pretrained",
    as_json: JsonOption = False,
) -> None:
    """Write a checkpoint's weights and what made them (recipe, config, data, step) without the
    optimiser's state: the file to share, or to ship as ``paragon/pretrained/paragon-pretrain.pt``.

    \b
    Example: paragon-data export-weights -w ws --ckpt quality-main --out paragon/pretrained/paragon-pretrain.pt
    """
    from paragon import export_weights as run_export
    from paragon import resolve_checkpoint

    ws = load_workspace(workspace)
    with user_errors():
        if out.suffix != ".pt":
            raise ValueError(f"--out {out}: expected a .pt file")
        source = resolve_checkpoint(ws, ckpt)
        state = run_export(source, out, name)
    summary = {
        "source": str(source),
        "out": str(out),
        "run_id": state["run_id"],
        "exported_from": state["exported_from"],
        "bytes": out.stat().st_size,
    }
    if as_json:
        print_json(summary)
        return
    console.print(
        f"wrote {escape(str(out))} ({summary['bytes'] / 1e6:.1f} MB): run {escape(state['exported_from']['run_id'])} "
        f"at step {state['exported_from']['step']}, named {escape(name)}"
    )
