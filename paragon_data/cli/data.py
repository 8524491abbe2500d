"""``ingest``, ``raw``, ``qc``, ``workers``, ``decisions``, ``split``, ``export``: collected data into a dataset."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from paragon_data.cli.common import (
    EXIT_USAGE,
    JsonOption,
    WorkspaceOption,
    console,
    counting_progress,
    err_console,
    load_workspace,
    print_json,
    quiet_transformers,
    user_errors,
    with_options,
)


def ingest(
    files: Annotated[list[Path], typer.Argument(help="Batch-results CSVs, QuestionFormAnswers XML or API JSON dumps.")],
    workspace: WorkspaceOption = Path("."),
    as_json: JsonOption = False,
) -> None:
    """Bring collected results into the workspace: lossless, idempotent, one transaction per file.

    \b
    Example: paragon-data ingest -w ws ws/hits/b1a2b3c4d/results.csv
    """
    from paragon_data.ingest.load import ingest_file
    from paragon_data.ingest.parse import IngestError

    ws = load_workspace(workspace)
    problems = [problem for problem in map(_not_ingestable, files) if problem]
    for problem in problems:
        err_console.print(f"[bold red]error:[/] {escape(problem)}", highlight=False)
    if problems:
        raise typer.Exit(code=EXIT_USAGE)
    summaries = []
    with user_errors(), ws.connect() as con:
        for path in files:
            try:
                s = ingest_file(con, path, root=ws.root)
            except IngestError as error:
                err_console.print(f"[bold red]error:[/] {escape(str(error))}", highlight=False, soft_wrap=True)
                err_console.print("nothing from this file was stored; earlier files stay ingested", highlight=False)
                raise typer.Exit(code=EXIT_USAGE) from error
            summaries.append(s)
            if as_json:
                continue
            console.print(
                f"{escape(s.file)}: {s.rows} rows; assignments {s.assignments_new} new, {s.assignments_updated} "
                f"updated, {s.assignments_unchanged} unchanged"
                + (f", {s.assignments_stale} stale (older status kept in history)" if s.assignments_stale else "")
                + f"; {s.answers_new} new answers ({s.answers} in all)"
                + (f"; {s.verifications_new} new verifications ({s.verifications} in all)" if s.verifications else "")
                + f"; {s.quarantined} quarantined; "
                f"kept as {escape(s.stored_path)}; {s.seconds:.2f} s",
                highlight=False,
            )
            for note in s.notes:
                console.print(f"  note: {escape(note)}", highlight=False)
            if s.unparsed_values:
                console.print(f"  note: {s.unparsed_values} time/reward/rate values did not parse (kept raw)")
            if s.quarantined:
                console.print("  see: SELECT reason, count(*) FROM ingest_quarantine GROUP BY 1", highlight=False)
    if as_json:
        print_json({"files": summaries})


def _not_ingestable(path: Path) -> str | None:
    """Why ``path`` is not a file ``ingest`` can read, or None. The name is taken as it is: no globbing."""
    if path.is_dir():
        return f"{path}: is a directory (name the files in it)"
    if not path.exists():
        return f"{path}: no such file"
    if not path.is_file():
        return f"{path}: not a regular file"
    return None


def raw(
    assignment_ids: Annotated[list[str], typer.Argument(help="AssignmentIds to show.")],
    workspace: WorkspaceOption = Path("."),
) -> None:
    """Print every source row seen for each assignment, from the stored files, as JSON lines.

    One line per version (``assignment_history``): the file, row, status and every column of the
    row as it was read, unknown ones included.

    \b
    Example: paragon-data raw -w ws 3XYZ0ASSIGNMENT
    """
    import json

    from paragon_data.ingest.sources import source_rows

    ws = load_workspace(workspace)
    with ws.connect(read_only=True) as con, user_errors():
        for assignment_id in assignment_ids:
            versions = con.execute(
                """SELECT h.version, h.file_sha256, f.file_name, h.row_number, h.status, h.applied
                   FROM assignment_history h JOIN ingest_files f USING (file_sha256)
                   WHERE h.assignment_id = ? ORDER BY h.version""",
                [assignment_id],
            ).fetchall()
            if not versions:
                err_console.print(f"[bold red]error:[/] no assignment {escape(assignment_id)} was ingested")
                raise typer.Exit(code=EXIT_USAGE)
            for version, sha, name, row_number, status, applied in versions:
                fields = source_rows(ws, con, sha, [row_number]).get(row_number, {})
                record = {"assignment_id": assignment_id, "version": version, "status": status, "applied": applied,
                          "file": name, "file_sha256": sha, "row_number": row_number, "row": fields}  # fmt: skip
                # json.dumps escapes control characters: worker text cannot drive the terminal
                typer.echo(json.dumps(record, ensure_ascii=False))


def qc(
    workspace: WorkspaceOption = Path("."),
    with_model: Annotated[
        Optional[str],
        typer.Option(
            "--with-model", help="Checkpoint (file, run folder or run id): also check each instruction with it."
        ),
    ] = None,
    device: Annotated[str, typer.Option(help="Device of the --with-model check: cpu, cuda or cuda:N.")] = "cpu",
    semantic: Annotated[
        Optional[bool],
        typer.Option(
            "--semantic/--no-semantic",
            help="Run the semantic off-topic check (sentence embeddings, cached); default: [qc] semantic.",
        ),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Run the quality rules of [qc], the worker statistics and the decisions (replacing the last run's).

    \b
    Example: paragon-data qc -w ws
    Example: paragon-data qc -w ws --semantic
    Example: paragon-data qc -w ws --with-model RUN_ID
    """
    from paragon_data.qc import MODEL_CHECK_PASS, model_execution_check, run_qc

    ws = load_workspace(workspace)
    config = ws.config.qc if semantic is None else dataclasses.replace(ws.config.qc, semantic=semantic)
    if with_model is not None or config.semantic:
        quiet_transformers()
    show = with_model is not None or config.semantic
    with user_errors(), counting_progress("{task.description}", show=show) as bar:

        def check(w, ckpt, answers):
            task = bar.add_task("checking answers with the model", total=sum(1 for a in answers if a[2].strip()))
            return model_execution_check(w, ckpt, answers, device=device, on_batch=lambda n: bar.advance(task, n))

        encoding: list = []

        def on_semantic(done: int, total: int) -> None:
            if not encoding:
                encoding.append(bar.add_task("embedding new texts", total=total))
            bar.update(encoding[0], completed=done)

        result = run_qc(
            ws,
            config,
            model_checkpoint=with_model,
            model_check=check if with_model else None,
            on_semantic=on_semantic,
        )
    if as_json:
        print_json(result)
        return
    console.print(
        f"qc run {result.run_id}: {result.n_assignments} assignments: {result.n_approve} approve, "
        f"{result.n_reject} reject, {result.n_review} review; {result.n_answers} answers; "
        f"{result.n_workers_flagged} workers flagged; {result.seconds:.2f} s",
        highlight=False,
    )
    if with_model is not None:
        console.print(
            f"  model check: {result.n_model_checked} answers checked, {result.n_model_below} below "
            f"{MODEL_CHECK_PASS:g}, {result.flags.get('model_check', 0)} of them sent to review (the others "
            f"followed by verifiers), {result.n_model_unrun} could not be run (no text)",
            highlight=False,
            soft_wrap=True,
        )
    if config.semantic:
        console.print(
            f"  semantic check: {result.n_semantic_checked} answers compared with their HIT's other pairs, "
            f"{result.flags.get('off_topic_semantic', 0)} fit another pair better",
            highlight=False,
            soft_wrap=True,
        )
    v = result.verification
    if v.get("verifications"):
        console.print(
            f"  verification: {v['verifications']} verifications in {v['verify_assignments']} verify assignments "
            f"({v['self_verifications']} by the instruction's author, not counted); {v['instructions_verified']} "
            f"instructions verified: {v['instructions_followed']} followed by most verifiers, "
            f"{v['instructions_unfollowable']} no one could follow",
            highlight=False,
            soft_wrap=True,
        )
    if result.flags:
        console.print("  failures per rule: " + ", ".join(f"{k} {v}" for k, v in sorted(result.flags.items())))


