"""The whole loop on one machine, with embedded defaults: ``paragon-data demo``.

init -> generate -> make-hits -> simulate-workers -> ingest -> qc -> verify -> split -> train ->
finetune -> evaluate -> report. Every stage calls the same functions as its command, on the workspace
``OUT/ws``; the report is ``OUT/report.html`` (with ``report.json`` and ``report_metrics.csv``), and
``OUT/demo.json`` records the settings and each stage's wall time.

The defaults (``DemoConfig``) fit a 2-core machine in a few minutes: 300 small scenes (320x240),
one HIT batch over half of the structured train tasks with three simulated workers per HIT, a
verification round over the instructions QC kept (``make-hits --kind verify``: each placed by two
simulated verifiers from the words and the before image, ingested and scored, then QC again, so
the report has its human-ceiling row and the cost of verifying stands beside the batch's), the
shipped checkpoint (``pretrained``: the shipped recipe trained on 20K+ generated tasks, its model
card in ``paragon/pretrained/``) fine-tuned on the simulated crowd's approved instructions
(people and the simulated crowd: ``source = 'collected'``, since a demo has no people), and both
checkpoints evaluated on the structured test and on the human test split. With ``pretrained``
empty (``demo --pretrain``) the train stage instead pretrains a small model (``DEMO_MODEL``: 16
particles, 4 GNN iterations, smaller encoders) briefly on the templated instructions of the
other scenes (the pretraining recipe leaves HIT scenes out); the numbers of so short a run say
that the loop works, not how good the model is.

**Re-running is safe**: generation resumes its run, an existing batch and its results are reused,
ingest is idempotent, QC is re-run, the split is frozen, a finished training or fine-tuning run is
not redone (an interrupted one resumes from its checkpoint), an evaluation already stored for the
same checkpoint is reused, and the report is rewritten.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from paragon_data.workspace import Workspace, atomic_write_text, init_workspace

#: The small model ``demo --pretrain`` trains: ``[model]`` overrides of ParagonConfig on top of the shipped
#: pretrain recipe (a step of 32 examples takes about 0.2 s on one core; the recipe's own model
#: about 0.5 s). The GNN's sizes are the recipe's; the encoders and the parser are smaller.
DEMO_MODEL: dict[str, Any] = {
    "num_particles": 16,
    "gnn_iters": 4,
    "particle_dim": 64,
    "crop_cnn_channels": [16, 32],
    "mpnn_layers": 3,
    "recovery_hidden": 64,
    "ground_dim": 64,
}


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo; every field is a ``paragon-data demo`` option or fixed here."""

    scenes: int = 300
    width: int = 320
    height: int = 240
    generate_workers: int = 2
    hit_tasks: int = 0  # pairs in the HIT batch (train-split tasks); 0 = half of them, in whole HITs
    pairs_per_hit: int = 5
    assignments: int = 3
    crowd_workers: int = 24
    bad_fraction: float = 0.2
    test_size: int = 2000  # capped by split's max_test_fraction (0.3) on small data
    val_fraction: float = 0.15
    pretrained: str = "pretrained"  # the checkpoint to fine-tune; "": pretrain ``model`` here first
    pretrain_steps: int = 400
    finetune_steps: int = 200
    batch_size: int = 32
    eval_every: int = 20
    patience: int = 4
    repeats: int = 3
    seed: int = 0
    threads: int = 1  # torch CPU threads; small models run faster on one than on two busy cores (0 = torch default)
    device: str = "cpu"
    model: dict[str, Any] = field(default_factory=lambda: dict(DEMO_MODEL))
    pretrain_recipe: str = "pretrain"
    finetune_recipe: str = "human"
    finetune_source: str = "collected"
    gallery: int = 3

    def __post_init__(self) -> None:
        for name in ("scenes", "width", "height", "generate_workers", "pairs_per_hit", "assignments", "repeats"):
            if getattr(self, name) < 1:
                raise ValueError(f"demo {name}={getattr(self, name)}: expected >= 1")
        for name in ("pretrain_steps", "finetune_steps", "batch_size", "crowd_workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"demo {name}={getattr(self, name)}: expected >= 1")
        if self.crowd_workers < self.assignments:
            raise ValueError(f"demo crowd_workers={self.crowd_workers}: need at least assignments={self.assignments}")

    def model_overrides(self) -> list[str]:
        return [f"model.{k}={json.dumps(v)}" for k, v in self.model.items()]

    def pretrain_overrides(self) -> list[str]:
        train = {
            "batch_size": self.batch_size,
            "warmup_steps": min(50, self.pretrain_steps // 10),
            "log_every": max(1, min(10, self.pretrain_steps // 20)),
            "checkpoint_every": max(1, self.pretrain_steps // 4),
            "keep_checkpoints": 2,
            "seed": self.seed,
            "device": self.device,
            "num_threads": self.threads,
        }
        return self.model_overrides() + [f"train.{k}={json.dumps(v)}" for k, v in train.items()]

    def finetune_overrides(self) -> list[str]:
        train = {
            "batch_size": self.batch_size,
            "warmup_steps": min(10, self.finetune_steps // 10),
            "log_every": max(1, min(5, self.finetune_steps // 20)),
            "checkpoint_every": max(1, self.finetune_steps // 4),
            "eval_every": max(1, min(self.eval_every, self.finetune_steps)),
            "patience": self.patience,
            "keep_checkpoints": 2,
            "seed": self.seed,
            "device": self.device,
            "num_threads": self.threads,
        }
        return [f"train.{k}={json.dumps(v)}" for k, v in train.items()]


@dataclass
class Stage:
    """One stage's outcome: what it did in a line, and its wall time."""

    name: str
    message: str
    seconds: float
    skipped: bool = False


@dataclass
class DemoResult:
    out: Path
    workspace: Path
    report: Path
    stages: list[Stage]
    seconds: float
    pretrain_run: str
    finetune_run: str
    evaluations: dict[str, dict[str, Any]]


STAGES = (
    "init",
    "generate",
    "make-hits",
    "simulate-workers",
    "ingest",
    "qc",
    "verify",
    "split",
    "train",
    "finetune",
    "evaluate",
    "report",
)


def _utcnow() -> datetime:
    return datetime.now(timezone.utc).replace(tzinfo=None)


def run_demo(
    out: Path,
    config: DemoConfig | None = None,
    on_stage: Callable[[int, str], None] | None = None,
    on_done: Callable[[int, Stage], None] | None = None,
    progress: bool = False,
    console: Any = None,
) -> DemoResult:
    """Run (or resume) the demo in ``out``; ``on_stage(i, name)`` / ``on_done(i, stage)`` report progress."""
    import torch

    config = config or DemoConfig()
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    stages: list[Stage] = []
    state: dict[str, Any] = {}
    threads = torch.get_num_threads()
    if config.threads:
        torch.set_num_threads(config.threads)

    steps: list[Callable[[], tuple[str, bool]]] = [
        lambda: _init(out, state),
        lambda: _generate(state["ws"], config),
        lambda: _make_hits(state["ws"], config, state),
        lambda: _simulate(state["ws"], config, state),
        lambda: _ingest(state["ws"], state),
        lambda: _qc(state["ws"]),
        lambda: _verify(state["ws"], config, state),
        lambda: _split(state["ws"], config),
        lambda: _train(state["ws"], config, state, progress, console),
        lambda: _finetune(state["ws"], config, state, progress, console),
        lambda: _evaluate(state["ws"], config, state),
        lambda: _report(state["ws"], config, state, out),
    ]
    try:
        for i, (name, step) in enumerate(zip(STAGES, steps), start=1):
            if on_stage:
                on_stage(i, name)
            t0 = time.perf_counter()
            message, skipped = step()
            stage = Stage(name, message, time.perf_counter() - t0, skipped)
            stages.append(stage)
            if on_done:
                on_done(i, stage)
            _record(out, config, stages, time.perf_counter() - started, state)
    finally:
        torch.set_num_threads(threads)
    return DemoResult(
        out=out,
        workspace=state["ws"].root,
        report=state["report"],
        stages=stages,
        seconds=time.perf_counter() - started,
        pretrain_run=state["pretrain_run"],
        finetune_run=state["finetune_run"],
        evaluations=state["evaluations"],
    )


def _record(out: Path, config: DemoConfig, stages: list[Stage], seconds: float, state: dict[str, Any]) -> None:
    data = {
        "updated_at": _utcnow().isoformat(timespec="seconds"),
        "config": asdict(config),
        "seconds": round(seconds, 2),
        "stages": [asdict(s) | {"seconds": round(s.seconds, 2)} for s in stages],
        "pretrain_run": state.get("pretrain_run"),
        "finetune_run": state.get("finetune_run"),
        "evaluations": state.get("evaluations"),
    }
    atomic_write_text(out / "demo.json", json.dumps(data, indent=1, default=str) + "\n")


# --------------------------------------------------------------------------------------------
# Stages: each returns (one line of what it did, whether it found the work already done)


def _init(out: Path, state: dict[str, Any]) -> tuple[str, bool]:
    existed = (out / "ws" / "paragon.duckdb").is_file()
    state["ws"] = init_workspace(out / "ws")
    return f"workspace {state['ws'].root}", existed


def _generate(ws: Workspace, config: DemoConfig) -> tuple[str, bool]:
    from paragon_data.config import with_overrides
    from paragon_data.native import native_output_to

    with native_output_to(None):  # PyBullet prints its build time from C on import
        from paragon_data.generate import run_generation

    gen = with_overrides(ws.config.generate, image_width=config.width, image_height=config.height, seed=config.seed)
    summary = run_generation(ws, gen, scenes=config.scenes, workers=config.generate_workers)
    with ws.connect(read_only=True) as con:
        tasks = dict(con.execute("SELECT split, count(*) FROM tasks GROUP BY 1").fetchall())
    message = (
        f"{summary.generated} new scenes, {summary.already_done} already there, {summary.skipped} skipped; "
        f"tasks: train {tasks.get('train', 0)}, test {tasks.get('test', 0)} ({config.width}x{config.height})"
    )
    return message, summary.generated == 0 and summary.skipped == 0


def _batch(ws: Workspace, kind: str = "write") -> tuple[str, Path] | None:
    with ws.connect(read_only=True) as con:
        row = con.execute(
            "SELECT batch_id, folder FROM hit_batches WHERE kind = ? ORDER BY created_at LIMIT 1", [kind]
        ).fetchone()
    if row is None:
        return None
    folder = Path(row[1])
    return row[0], folder if folder.is_absolute() else ws.root / folder


def _make_hits(ws: Workspace, config: DemoConfig, state: dict[str, Any]) -> tuple[str, bool]:
    from paragon_data.config import with_overrides
    from paragon_data.hits import build_batch, uncollected_tasks

    found = _batch(ws)
    if found is not None:
        state["batch"] = found
        return f"batch {found[0]} already made", True
    with ws.connect(read_only=True) as con:
        available = len(uncollected_tasks(con, "train"))
    wanted = min(config.hit_tasks or available // 2, available)
    n = wanted - wanted % config.pairs_per_hit
    if n < config.pairs_per_hit:
        raise ValueError(f"only {available} tasks to put in HITs: generate more scenes (--scenes)")
    hits = with_overrides(
        ws.config.hits, pairs_per_hit=config.pairs_per_hit, assignments=config.assignments, seed=config.seed
    )
    summary = build_batch(ws, hits, n, split="train")
    state["batch"] = (summary.batch_id, summary.folder)
    return (
        f"batch {summary.batch_id}: {summary.n_hits} HITs x {config.pairs_per_hit} pairs, {summary.n_gold} gold",
        False,
    )


def _simulate(ws: Workspace, config: DemoConfig, state: dict[str, Any]) -> tuple[str, bool]:
    from paragon_data.config import with_overrides
    from paragon_data.crowd import RESULTS_NAME, simulate_batch

    batch_id, folder = state["batch"]
    if (folder / RESULTS_NAME).is_file() and (folder / "simulated_workers.json").is_file():
        return f"results of {batch_id} already simulated", True
    crowd = with_overrides(
        ws.config.crowd, workers=config.crowd_workers, bad_fraction=config.bad_fraction, seed=config.seed + 1
    )
    summary = simulate_batch(folder, ws, crowd)
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(summary.kinds.items()))
    return f"{summary.assignments} simulated assignments by {summary.workers_used} workers ({kinds})", False


def _ingest(ws: Workspace, state: dict[str, Any]) -> tuple[str, bool]:
    from paragon_data.crowd import RESULTS_NAME
    from paragon_data.ingest.load import ingest_file

    _, folder = state["batch"]
    with ws.connect() as con:
        s = ingest_file(con, folder / RESULTS_NAME, root=ws.root)
    return (
        f"{s.rows} rows: {s.assignments_new} new assignments, {s.answers_new} new answers, {s.quarantined} quarantined",
        s.assignments_new == 0,
    )


def _qc(ws: Workspace) -> tuple[str, bool]:
    from paragon_data.qc import run_qc

    r = run_qc(ws, ws.config.qc)
    return (
        f"{r.n_assignments} assignments: {r.n_approve} approve, {r.n_reject} reject, {r.n_review} review; "
        f"{r.n_workers_flagged} workers flagged",
        False,
    )


def _verify(ws: Workspace, config: DemoConfig, state: dict[str, Any]) -> tuple[str, bool]:
    """The verification round: a verify batch of the write batch's kept instructions, simulated
    verifiers (the write crowd's pool: authors never verify their own), ingest, QC again."""
    from paragon_data.config import with_overrides
    from paragon_data.crowd import RESULTS_NAME
    from paragon_data.crowd_verify import simulate_verify_batch
    from paragon_data.hits import load_manifest
    from paragon_data.ingest.load import ingest_file
    from paragon_data.qc import run_qc
    from paragon_data.verify_hits import build_verify_batch

    found = _batch(ws, "verify")
    skipped = found is not None
    if found is None:
        hits = with_overrides(ws.config.hits, seed=config.seed)
        summary = build_verify_batch(ws, hits, ws.config.verify, from_batches=[state["batch"][0]])
        found = (summary.batch_id, summary.folder)
    batch_id, folder = found
    if not (folder / RESULTS_NAME).is_file():
        crowd = with_overrides(
            ws.config.crowd, workers=config.crowd_workers, bad_fraction=config.bad_fraction, seed=config.seed + 1
        )
        simulate_verify_batch(folder, ws, crowd)
        skipped = False
    with ws.connect() as con:
        ingested = ingest_file(con, folder / RESULTS_NAME, root=ws.root)
        followed, counted = con.execute(
            "SELECT count(*) FILTER (WHERE success), count(*) FROM verifications "
            "WHERE batch_id = ? AND NOT gold AND NOT self_verification",
            [batch_id],
        ).fetchone()
    run_qc(ws, ws.config.qc)
    cost = load_manifest(folder)["cost"]
    return (
        f"batch {batch_id}: {ingested.rows} verify assignments, {followed} of {counted} placements "
        f"followed the instruction; ${cost['total']:.2f} on MTurk at ${cost['hourly_pay_usd']:.2f}/h",
        skipped and ingested.assignments_new == 0,
    )


def _split(ws: Workspace, config: DemoConfig) -> tuple[str, bool]:
    from paragon_data.config import with_overrides
    from paragon_data.splits import make_split

    split = with_overrides(
        ws.config.split,
        test_size=config.test_size,
        val_fraction=config.val_fraction,
        seed=config.seed,
        include_simulated=True,
    )
    summary = make_split(ws, split)
    sizes = ", ".join(f"{k} {summary.instructions.get(k, 0)}" for k in ("train", "val", "test"))
    return f"approved instructions per split: {sizes}", summary.round is None


def _encoders(state: dict[str, Any], model_config: Any) -> Any:
    from paragon import Encoders

    if "encoders" not in state:
        state["encoders"] = Encoders(model_config)
    return state["encoders"]


def _train(ws: Workspace, config: DemoConfig, state: dict[str, Any], progress: bool, console: Any) -> tuple[str, bool]:
    from paragon import checkpoint_state_of, finished_run, load_recipe, resolve_checkpoint, train

    if config.pretrained:
        state["pretrain_ckpt"] = resolve_checkpoint(ws, config.pretrained)
        parent = checkpoint_state_of(state["pretrain_ckpt"])  # what it is, without building its model
        state["pretrain_run"] = parent["run_id"]
        made_by = parent.get("exported_from", {"run_id": parent["run_id"], "step": parent["step"]})
        made = f"run {made_by['run_id']}, step {made_by['step']}"
        return f"starts from the checkpoint {config.pretrained} ({made})", False
    recipe = load_recipe(config.pretrain_recipe, config.pretrain_overrides()).with_overrides(
        max_steps=config.pretrain_steps
    )
    run_id = f"{recipe.name}-{recipe.identity(None, recipe.data.selection())}"
    state["pretrain_run"] = run_id
    done = finished_run(ws, run_id, recipe.train.max_steps)
    if done is not None:
        state["pretrain_ckpt"] = resolve_checkpoint(ws, run_id)
        return f"run {run_id} already {done[0]} at step {done[1]}", True
    result = train(
        ws,
        recipe,
        resume=True,
        progress=progress,
        console=console,
        encoders=_encoders(state, recipe.model_config()),
    )
    state["pretrain_ckpt"] = result.checkpoint
    return (
        f"run {result.run_id}: steps {result.start_step} -> {result.step} on {result.n_examples} examples, "
        f"loss {result.final_loss:.3f}, {result.samples_per_s:.0f} samples/s",
        False,
    )


def _finetune(
    ws: Workspace, config: DemoConfig, state: dict[str, Any], progress: bool, console: Any
) -> tuple[str, bool]:
    from paragon import finetune, load_recipe

    recipe = load_recipe(config.finetune_recipe, config.finetune_overrides())
    result = finetune(
        ws,
        state["pretrain_ckpt"],
        recipe,
        source=config.finetune_source,
        max_steps=config.finetune_steps,
        resume=True,
        progress=progress,
        console=console,
        encoders=state.get("encoders"),
    )
    state["finetune_run"] = result.run_id
    state["finetune_ckpt"] = result.checkpoint
    if result.training is None:
        return f"run {result.run_id} already done", True
    t = result.training
    return (
        f"run {result.run_id} from {result.parent}: steps {t.start_step} -> {t.step} on {result.n_train} examples "
        f"(val {result.n_val}), best val loss {t.best_val if t.best_val is not None else float('nan'):.3f}"
        + (", stopped early" if t.stopped_early else ""),
        False,
    )


def _evaluate(ws: Workspace, config: DemoConfig, state: dict[str, Any]) -> tuple[str, bool]:
    from paragon import DataSelection, evaluate, workspace_path

    selections = [DataSelection(split="test", source=config.finetune_source), DataSelection(split="test")]
    state["evaluations"] = {}
    parts, reused = [], 0
    for which in ("pretrain", "finetune"):
        ckpt = Path(state[f"{which}_ckpt"])
        rel = workspace_path(ws, ckpt)
        for selection in selections:
            key = f"{which} on {selection.source}/{selection.split}"
            existing = _stored_evaluation(ws, rel, selection, config.repeats, ckpt)
            if existing is None:
                result = evaluate(ws, ckpt, selection, repeats=config.repeats, seed=config.seed, device=config.device)
                overall = result.metric("overall", "all")
                existing = (result.eval_id, overall.success, overall.success_std, result.n_examples)
            else:
                reused += 1
            eval_id, success, std, n = existing
            state["evaluations"][key] = {"eval_id": eval_id, "success": success, "success_std": std, "n": n}
            parts.append(f"{key}: {100 * success:.1f} ± {100 * std:.1f} (n={n})")
    return "; ".join(parts), reused == len(parts)


def _stored_evaluation(ws: Workspace, rel: str, selection: Any, repeats: int, ckpt: Path) -> tuple | None:
    """An evaluation of this very checkpoint file (not rewritten since) on the selection, if stored."""
    written = datetime.fromtimestamp(ckpt.stat().st_mtime, timezone.utc).replace(tzinfo=None)
    with ws.connect(read_only=True) as con:
        row = con.execute(
            "SELECT eval_id, success, success_std, n_examples FROM evaluation_runs WHERE checkpoint = ? "
            "AND CAST(data_selection AS VARCHAR) = ? AND repeats = ? AND created_at >= ? ORDER BY created_at DESC",
            [rel, json.dumps(selection.to_dict(), sort_keys=True), repeats, written],
        ).fetchone()
    return tuple(row) if row else None


def _report(ws: Workspace, config: DemoConfig, state: dict[str, Any], out: Path) -> tuple[str, bool]:
    from paragon_data.report import write_report

    runs = [v["eval_id"] for v in state["evaluations"].values()]
    paths = write_report(ws, runs, out / "report.html", gallery_size=config.gallery)
    state["report"] = paths.html
    return f"{paths.html} (+ {paths.json.name}, {paths.csv.name})", False
