"""Training the ParaGon model from a recipe: the loop, with resumption, validation and a log.

The parts of a run each have their module: the recipe (``paragon.recipe``: what to train, on
what data, how), checkpoints (``paragon.checkpoint``: save, resolve, load), the run's rows in
the workspace database (``paragon.runs``), several processes (``paragon.distributed``) and the
progress bar (``paragon.progress``). This module holds the loop (:func:`train`) and what it
draws on: the batch order, frozen parts and the validation loss (the weight average of
``train.ema`` is ``paragon.averaging``).

**Determinism and resumption.** Batch ``s`` is drawn from the permutation of epoch ``e`` seeded
by (seed, e), and the random draws of step ``s`` (particles, resampling, slot noise) come from a
``torch.Generator`` seeded by (seed, s, rank) (``paragon.seeding``); the initial weights from
one seeded by the run seed (``paragon.initialisation``). Nothing reads torch's global random
state, so a resumed run takes the same
batches and draws as an uninterrupted one, and re-running with ``resume=True`` continues from
the run's latest checkpoint.

**Several machines or GPUs**: started with ``torchrun``, each process trains on its share of
every batch inside ``DistributedDataParallel``; rank 0 alone writes checkpoints and the log.
"""

from __future__ import annotations

import dataclasses
import math
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from paragon.averaging import WeightAverage
from paragon.batches import collate
from paragon.cache import Encoders, attach_features
from paragon.checkpoint import (
    CHECKPOINT_FORMAT,
    load_parent,
    resolve_checkpoint,
    torch_load,
    workspace_path,
    write_checkpoint,
)
from paragon.configuration_paragon import ParagonConfig
from paragon.data import DataSelection, Example, load_selection
from paragon.distributed import Distributed, device_for
from paragon.initialisation import initial_model
from paragon.losses import paragon_loss
from paragon.modeling_paragon import ParagonModel
from paragon.progress import progress_bar
from paragon.recipe import Recipe, TrainConfig
from paragon.runs import RunRecord, now
from paragon.seeding import generator_for, seed_for
from paragon_data.model_interface import Workspace, __version__


@dataclass
class TrainResult:
    """What a training call did."""

    run_id: str
    run_dir: Path
    checkpoint: Path
    start_step: int
    step: int
    final_loss: float
    best_val: float | None
    stopped_early: bool
    out_of_time: bool
    samples_per_s: float
    seconds: float
    n_examples: int


def freeze_parts(model: torch.nn.Module, freeze: Sequence[str], unfreeze: Sequence[str] = ()) -> None:
    """Stop gradients to the ``freeze`` parts, except the ``unfreeze`` sub-modules inside them."""
    for part in freeze:
        if getattr(model, part) is not None:
            getattr(model, part).requires_grad_(False)
    for name in unfreeze:
        try:
            model.get_submodule(name).requires_grad_(True)
        except AttributeError:
            raise ValueError(f"train.unfreeze: the model has no sub-module {name!r}") from None


def batch_indices(n: int, batch_size: int, step: int, seed: int) -> np.ndarray:
    """The example indices of step ``step``: consecutive slices of per-epoch permutations."""
    start = step * batch_size
    out = []
    while len(out) < batch_size:
        epoch, offset = divmod(start + len(out), n)
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        out.extend(perm[offset : offset + batch_size - len(out)].tolist())
    return np.array(out, dtype=np.int64)


def step_examples(
    examples: list[Example], rehearsal: list[Example], share: float, cfg: TrainConfig, step: int
) -> list[Example]:
    """The batch of step ``step``: ``batch_size`` examples, ``int(share * batch_size)`` of them
    from the rehearsal examples (their own permutations, so either stream resumes exactly)."""
    n_rehearsed = int(share * cfg.batch_size) if rehearsal else 0
    chosen = [examples[i] for i in batch_indices(len(examples), cfg.batch_size - n_rehearsed, step, cfg.seed)]
    if n_rehearsed:
        extra = batch_indices(len(rehearsal), n_rehearsed, step, seed_for(cfg.seed, 0x5EED))
        chosen += [rehearsal[i] for i in extra]
    return chosen