def workers(
    workspace: WorkspaceOption = Path("."),
    flagged: Annotated[bool, typer.Option("--flagged", help="Only flagged workers.")] = False,
    limit: Annotated[int, typer.Option(min=1, help="Rows to show.")] = 50,
    as_json: JsonOption = False,
) -> None:
    """Show the worker statistics of the last qc run, worst first.

    \b
    Example: paragon-data workers -w ws --flagged
    """
    ws = load_workspace(workspace)
    with user_errors(), ws.connect(read_only=True) as con:
        rows = con.execute(
            f"""SELECT worker_id, source, n_assignments, n_answers, failure_rate, median_seconds, n_gold,
                       gold_agreement, flagged, flag_reasons
                FROM qc_workers {"WHERE flagged" if flagged else ""}
                ORDER BY flagged DESC, failure_rate DESC, worker_id LIMIT {int(limit)}"""
        ).fetchall()
        total = con.execute("SELECT count(*), count(*) FILTER (WHERE flagged) FROM qc_workers").fetchone()
    if as_json:
        names = ("worker_id", "source", "n_assignments", "n_answers", "failure_rate", "median_seconds", "n_gold",
                 "gold_agreement", "flagged", "flag_reasons")  # fmt: skip
        print_json({"workers": total[0], "flagged": total[1], "rows": [dict(zip(names, row)) for row in rows]})
        return
    if not total[0]:
        console.print("no worker statistics yet: run paragon-data qc first")
        return
    table = Table(title=f"workers: {total[0]}, flagged {total[1]}")
    for name, justify in (
        ("worker", "left"),
        ("source", "left"),
        ("assignments", "right"),
        ("answers", "right"),
        ("failure rate", "right"),
        ("median s/pair", "right"),
        ("gold", "right"),
        ("gold agreement", "right"),
        ("flagged", "left"),
    ):
        table.add_column(name, justify=justify)  # type: ignore[arg-type]
    for wid, source, n_asg, n_ans, fail, median, n_gold, agreement, is_flagged, why in rows:
        table.add_row(
            escape(str(wid)),
            source,
            str(n_asg),
            str(n_ans),
            f"{100 * fail:.0f}%",
            "-" if median is None else f"{median:.1f}",
            str(n_gold),
            "-" if agreement is None else f"{100 * agreement:.0f}%",
            escape(why) if is_flagged else "",
        )
    console.print(table)


