"""Make the shipped checkpoint and its model card: generate, train, evaluate, export, describe.

    python benchmarks/pretrained.py --workspace WS [--seed 20261221] [--scenes 32000]
                                    [--quality-json Q] [--out paragon/pretrained]

1. generates ``--scenes`` scenes at 320x240 with ``--seed`` into ``WS`` (``paragon-data init``
   and ``generate``; resumes a run already there);
2. runs ``benchmarks/quality.py --designs main --curve`` on it: the ``pretrain`` recipe as
   shipped, at most 45 minutes of training on one CPU thread, evaluated on the structured val
   and test splits (or reads an earlier run's JSON, ``--quality-json``);
3. exports that run's last checkpoint without its optimiser state (``paragon-data
   export-weights``) to ``OUT/paragon-pretrain.pt``, named ``pretrained``;
4. writes ``OUT/MODEL_CARD.md`` from the checkpoint and the quality figures: the data, seed,
   recipe, training time, and val and test figures with their intervals, the paper's beside them.

``paragon-data finetune --from pretrained`` (and ``evaluate -c pretrained``) then use it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from paragon.checkpoint import torch_load  # noqa: E402
from paragon_data.workspace import atomic_write_text, open_workspace  # noqa: E402

PREFIX = "shipped"  # quality.py's run ids: shipped-main
PAPER = {"single/unambiguous": 93.5, "comp/unambiguous": 92.1, "comp*/unambiguous": 90.2}
CELLS = [f"{c}/{a}" for c in ("single", "comp", "comp*") for a in ("unambiguous", "ambiguous")]


def cli(*args: str) -> None:
    """Run ``paragon-data`` with ``args``; stop with its output when it fails."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    done = subprocess.run([sys.executable, "-m", "paragon_data", *args], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"paragon-data {' '.join(args)} failed:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")


def generate(workspace: Path, seed: int, scenes: int) -> None:
    if not (workspace / "paragon.duckdb").is_file():
        cli("init", str(workspace))
    cli("generate", "-w", str(workspace), "--scenes", str(scenes), "--seed", str(seed), "--processes", "2",
        "--width", "320", "--height", "240")  # fmt: skip


def run_quality(workspace: Path) -> dict:
    out = workspace / "reports" / "quality-shipped.json"
    command = [sys.executable, str(ROOT / "benchmarks" / "quality.py"), "--workspace", str(workspace)]
    command += ["--designs", "main", "--curve", "--prefix", PREFIX, "--out", str(out)]
    subprocess.run(command, check=True, env={**os.environ, "HF_HUB_OFFLINE": "1"}, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text(encoding="utf-8"))


def data_facts(workspace: Path) -> dict:
    """The generation run(s) and task counts of the workspace the checkpoint learnt from."""
    with open_workspace(workspace).connect(read_only=True) as con:
        runs = con.execute("SELECT seed, scenes_requested, CAST(config AS VARCHAR) FROM generation_runs").fetchall()
        tasks = dict(con.execute("SELECT split, count(*) FROM tasks GROUP BY 1").fetchall())
    config = json.loads(runs[0][2])
    return {
        "seeds": sorted({r[0] for r in runs}),
        "scenes": max(r[1] for r in runs),
        "size": f"{config.get('image_width')}x{config.get('image_height')}",
        "tasks": tasks,
    }


def cell_row(name: str, cell: dict) -> str:
    parts = [f"{cell[m]['pct']:.1f} [{cell[m]['ci95'][0]:.1f}, {cell[m]['ci95'][1]:.1f}]" for m in ("success", "top1")]
    parts.append(f"{cell['placeable']['pct']:.1f}")
    return f"| {name} | {cell['n']} | " + " | ".join(parts) + " |"


def figures_table(split: dict, with_paper: bool) -> list[str]:
    lines = ["| group | tasks | success [95% CI] | top1 [95% CI] | placeable |", "|---|---|---|---|---|"]
    lines.append(cell_row("overall", split["overall"]["all"]))
    for cell in (c for c in CELLS if c in split["cell"]):
        label = f"{cell} (paper {PAPER[cell]})" if with_paper and cell in PAPER else cell
        lines.append(cell_row(label, split["cell"][cell]))
    if "held-out" in split.get("colours", {}):
        lines.append(cell_row("held-out colours", split["colours"]["held-out"]))
    return lines


