"""Placements for one task and one instruction, and a picture of them on the before image.

```python
from paragon.predict import predict
result = predict(workspace, "pretrain-1a2b3c4d", task_id, "put the mug left of the plate")
result.placements[:3]   # heaviest particles first: table metres, pixels, weight, success
result.image            # PNG: particles on the before image, weight as dot size
```

Particles are drawn where their table point projects with the scene's stored camera: green where
every relation of the task's program holds (``programs.holds``, what ``success`` counts), orange
where not; the true placement of the task is a
white ring. The image is enlarged to at least ``MIN_WIDTH`` pixels so that dots stay readable.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from paragon.cache import Encoders, attach_features
from paragon.checkpoint import load_checkpoint, resolve_checkpoint
from paragon.data import examples_for, read_image, text_hash
from paragon.evaluation import predict_examples
from paragon.seeding import seed_for
from paragon_data.model_interface import TABLE_TOP_Z, Camera, Program, Workspace, atomic_write_bytes, holds, success

MIN_WIDTH = 640
GREEN, ORANGE, WHITE = (40, 200, 60), (255, 150, 30), (255, 255, 255)


@dataclass(frozen=True)
class Placement:
    """One particle: table metres (x, y), pixel (u, v) in the before image, weight, and whether
    every relation holds there (``satisfies``, what ``success`` counts)."""

    x: float
    y: float
    u: float
    v: float
    weight: float
    satisfies: bool


@dataclass
class PredictResult:
    """Every particle (heaviest first), the success, the PNG, and what the parser attended to.

    ``tokens`` are the instruction's spaCy tokens the model read (none for an empty text, which
    is placed from the scene alone), ``dropped`` how many more a text longer than the model's
    ``max_tokens`` lost; ``attention`` holds the soft parser's
    ``subject`` (L,), ``objects`` (N, L), ``relations`` (N, L) weights over them and the grounding
    beliefs ``subject_belief`` (O,), ``object_belief`` (N, O) over the scene's objects.
    """

    task_id: str
    instruction: str
    placements: list[Placement]
    success: float
    image: Path | None
    tokens: tuple[str, ...] = ()
    attention: dict[str, np.ndarray] | None = None
    dropped: int = 0


def draw_particles(
    image: np.ndarray,
    uv: np.ndarray,
    weights: np.ndarray,
    ok: np.ndarray,
    true_uv: np.ndarray | None = None,
    min_width: int = MIN_WIDTH,
) -> np.ndarray:
    """The image ``(H, W, 3)`` RGB with one dot per particle, radius growing with sqrt(weight)."""
    scale = max(1.0, min_width / image.shape[1])
    canvas = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC) if scale > 1 else image.copy()
    overlay = canvas.copy()
    relative = np.sqrt(np.clip(weights / max(float(weights.max()), 1e-12), 0.0, 1.0))
    order = np.argsort(weights)  # light first, heavy on top
    for k in order:
        centre = (int(round(uv[k, 0] * scale)), int(round(uv[k, 1] * scale)))
        radius = int(round(2 + 12 * relative[k]))
        cv2.circle(overlay, centre, radius, GREEN if ok[k] else ORANGE, thickness=-1, lineType=cv2.LINE_AA)
    canvas = cv2.addWeighted(overlay, 0.75, canvas, 0.25, 0.0)
    if true_uv is not None:
        centre = (int(round(true_uv[0] * scale)), int(round(true_uv[1] * scale)))
        cv2.circle(canvas, centre, 10, (0, 0, 0), thickness=4, lineType=cv2.LINE_AA)
        cv2.circle(canvas, centre, 10, WHITE, thickness=2, lineType=cv2.LINE_AA)
    return canvas


def predict(
    workspace: Workspace,
    ckpt: str | Path,
    task_id: str,
    instruction: str,
    out: Path | None = None,
    seed: int = 0,
    device: str = "cpu",
    draw: bool = True,
) -> PredictResult:
    """Run the checkpoint on one task with ``instruction``; write the PNG (default under ``reports/predict/``)."""
    checkpoint = load_checkpoint(resolve_checkpoint(workspace, ckpt), device)
    (example,) = examples_for(workspace, [task_id], [instruction], source="predict")
    attach_features([example], workspace, Encoders(checkpoint.config, device=device), "given")
    pred = predict_examples(checkpoint, [example], seed_for(seed, 0), device=device, attention=True)
    points, weights = pred.particles[0], pred.weights[0]
    task = example.task
    program = Program.from_json(task.program)
    ok = holds(program, points, task.layout)
    camera = Camera.from_json(task.camera)
    uv = camera.project(np.column_stack([points, np.full(len(points), TABLE_TOP_Z)]))
    order = np.argsort(-weights, kind="stable")
    placements = [
        Placement(
            float(points[k, 0]), float(points[k, 1]), float(uv[k, 0]), float(uv[k, 1]), float(weights[k]), bool(ok[k])
        )
        for k in order
    ]
    image_path = None
    if draw:
        true_uv = camera.project(np.array([[task.after[0], task.after[1], TABLE_TOP_Z]]))[0]
        picture = draw_particles(read_image(workspace, task.image_path), uv, weights, ok, true_uv)
        image_path = (
            Path(out)
            if out is not None
            else workspace.root / "reports" / "predict" / (f"{task_id}-{text_hash(instruction)[:8]}.png")
        )
        encoded, data = cv2.imencode(".png", cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
        if not encoded:
            raise ValueError(f"could not encode the PNG for {image_path}")
        atomic_write_bytes(image_path, data.tobytes())
    return PredictResult(
        task_id,
        instruction,
        placements,
        success(program, points, weights, task.layout),
        image_path,
        tokens=example.parse.tokens,
        attention=pred.attention[0] if pred.attention else None,
        dropped=example.parse.dropped,
    )