def split_validation(examples: list[Example], fraction: float, seed: int) -> tuple[list[Example], list[Example]]:
    """Hold out ``fraction`` of the scenes (never split one scene across both sides)."""
    scenes = sorted({ex.task.scene_id for ex in examples})
    rng = np.random.default_rng([seed, 7])
    held = set(rng.choice(scenes, size=max(1, round(fraction * len(scenes))), replace=False).tolist())
    return [ex for ex in examples if ex.task.scene_id not in held], [ex for ex in examples if ex.task.scene_id in held]


def shard_name(selection: DataSelection) -> str:
    return f"{selection.source}-{selection.split or 'all'}"


def prepare_examples(workspace: Workspace, selection: DataSelection, encoders: Encoders) -> list[Example]:
    """Load a selection and attach its (cached) features."""
    examples = load_selection(workspace, selection)
    attach_features(examples, workspace, encoders, shard_name(selection))
    return examples


@dataclass
class RunPlan:
    """What a run is before it starts: its id and folder, its parent, config and data."""

    run_id: str
    run_dir: Path
    existing: list[Path]
    parent: str | None
    parent_state: dict[str, Any] | None
    config: ParagonConfig
    selection: DataSelection


def plan_run(
    workspace: Workspace, recipe: Recipe, parent: str | Path | None, run_name: str | None, resume: bool
) -> RunPlan:
    """The run of ``recipe`` (from ``parent``): its id, folder and model config; a run that
    already has checkpoints is refused unless ``resume``."""
    parent_path = resolve_checkpoint(workspace, parent) if parent is not None else None
    parent_state = torch_load(parent_path) if parent_path is not None else None
    config = recipe.model_config(ParagonConfig.from_dict(parent_state["model_config"]) if parent_state else None)
    parent_rel = workspace_path(workspace, parent_path) if parent_path else None
    selection = recipe.data.selection()
    run_id = run_name or f"{recipe.name}-{recipe.identity(parent_rel, selection)}"
    if not run_id or not all(c.isalnum() or c in "-_." for c in run_id) or run_id.startswith("."):
        raise ValueError(f"run name {run_id!r}: use letters, digits, '-', '_' or '.' (it names a folder)")
    run_dir = workspace.root / "checkpoints" / run_id
    existing = sorted(run_dir.glob("step-*.pt"))
    if existing and not resume:
        raise ValueError(
            f"run {run_id} already has a checkpoint ({existing[-1].name}): pass --resume to continue it, "
            "or change the recipe, seed or run name for a new run"
        )
    return RunPlan(run_id, run_dir, existing, parent_rel, parent_state, config, selection)


@dataclass
class TrainingData:
    """The examples of a run: training, validation and rehearsal (docs/training.md)."""

    examples: list[Example]
    val: list[Example] = field(default_factory=list)
    rehearsal: list[Example] = field(default_factory=list)


def load_training_data(
    workspace: Workspace, recipe: Recipe, selection: DataSelection, encoders: Encoders, dist: Distributed
) -> TrainingData:
    """Load and featurise the run's examples. Rank 0 fills the cache first; the others then
    read it; nobody reads while rank 0 writes."""
    data = TrainingData([])
    for turn in (True, False):
        if dist.main == turn:
            data.examples = prepare_examples(workspace, selection, encoders)
            if recipe.data.val_selection() is not None and recipe.train.eval_every:  # unused without eval_every
                data.val = prepare_examples(workspace, recipe.data.val_selection(), encoders)
            if recipe.data.rehearsal_selection() is not None:
                data.rehearsal = prepare_examples(workspace, recipe.data.rehearsal_selection(), encoders)
        dist.barrier()
    if recipe.data.rehearsal and not data.rehearsal:
        raise ValueError(f"data.rehearsal={recipe.data.rehearsal}: no structured training examples to rehearse")
    if recipe.data.val_fraction:
        data.examples, data.val = split_validation(data.examples, recipe.data.val_fraction, recipe.train.seed)
    if not data.examples:
        raise ValueError(f"no training examples for {selection.to_dict()} in {workspace.root}")
    return data