def model_card(state: dict, quality: dict, data: dict, size_bytes: int) -> str:
    run = quality["runs"][f"{PREFIX}-main"]
    recipe, train = state["recipe"], state["recipe"]["train"]
    curve = ", ".join(f"{p['success']:.1f} at {p['minutes']:.0f} min" for p in run.get("curve", []) if p["minutes"])
    lines = [
        "# Model card: `pretrained`, the shipped ParaGon checkpoint",
        "",
        "The shipped recipe (`finetune/pretrain.toml`: `ParagonConfig()`'s defaults, K = 16 particles in",
        "training and 100 at evaluation, T = 4 GNN iterations, D = 64) trained on generated tabletop",
        "tasks with templated instructions. `paragon-data finetune --from pretrained` fine-tunes it on",
        "collected instructions; `paragon-data evaluate -c pretrained` and `predict -c pretrained` use it",
        "as it is. Made by `python benchmarks/pretrained.py` (its docstring says how).",
        "",
        "## What it is",
        f"- File: `paragon/pretrained/paragon-pretrain.pt`, {size_bytes / 1e6:.1f} MB: weights, config, recipe and "
        f"data selection, no optimiser state; paragon {state.get('paragon_version')}.",
        f"- Trained as run `{state['exported_from']['run_id']}`: {state['exported_from']['step']} steps of "
        f"{train['batch_size']} examples, seed {train['seed']}, {run['train_s'] / 60:.1f} minutes on one CPU thread "
        f"({run['samples_per_s']:.0f} samples/s); the recipe `{recipe['name']}` as shipped, with "
        "`train.max_minutes = 45` and one thread.",
        f"- Encoders: {state['encoder_id']}.",
        "",
        "## Data",
        f"- `paragon-data generate --scenes {data['scenes']} --seed {', '.join(map(str, data['seeds']))}` at "
        f"{data['size']}; tasks per split: " + ", ".join(f"{k} {v}" for k, v in sorted(data["tasks"].items())) + ".",
        f"- Trained on the structured train split's {run['examples']} templated instructions (scenes with HIT "
        "tasks left out). The structured val split is for choices; the test split is read only to report.",
        "- Inputs: the before image's object crops and boxes, the camera and the instruction; object places "
        "are estimated from the boxes (docs/model.md). Simulator state is only a training target.",
        "",
        "## Figures",
        "`success` is the paper's metric (every relation holds, within 0.4 m of each reference, under the",
        "model's own weights), `top1` the heaviest particle's, `placeable` also needs the table and",
        f"clearance; {run['test']['repeats']} seeded repeats, 95% bootstrap intervals over tasks.",
        "",
        "Test (read once, to report):",
        "",
        *figures_table(run["test"], with_paper=True),
        "",
        "Validation (no comp\\* tasks or held-out colours: the generator keeps both for the test split):",
        "",
        *figures_table(run["val"], with_paper=False),
        "",
    ]
    if curve:
        limit = quality.get("curve_limit") or "all"
        lines += [f"Learning curve (`success` on {limit} val tasks, one repeat): {curve}.", ""]
    lines += ['The paper\'s ablations beside it, on the same data: docs/training.md, "Quality".', ""]
    lines += [
        "## Limits",
        "- Templated instructions only: people's words need fine-tuning (`finetune --recipe human`).",
        f"- {data['size']} renders of this generator's objects and table; other images are out of its data.",
        "- The paper's figures are for its model on its data; these are for this model on this data.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=20261221)
    parser.add_argument("--scenes", type=int, default=32000)
    parser.add_argument("--quality-json", type=Path, default=None, help="an earlier quality.py run's output")
    parser.add_argument("--run", default=f"{PREFIX}-main", help="the run to export (with --quality-json)")
    parser.add_argument("--out", type=Path, default=ROOT / "paragon" / "pretrained")
    args = parser.parse_args()
    workspace = args.workspace.resolve()
    if args.quality_json:
        quality = json.loads(args.quality_json.read_text(encoding="utf-8"))
    else:
        generate(workspace, args.seed, args.scenes)
        quality = run_quality(workspace)
    target = args.out / "paragon-pretrain.pt"
    cli("export-weights", "-w", str(workspace), "--ckpt", f"{args.run}/last", "--out", str(target))
    state = torch_load(target)
    quality["runs"] = {PREFIX + "-main": quality["runs"][args.run]}
    card = model_card(state, quality, data_facts(workspace), target.stat().st_size)
    atomic_write_text(args.out / "MODEL_CARD.md", card)
    print(json.dumps({"checkpoint": str(target), "card": str(args.out / "MODEL_CARD.md")}))


if __name__ == "__main__":
    main()
