"""The contract between the trainer and an evaluator (as big_vision's evaluators: the trainer knows only the call).

``train.main(config, evaluator_factory=...)`` builds ``evaluator_factory(config, domain_names)`` once when
``eval.every > 0``. Every ``eval.every`` steps and after the last one, the trainer exports the current weights
itself (EMA when enabled, LoRA merged, float32: exactly the end-of-run export) to ``<run_dir>/eval/<step>`` and
calls ``evaluator(step, export_dir)``. The call returns ``{task: {"success_rate": float, ...}}``, which the
trainer logs (metrics.jsonl, TensorBoard ``eval/<task>/success_rate``) and returns as ``evals``; the export is
deleted afterwards unless ``eval.keep_exports``. The trainer never imports what evaluates (the simulator sits
layers above it); ``scripts/train.py`` and ``scripts/quickstart.py`` pass ``ftp1_jax.sim.train_eval.SimEvaluator``.
"""

from __future__ import annotations

import pathlib
from collections.abc import Callable
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any
from typing import Protocol


class Evaluator(Protocol):
    """One evaluation of an exported policy: ``(step, export_dir) -> {task: {"success_rate", ...}}``."""

    def __call__(self, step: int, export_dir: pathlib.Path) -> Mapping[str, Mapping[str, Any]]: ...


# (train config, training domain names in domain-id order) -> Evaluator
EvaluatorFactory = Callable[[Any, Sequence[str]], Evaluator]


def check_results(step: int, results: Any) -> dict[str, dict[str, Any]]:
    """The evaluator's return value as ``{task: {...}}``, or a ``TypeError`` naming the step and what was found
    (every task's summary needs a numeric ``success_rate``)."""
    if not isinstance(results, Mapping):
        raise TypeError(
            f"eval at step {step}: the evaluator returned {type(results).__name__}; expected a dict "
            "{task: {'success_rate': float, ...}}"
        )
    out: dict[str, dict[str, Any]] = {}
    for task, summary in results.items():
        rate = summary.get("success_rate") if isinstance(summary, Mapping) else None
        if not isinstance(rate, int | float):
            raise TypeError(
                f"eval at step {step}: task {task!r} has no numeric 'success_rate' (found {summary!r})"
            )
        out[str(task)] = dict(summary)
    return out
