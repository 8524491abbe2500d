"""One self-contained HTML report of a workspace's runs, with the same numbers as JSON and CSV.

Its modules: ``records`` (what a report is made of), ``runs`` (which evaluations), ``metrics``,
``training`` (loss curves), ``data`` (the data behind it), ``gallery``, ``human`` (the human
ceiling), ``render`` (HTML, JSON, CSV) and ``build`` (``gather`` and ``write_report``).

```python
from paragon_data.report import write_report
paths = write_report(workspace, ["pretrain-1a2b3c4d", "human-5e6f7a8b"], Path("report.html"))
paths.html, paths.json, paths.csv
```

**Which runs.** Each item of ``runs`` is

* an evaluation id (``e`` + 10 hex digits, table ``evaluation_runs``): that evaluation;
* a training run id (table ``training_runs``): its latest evaluation on each data selection;
* a checkpoint (a ``.pt`` path, a run folder, ``RUN/best`` or ``RUN/last``): the evaluations of
  that checkpoint file.

No items: every training run's latest evaluation on each selection. A fine-tuned run's parent is
added when it was evaluated on the same selection (the fine-tuned vs not fine-tuned table needs
both), and the loss curves always show the parent's training before the fine-tuning.

**What it holds** (all from the database; no model is loaded): success per category and
ambiguity (the paper's Table II), fine-tuned vs not fine-tuned on the human test (Table III),
ablations side by side (``model_config``'s ``soft_parsing`` / ``particles`` / ``resampling``),
each as mean ± sample std over the evaluation's repeats; per-relation success; success against
the number of objects and against the instruction's length in words (from ``predictions``
joined with ``scenes`` and the instructions, grouped per repeat, then mean ± std over repeats);
the human ceiling beside the model in Tables II and III (verifiers' placements scored against the
program, ``human_row``); the loss curves (``training_log``); a gallery of the best and worst
tasks of one evaluation (the
before image with repeat 0's particles, dot size growing with weight, green where every
relation of the program holds, the true placement as a white ring; the instruction; the words the soft
parser attended to, from ``prediction_attention``) with the instructions people could not follow;
and the data behind it (QC decisions and
reasons, split sizes, what was simulated).

**Safety.** The template autoescapes every value (worker text is untrusted), charts escape their
labels, images are embedded as ``data:`` URIs, and a Content-Security-Policy forbids scripts and
every network fetch: the file opens anywhere, offline. The three files are written atomically.
"""

from paragon_data.report.build import gather, write_report
from paragon_data.report.gallery import ATTENTION_COLUMNS
from paragon_data.report.records import EvalRef, Metric, ReportError, ReportPaths, selection_key, selection_title
from paragon_data.report.runs import resolve_runs

__all__ = [
    "ATTENTION_COLUMNS",
    "EvalRef",
    "Metric",
    "ReportError",
    "ReportPaths",
    "gather",
    "resolve_runs",
    "selection_key",
    "selection_title",
    "write_report",
]