def decisions(
    workspace: WorkspaceOption = Path("."),
    out: Annotated[
        Optional[Path],
        typer.Option("--out", "-o", help="MTurk upload CSV to write. [required unless only --set is given]"),
    ] = None,
    plain: Annotated[
        Optional[Path], typer.Option("--plain", help="Plain CSV to write (default: OUT with .plain.csv).")
    ] = None,
    include_decided: Annotated[
        bool, typer.Option("--all", help="Also assignments MTurk already shows as Approved or Rejected.")
    ] = False,
    set_: Annotated[
        Optional[list[str]],
        typer.Option("--set", help="A person's decision, ASSIGNMENT_ID=approve or =reject[:reason] (repeatable)."),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Write the decisions for upload (MTurk: "x" in Approve, the worker's message in Reject), as plain CSV,
    and the assignments left for review (OUT.review.csv).

    \b
    Example: paragon-data decisions -w ws -o ws/decisions.csv
    """
    from paragon_data.qc import set_override, write_decisions
    from paragon_data.review_list import write_review_list

    ws = load_workspace(workspace)
    with user_errors():
        for item in set_ or []:
            assignment, _, rest = item.partition("=")
            decision, _, reason = rest.partition(":")
            if not assignment or not decision:
                raise ValueError(f"--set {item!r}: expected ASSIGNMENT_ID=approve or ASSIGNMENT_ID=reject:reason")
            set_override(ws, assignment.strip(), decision.strip(), reason.strip())
            if as_json and out is None:
                continue
            console.print(f"{escape(assignment)}: {decision} (applies from the next qc run)", highlight=False)
        if out is None:
            if set_:
                if as_json:
                    print_json({"set": set_})
                return
            raise ValueError("give --out FILE (the MTurk upload CSV; a plain CSV is written beside it)")
        for option, path in (("--out", out), ("--plain", plain)):
            if path is not None and path.is_dir():
                raise ValueError(f"{option} {path} is a folder: give a file name, e.g. {path / 'decisions.csv'}")
        written = write_decisions(ws, out, plain, include_decided=include_decided)
        review = write_review_list(ws, out.with_name(out.stem + ".review.csv"))
    if as_json:
        print_json({**written, "review": str(review.path), "n_review": review.assignments})
        return
    counts = ", ".join(f"{k} {v}" for k, v in sorted(written["decisions"].items())) or "none"
    console.print(
        f"{written['assignments']} assignments ({counts}): MTurk upload {escape(str(written['mturk']))}, "
        f"plain {escape(str(written['plain']))}, to review {escape(str(review.path))}",
        highlight=False,
    )
    if review.warning():
        err_console.print(f"[bold yellow]warning:[/] {escape(review.warning())}", highlight=False, soft_wrap=True)


def split(
    workspace: WorkspaceOption = Path("."),
    test_size: Annotated[Optional[int], typer.Option("--test-size", help="Approved instructions in test.")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed of the scene draw (default: [split] seed).")] = None,
    val_fraction: Annotated[
        Optional[float], typer.Option("--val-fraction", help="Share of train going to val.")
    ] = None,
    include_simulated: Annotated[
        Optional[bool],
        typer.Option("--include-simulated/--human-only", help="Count simulated answers too (dry runs)."),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Make (or extend) the human train/val/test split by scene; frozen once made.

    \b
    Example: paragon-data split -w ws --test-size 2000 --seed 0
    """
    from paragon_data.splits import make_split

    ws = load_workspace(workspace)
    with user_errors():
        config = with_options(
            ws.config.split,
            "split",
            test_size=("--test-size", test_size),
            seed=("--seed", seed),
            val_fraction=("--val-fraction", val_fraction),
            include_simulated=("--include-simulated", include_simulated),
        )
        summary = make_split(ws, config)
    if as_json:
        print_json(summary)
        return
    for warning in summary.warnings:
        err_console.print(f"[bold yellow]warning:[/] {escape(warning)}", highlight=False, soft_wrap=True)
    for note in summary.notes:
        console.print(f"note: {escape(note)}", highlight=False)
    if summary.round is not None:
        added = ", ".join(f"{k} {v}" for k, v in summary.new_scenes.items())
        console.print(f"round {summary.round}: scenes added: {added}")
    for name in ("train", "val", "test"):
        console.print(
            f"  {name}: {summary.scenes.get(name, 0)} scenes, {summary.instructions.get(name, 0)} approved instructions"
        )


def export(
    workspace: WorkspaceOption = Path("."),
    fmt: Annotated[
        str,
        typer.Option("--format", "-f", help="parquet, jsonl, or hf (a Hugging Face dataset folder with the images)."),
    ] = "parquet",
    out: Annotated[
        Optional[Path],
        typer.Option(
            "--out", "-o", help="File to write, or folder for hf (default: WS/exports/dataset.FORMAT, WS/exports/hf)."
        ),
    ] = None,
    anonymize: Annotated[
        bool, typer.Option("--anonymize", help="Replace worker ids with salted hashes (always done for hf).")
    ] = False,
    salt: Annotated[
        Optional[str], typer.Option(help="Salt of --anonymize (default: the workspace's own, made once).")
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Export tasks with their objects, camera, program, instructions, QC decisions and splits (one row per task).

    \b
    Example: paragon-data export -w ws --format hf --out ws/exports/hf
    (then, without paragon: datasets.load_dataset("parquet", data_dir="ws/exports/hf"))
    """
    from paragon_data.export import export_dataset

    ws = load_workspace(workspace)
    with user_errors():
        summary = export_dataset(ws, fmt, out, anonymize=anonymize, salt=salt)
    if as_json:
        print_json(summary)
        return
    console.print(
        f"{summary.tasks} tasks, {summary.instructions} instructions -> {escape(str(summary.path))}"
        + (" (worker ids anonymised)" if summary.anonymized else ""),
        highlight=False,
    )