@dataclass
class Trainer:
    """The model, its optimiser and what a checkpoint carries of the run's progress."""

    model: ParagonModel
    optimizer: torch.optim.Optimizer
    average: WeightAverage | None
    step: int = 0
    best_val: float = math.inf
    bad_evals: int = 0

    def validate(
        self, examples: Sequence[Example], config: ParagonConfig, cfg: TrainConfig, device: torch.device
    ) -> float:
        """The validation loss of the weights checkpoints hold (the average, with ``train.ema``)."""
        with self.average.swapped() if self.average else nullcontext():
            return validation_loss(self.model, examples, config, cfg.batch_size, device, cfg.seed)

    def judge(self, val_loss: float) -> bool:
        """Whether ``val_loss`` is the best yet; counts the validations since the best one."""
        best = val_loss < self.best_val
        self.best_val = val_loss if best else self.best_val
        self.bad_evals = 0 if best else self.bad_evals + 1
        return best


def build_trainer(plan: RunPlan, cfg: TrainConfig, device: torch.device) -> Trainer:
    """A fresh model (weights from the run seed, or the parent's), or the run's latest checkpoint."""
    model = initial_model(plan.config, torch.Generator().manual_seed(seed_for(cfg.seed, 0xC0FFEE)))
    if plan.parent_state is not None:
        load_parent(model, plan.parent_state["model_state"], plan.parent)
    model.to(device)
    freeze_parts(model, cfg.freeze, cfg.unfreeze)
    trained = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trained, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    trainer = Trainer(model, optimizer, WeightAverage(model, cfg.ema) if cfg.ema else None)
    if plan.existing:
        state = torch_load(plan.existing[-1], device)
        model.load_state_dict(state.get("train_state", state["model_state"]))
        if trainer.average is not None:
            trainer.average.load(state["model_state"])
        optimizer.load_state_dict(state["optimizer_state"])
        trainer.step = int(state["step"])
        trainer.best_val = float(state.get("best_val", math.inf))
        trainer.bad_evals = int(state.get("bad_evals", 0))
    return trainer


def train_step(net: torch.nn.Module, trainer: Trainer, config: ParagonConfig, cfg: TrainConfig,
               batch: dict[str, torch.Tensor], generator: torch.Generator) -> dict[str, torch.Tensor]:  # fmt: skip
    """One optimiser step on ``batch`` at the schedule's learning rate; the loss's parts."""
    net.train()
    for group in trainer.optimizer.param_groups:
        group["lr"] = cfg.lr_at(trainer.step)
    output = net(batch, alpha=config.alpha(True), generator=generator)
    loss, parts = paragon_loss(output, batch, config)
    trainer.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.grad_clip:
        torch.nn.utils.clip_grad_norm_(trainer.model.parameters(), cfg.grad_clip)
    trainer.optimizer.step()
    if trainer.average is not None:
        trainer.average.update(trainer.step)
    trainer.step += 1
    return parts


