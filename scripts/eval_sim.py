"""Closed-loop evaluation on the sim benchmark.

    python scripts/eval_sim.py --list
    python scripts/eval_sim.py --policy expert --task insert_hole --episodes 100
    python scripts/eval_sim.py --policy random --task lift_can --episodes 100
    python scripts/eval_sim.py --checkpoint DIR --task insert_hole --episodes 50 --video out/strip.png
    python scripts/eval_sim.py --policy expert --task lift_can --episodes 1 --video out/lift_can.mp4
    python scripts/eval_sim.py --checkpoint DIR --task all --episodes 100     # every task, one call

Environments run batched (``--batch-size`` at a time, vmapped physics and cameras; a trained policy is asked
once per control step for every environment that needs a chunk). Prints the success rate with a 95 % Wilson
interval, mean episode length and failure reasons per task; the LAST line printed is one JSON object: for one
task, with at least task, sensor, episodes, success_rate; for several (``--task all`` or ``a,b``),
``{"results": [one such object per task], "mean_success_rate": ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys


def read_calibration(arg: str) -> dict:
    """``--calibration``: a JSON object given inline, or the path of a file holding one."""
    path = pathlib.Path(arg)
    text, where = (path.read_text(), str(path)) if path.is_file() else (arg, "the --calibration argument")
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(
            f"--calibration: {where} is not JSON ({e}); expected an object such as "
            '\'{"SimGelSight": {"gain": 1.0, "offset": 0.0, "noise_std": 2.0}}\' or the path of a file holding one'
        ) from None
    if not isinstance(value, dict):
        raise ValueError(f"--calibration: {where} holds a {type(value).__name__}; expected a JSON object")
    return value


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--list", action="store_true", help="print task and sensor names and exit")
    p.add_argument("--task", help="a task name, several comma-separated, or 'all'")
    p.add_argument("--sensor", default="SimGelSight,SimWristFT", help="comma-separated sim sensor names")
    p.add_argument("--policy", default="expert", choices=["expert", "expert_notouch", "random"])
    p.add_argument("--checkpoint", default=None, help="trained policy directory (overrides --policy)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1_000_000)
    p.add_argument("--batch-size", type=int, default=50)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--tactile-size", type=int, default=32)
    p.add_argument("--replan-every", type=int, default=8, help="chunk rows executed per policy query")
    p.add_argument(
        "--video",
        default=None,
        help="save the first episode here: a frame strip (.png) or a video of every control step (.mp4)",
    )
    p.add_argument(
        "--calibration",
        default=None,
        help="per-sensor gain/offset/noise_std overrides: a JSON object, or the path of a JSON file holding one",
    )
    p.add_argument("--cache-dir", default=os.environ.get("FTP1_JAX_CACHE_DIR", ".jax_cache"))
    a = p.parse_args(argv)

    from ftp1_jax.sim import tactile
    from ftp1_jax.sim import tasks

    if a.list:
        print("tasks:")
        for name, t in tasks.TASKS.items():
            print(f"  {name:14s} {t.description}")
        print("sensors:")
        for name in tactile.SENSOR_NAMES:
            print(f"  {name:14s} {tactile.sensor_type(name)}")
        print(json.dumps({"tasks": list(tasks.TASK_NAMES), "sensors": list(tactile.SENSOR_NAMES)}))
        return 0
    if not a.task:
        p.error("--task is required (or --list)")

    import jax

    jax.config.update("jax_compilation_cache_dir", a.cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    from ftp1_jax.sim import api
    from ftp1_jax.sim import video

    task_names = list(tasks.TASK_NAMES) if a.task == "all" else [t.strip() for t in a.task.split(",") if t]
    try:
        for t in task_names:
            tasks.get_task(t)
        sensors = api.parse_sensors(a.sensor)
        calibration = read_calibration(a.calibration) if a.calibration else None
        tactile.calibration_from_dict(calibration)
        policies = {
            t: api.make_policy(a.policy, t, sensors, checkpoint=a.checkpoint, seed=a.seed) for t in task_names
        }
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    name = "checkpoint" if a.checkpoint else a.policy
    env = api.make_env(sensors, a.tactile_size, a.image_size, calibration)
    results = []
    for task, policy in policies.items():
        strip = video.make_recorder(a.video, sensors) if a.video else None
        out = api.evaluate(
            policy,
            task,
            sensors,
            a.episodes,
            seed=a.seed,
            image_size=a.image_size,
            tactile_size=a.tactile_size,
            batch_size=min(a.batch_size, a.episodes),
            replan_every=a.replan_every,
            sim=env,
            frame_hook=strip,
            policy_name=name,
        )
        lo, hi = out["ci95"]
        print(f"task {task}  policy {name}  sensors {out['sensor']}")
        print(
            f"success {out['successes']}/{out['episodes']} = {out['success_rate']:.3f}  (95% CI {lo:.3f}-{hi:.3f})"
        )
        print(
            f"mean episode length {out['mean_length']:.1f} control steps; {out['env_steps_per_s']:.0f} env-steps/s"
        )
        for r, c in out["failure_reasons"].items():
            print(f"  failure {r}: {c}")
        if strip is not None:
            path = a.video if len(policies) == 1 else _per_task(a.video, task)
            out["video"] = strip.save(path)
            print(f"video saved to {out['video']}")
        results.append(out)
    if len(results) == 1:
        print(json.dumps(results[0]))
    else:
        mean = sum(r["success_rate"] for r in results) / len(results)
        print(f"mean success over {len(results)} tasks: {mean:.3f}")
        print(json.dumps({"results": results, "mean_success_rate": mean}))
    return 0


def _per_task(path: str, task: str) -> str:
    """``out/strip.png`` -> ``out/strip_<task>.png``."""
    stem, dot, ext = path.rpartition(".")
    return f"{stem}_{task}.{ext}" if dot else f"{path}_{task}"


if __name__ == "__main__":
    sys.exit(main())
