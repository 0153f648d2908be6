"""Closed-loop evaluation inside a training run: the learning curve comes from the trainer itself.

``SimEvaluator(config, domain_names)`` is the evaluator factory (``ftp1_jax.training.eval_iface``) that
``scripts/train.py`` and ``scripts/quickstart.py`` pass to ``ftp1_jax.training.train.main`` when
``eval.every > 0``. The trainer exports the weights exactly as the end of a run does (``<run_dir>/eval/<step>``)
and calls ``evaluator(step, export_dir)``, which loads that export through the serving path
(``api.load_checkpoint_policy``) and rolls it out batched on the configured seeds, so a curve point measures the
policy a user would serve.
"""

from __future__ import annotations

import logging
import pathlib
import time
from collections.abc import Sequence
from typing import Any

from ftp1_jax.sim import api
from ftp1_jax.sim import tactile
from ftp1_jax.sim import tasks as tasks_mod

log = logging.getLogger("ftp1_jax.sim")
DOMAIN_PREFIX = "Sim_"


def tasks_from_domains(domain_names: Sequence[str]) -> tuple[str, ...]:
    """Sim task names of the training domains named ``Sim_<task>`` (others are skipped)."""
    out = []
    for name in domain_names:
        task = name[len(DOMAIN_PREFIX) :] if name.startswith(DOMAIN_PREFIX) else ""
        if task in tasks_mod.TASK_NAMES:
            out.append(task)
    return tuple(out)


def model_sim_sensors(model_cfg: Any) -> tuple[str, ...]:
    """The sim sensor names among the model's tactile encoders, in the model's order."""
    names = [s.sensor for s in getattr(model_cfg, "tactile_sensors", ())]
    return tuple(dict.fromkeys(n for n in names if n in tactile.SENSOR_NAMES))


class SimEvaluator:
    """Callable ``(step, export_dir) -> {task: summary}`` for the train loop (module docstring)."""

    def __init__(self, config: Any, domain_names: Sequence[str]):
        ev = config.eval
        self.cfg = ev
        self.tasks = tuple(ev.tasks) or tasks_from_domains(domain_names)
        if not self.tasks:
            raise ValueError(
                f"eval.every={ev.every}: no sim task to evaluate; set eval.tasks or train on domains named "
                f"'{DOMAIN_PREFIX}<task>' (found domains {list(domain_names)}; tasks: {list(tasks_mod.TASK_NAMES)})"
            )
        unknown = [t for t in self.tasks if t not in tasks_mod.TASK_NAMES]
        if unknown:
            raise ValueError(
                f"eval.tasks: unknown sim task(s) {unknown}; known: {list(tasks_mod.TASK_NAMES)}"
            )
        self.sensors = api.parse_sensors(ev.sensor) if ev.sensor else model_sim_sensors(config.model)
        if not self.sensors:
            raise ValueError(
                "eval.sensor is empty and the model has no sim tactile sensor; set eval.sensor "
                f"(one of {list(tactile.SENSOR_NAMES)})"
            )
        self.env = api.make_env(self.sensors, ev.tactile_size, ev.image_size)

    def __call__(self, step: int, export_dir: pathlib.Path) -> dict[str, dict]:
        """Roll the export at ``export_dir`` out on every task: {task: {success_rate, ci95, successes, episodes,
        failure_reasons}}."""
        t0 = time.time()
        path = pathlib.Path(export_dir)
        out = {}
        for task in self.tasks:
            policy = api.load_checkpoint_policy(path, task, self.sensors)
            res = api.evaluate(
                policy,
                task,
                self.sensors,
                episodes=self.cfg.episodes,
                seed=self.cfg.seed,
                image_size=self.cfg.image_size,
                tactile_size=self.cfg.tactile_size,
                batch_size=min(self.cfg.batch_size, self.cfg.episodes),
                replan_every=self.cfg.replan_every,
                sim=self.env,
                policy_name="trained",
            )
            out[task] = {
                k: res[k] for k in ("success_rate", "ci95", "successes", "episodes", "failure_reasons")
            }
            log.info(
                "eval step %d %s: %d/%d (95%% CI %.2f-%.2f)",
                step,
                task,
                res["successes"],
                res["episodes"],
                *res["ci95"],
            )
        log.info("eval step %d took %.0f s", step, time.time() - t0)
        return out
