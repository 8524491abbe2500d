"""A simulated crowd: fills a HIT batch the way MTurk workers would, into an MTurk results CSV.

``simulate_batch`` reads a batch folder (``batch.json``, ``input.csv``) and the tasks' programs
and scenes from the workspace database, and writes

* ``BATCH_DIR/results.csv`` in MTurk's exact batch-results format (``mturk_format``), with
  ``RequesterAnnotation`` = ``paragon:simulated:<batch_id>``, WorkerIds starting with ``SIM``,
  ``AssignmentStatus`` Submitted, and one ``Answer.taskAnswers`` JSON list per assignment;
* ``BATCH_DIR/simulated_workers.json``: every simulated WorkerId with its kind (``good`` or a
  bad kind from ``BAD_KINDS``) and persona, so QC's precision and recall can be measured.

The crowd is a pool of ``workers`` personas. A share ``bad_fraction`` of them is bad, the bad
kinds dealt in turn so that each appears once there are five bad workers:

* ``empty``: blank answers (as if the form's checks were bypassed, e.g. through the API);
* ``spam``: random letters, keyboard mashing or one word repeated;
* ``copy_example``: the HIT's worked example (batch.json ``example.text``), mostly pasted;
* ``off_topic``: remarks about the task or a description of the scene without any move;
* ``too_fast``: short, plausible text written in implausibly few seconds.

Good workers write from the task's program and scene, the way real crowds write (calibrated on
real crowd text, ``benchmarks/crowd_realism.py``): mostly plain imperatives (``STYLE_SHARES``),
synonyms for objects, colours and relations (``catalog.kind_synonyms``, colour synonyms,
``CROWD_RELATION_PHRASES``), the image's sense and compass words for sides (``IMAGE_PHRASES``,
``COMPASS_PHRASES``), multi-step paths (``PATH_SHARE``), over- and under-specified references,
references by position ("the mug closest to you"), reordered and sometimes dropped clauses, rare
casual frames ("can you", "pls"), dropped function words, a few typos, and occasional
vagueness. Each persona has a style, typo rate, speed and productivity.

Its modules: ``phrases`` (the words and shares it writes with), ``personas`` (the workers),
``scenes`` (what a worker sees of a task), ``writing`` (good and bad answers) and ``batch``
(``simulate_batch`` and the files it writes).

Everything is drawn from ``numpy`` generators seeded by (seed, ...): personas by (seed, worker),
who takes which HIT by (seed, batch, HIT), each answer by (seed, batch, HIT, slot). The same
batch and seed give byte-identical files. Simulated answers are never human: ingest stores their
source as ``simulated``.
"""

from paragon_data.crowd.batch import (
    RESULTS_NAME,
    SIMULATED_ANNOTATION,
    WORKERS_NAME,
    SimulationSummary,
    assignment_row,
    bad_share,
    check_overwrite,
    created_at,
    fixed_fields,
    read_inputs,
    simulate_batch,
    write_simulation,
    write_workers_file,
)
from paragon_data.crowd.personas import (
    BAD_KINDS,
    WORKER_PREFIX,
    Persona,
    approval_history,
    deal_bad_kinds,
    make_personas,
    mturk_like_id,
    worker_id_for,
)
from paragon_data.crowd.phrases import (
    COMPASS_PHRASES,
    COMPASS_SHARE,
    CROWD_RELATION_PHRASES,
    IMAGE_PHRASES,
    IMAGE_WORDS_SHARE,
    PATH_SHARE,
    STYLE_SHARES,
    STYLES,
    TOUCH_PHRASES,
    TOUCH_SHARE,
    VAGUE_RELATIONS,
)
from paragon_data.crowd.scenes import CrowdError, SceneObject, TaskScene, load_task_scenes
from paragon_data.crowd.writing import add_noise, bad_instruction, good_instruction, pair_seconds, refer, where_phrase

__all__ = [
    "BAD_KINDS",
    "COMPASS_PHRASES",
    "COMPASS_SHARE",
    "CROWD_RELATION_PHRASES",
    "CrowdError",
    "IMAGE_PHRASES",
    "IMAGE_WORDS_SHARE",
    "PATH_SHARE",
    "Persona",
    "RESULTS_NAME",
    "SIMULATED_ANNOTATION",
    "STYLES",
    "STYLE_SHARES",
    "SceneObject",
    "SimulationSummary",
    "TOUCH_PHRASES",
    "TOUCH_SHARE",
    "TaskScene",
    "VAGUE_RELATIONS",
    "WORKERS_NAME",
    "WORKER_PREFIX",
    "add_noise",
    "approval_history",
    "assignment_row",
    "bad_instruction",
    "bad_share",
    "check_overwrite",
    "created_at",
    "deal_bad_kinds",
    "fixed_fields",
    "good_instruction",
    "load_task_scenes",
    "make_personas",
    "mturk_like_id",
    "pair_seconds",
    "read_inputs",
    "refer",
    "simulate_batch",
    "where_phrase",
    "worker_id_for",
    "write_simulation",
    "write_workers_file",
]