class LossWindow:
    """The mean loss parts and the samples per second since the last log row."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.steps = self.samples = 0
        self.start = time.perf_counter()

    def add(self, parts: Mapping[str, torch.Tensor], samples: int, dist: Distributed) -> None:
        for name, value in parts.items():
            self.sums[name] = self.sums.get(name, 0.0) + float(dist.mean(value))
        self.steps += 1
        self.samples += samples

    def close(self) -> tuple[dict[str, float], float]:
        """(mean parts, samples per second) of the window, which then starts again."""
        end = time.perf_counter()
        means = {k: v / self.steps for k, v in self.sums.items()}
        sps = self.samples / max(end - self.start, 1e-9)
        self.sums, self.steps, self.samples, self.start = {}, 0, 0, end
        return means, sps


def train(
    workspace: Workspace,
    recipe: Recipe,
    *,
    resume: bool = False,
    parent: str | Path | None = None,
    kind: str | None = None,
    run_name: str | None = None,
    progress: bool = True,
    console: Any = None,
    encoders: Encoders | None = None,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
) -> TrainResult:
    """Train (or resume) one run of ``recipe`` on ``workspace``; see the module doc.

    Args:
        resume: continue the run from its latest checkpoint (a run with none starts fresh);
            without it, a run that already has checkpoints is refused.
        parent: a checkpoint to start from (fine-tuning): its model config is the base that the
            recipe's ``[model]`` overrides; its weights initialise the model.
        kind: recorded in ``training_runs`` (default ``finetune`` with a parent, else ``train``).
        run_name: the run id to use instead of ``<recipe name>-<hash>``.
        encoders: prebuilt encoders (else built from the model config when a cache misses).
        on_log: called with (step, mean loss parts) at every log row.
    """
    threads = torch.get_num_threads()
    if recipe.train.num_threads:
        torch.set_num_threads(recipe.train.num_threads)
    try:
        return _train(workspace, recipe, resume, parent, kind, run_name, progress, console, encoders, on_log)
    finally:
        torch.set_num_threads(threads)


def _train(
    workspace: Workspace,
    recipe: Recipe,
    resume: bool,
    parent: str | Path | None,
    kind: str | None,
    run_name: str | None,
    progress: bool,
    console: Any,
    encoders: Encoders | None,
    on_log: Callable[[int, dict[str, float]], None] | None,
) -> TrainResult:
    cfg = recipe.train
    dist = Distributed(cfg.device)
    device = device_for(cfg.device, dist)
    plan = plan_run(workspace, recipe, parent, run_name, resume)
    config = plan.config
    encoders = encoders or Encoders(config, device=str(device) if device.type == "cuda" else "cpu")
    data = load_training_data(workspace, recipe, plan.selection, encoders, dist)
    trainer = build_trainer(plan, cfg, device)
    start_step, model = trainer.step, trainer.model
    net = dist.wrap(model, device)
    record, meta = RunRecord(workspace, plan.run_id), checkpoint_meta(plan, recipe, encoders.encoder_id())
    if dist.main:
        plan.run_dir.mkdir(parents=True, exist_ok=True)
        record.start(
            recipe, config, meta["encoder_id"], plan.selection, plan.parent, kind, len(data.examples), start_step
        )

    def save(train_loss: float, val_loss: float | None, best: bool) -> Path:
        path = plan.run_dir / f"step-{trainer.step:08d}.pt"
        write_checkpoint(checkpoint_state(meta, trainer, train_loss, val_loss), path, best)
        record.checkpoint(trainer.step, path, train_loss, val_loss, best, cfg.keep_checkpoints)
        return path

    bar, window = progress_bar(progress and dist.main, console, cfg.max_steps, start_step, plan.run_id), LossWindow()
    run_start, last_loss = time.perf_counter(), math.nan
    last_path = plan.existing[-1] if plan.existing else None
    stopped_early = out_of_time = False
    try:
        while trainer.step < cfg.max_steps:
            chosen = step_examples(data.examples, data.rehearsal, recipe.data.rehearsal, cfg, trainer.step)
            chosen = chosen[dist.rank :: dist.world]
            generator = generator_for(device, cfg.seed, trainer.step, dist.rank)
            parts = train_step(net, trainer, config, cfg, collate(chosen, device), generator)
            step, lr = trainer.step, cfg.lr_at(trainer.step - 1)
            window.add(parts, len(chosen) * dist.world, dist)
            if not math.isfinite(float(parts["loss"])):
                raise FloatingPointError(f"run {plan.run_id}: the loss became {float(parts['loss'])} at step {step}")
            if step % cfg.log_every == 0 or step == cfg.max_steps:
                means, sps = window.close()
                last_loss = means["loss"]
                if dist.main:
                    record.log(step, "train", last_loss, means, lr, sps, time.perf_counter() - run_start)
                if on_log:
                    on_log(step, means)
                bar.update(step, last_loss, sps)
            val_loss, best = None, False
            if data.val and cfg.eval_every and (step % cfg.eval_every == 0 or step == cfg.max_steps):
                val_loss = trainer.validate(data.val, config, cfg, device)
                if dist.main:
                    record.log(step, "val", val_loss, {"loss": val_loss}, lr, None, time.perf_counter() - run_start)
                best = trainer.judge(val_loss)
                stopped_early = bool(cfg.patience) and trainer.bad_evals >= cfg.patience
            out_of_time = bool(cfg.max_minutes) and time.perf_counter() - run_start >= 60 * cfg.max_minutes
            if dist.active:  # every rank stops at the same step
                out_of_time = bool(dist.mean(torch.tensor(float(out_of_time), device=device)) > 0)
            if dist.main and (step % cfg.checkpoint_every == 0 or step == cfg.max_steps or best or stopped_early):
                last_path = save(last_loss, val_loss, best)
            if stopped_early or out_of_time:
                break
    finally:
        bar.close()
    seconds = time.perf_counter() - run_start
    step = trainer.step
    if dist.main:
        if last_path is None or not last_path.name.endswith(f"{step:08d}.pt"):
            last_path = save(last_loss, None, False)
        record.finish("stopped_early" if stopped_early else "time_limit" if out_of_time else "finished", step)
    dist.barrier()
    best_path = plan.run_dir / "best.pt"
    return TrainResult(
        run_id=plan.run_id,
        run_dir=plan.run_dir,
        checkpoint=best_path if best_path.is_file() else last_path,
        start_step=start_step,
        step=step,
        final_loss=last_loss,
        best_val=None if math.isinf(trainer.best_val) else trainer.best_val,
        stopped_early=stopped_early,
        out_of_time=out_of_time,
        samples_per_s=(step - start_step) * cfg.batch_size / max(seconds, 1e-9),
        seconds=seconds,
        n_examples=len(data.examples),
    )


def checkpoint_meta(plan: RunPlan, recipe: Recipe, encoder_id: str) -> dict[str, Any]:
    """What every checkpoint of the run carries about what made it."""
    return {
        "run_id": plan.run_id,
        "recipe": recipe.to_dict(),
        "model_config": plan.config.to_dict(),
        "encoder_id": encoder_id,
        "data_selection": {**plan.selection.to_dict(), "val": dataclasses.asdict(recipe.data)},
        "parent_checkpoint": plan.parent,
        "paragon_version": __version__,
    }


def checkpoint_state(
    meta: dict[str, Any], trainer: Trainer, train_loss: float, val_loss: float | None
) -> dict[str, Any]:
    """A checkpoint of the run now: the (averaged) weights, the optimiser, the losses."""
    average, model = trainer.average, trainer.model
    return {
        "format": CHECKPOINT_FORMAT,
        **meta,
        "step": trainer.step,
        "model_state": average.state_dict(model) if average else model.state_dict(),
        **({"train_state": model.state_dict()} if average else {}),
        "optimizer_state": trainer.optimizer.state_dict(),
        "train_loss": train_loss,
        "val_loss": val_loss,
        "best_val": trainer.best_val,
        "bad_evals": trainer.bad_evals,
        "created_at": now().isoformat(),
    }


@torch.no_grad()
def validation_loss(
    model: torch.nn.Module,
    examples: Sequence[Example],
    config: ParagonConfig,
    batch_size: int,
    device: torch.device,
    seed: int,
) -> float:
    """Mean loss over ``examples`` in eval mode (alpha_eval), with fixed draws: comparable across steps."""
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    for start in range(0, len(examples), batch_size):
        chunk = examples[start : start + batch_size]
        batch = collate(chunk, device)
        output = model(batch, alpha=config.alpha(False), generator=generator_for(device, seed, 0x5EED, start))
        _, parts = paragon_loss(output, batch, config)
        total += float(parts["loss"]) * len(chunk)
        count += len(chunk)
    model.train(was_training)
    return total / max(count, 1)
