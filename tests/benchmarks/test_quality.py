"""What benchmarks/quality.py prints for one evaluation."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from paragon.evaluation import EvaluationResult, Metric, Stat

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "quality.py"


def load_quality():
    """The benchmark script as a module (benchmarks/ is scripts, not a package)."""
    spec = importlib.util.spec_from_file_location("quality_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def evaluation() -> EvaluationResult:
    stat = Stat(mean=0.5, std=0.01, ci_low=0.4, ci_high=0.6, per_repeat=(0.5,))
    metrics = [
        Metric("cell", "single/unambiguous", 7, {"success": stat}),
        Metric("overall", "all", 9, {"success": stat}),
        Metric("colours", "held-out", 2, {"success": stat}),
        Metric("ambiguity", "ambiguous", 3, {"success": stat}),
    ]
    return EvaluationResult("e1", Path("c.pt"), 9, 1, [0], metrics, {"success": np.zeros(9)}, 1.23)


def test_val_is_labelled_for_choices_and_test_for_reporting() -> None:
    quality = load_quality()
    val, test = quality.summarise("val", evaluation()), quality.summarise("test", evaluation())
    assert (val["use"], test["use"]) == ("choices", "report")
    assert val["examples"] == 9 and val["eval_s"] == 1.2 and val["repeats"] == 1
    printed = {"success": {"pct": 50.0, "std": 1.0, "ci95": [40.0, 60.0]}}
    assert val["cell"] == {"single/unambiguous": {"n": 7, **printed}}
    assert val["overall"] == {"all": {"n": 9, **printed}}
    assert val["colours"] == {"held-out": {"n": 2, **printed}}
    assert "ambiguity" not in val  # the cells already split by ambiguity


def test_a_design_unknown_to_the_benchmark_is_refused(monkeypatch, capsys) -> None:
    quality = load_quality()
    monkeypatch.setattr("sys.argv", ["quality.py", "--workspace", "ws", "--designs", "main,no-such"])
    with pytest.raises(SystemExit) as exit:
        quality.parse_args()
    assert exit.value.code == 2
    assert "no-such" in capsys.readouterr().err


def test_train_only_and_evaluate_only_exclude_each_other(monkeypatch, capsys) -> None:
    quality = load_quality()
    monkeypatch.setattr("sys.argv", ["quality.py", "--workspace", "ws", "--train-only", "--evaluate-only"])
    with pytest.raises(SystemExit) as exit:
        quality.parse_args()
    assert exit.value.code == 2 and "exclude" in capsys.readouterr().err
