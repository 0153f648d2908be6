"""Closed-loop evaluation on the sim benchmark.

    python scripts/eval_sim.py --list
    python scripts/eval_sim.py --policy expert --task insert_hole --episodes 100
    python scripts/eval_sim.py --policy random --task lift_can --episodes 100
    python scripts/eval_sim.py --checkpoint DIR --task insert_hole --episodes 50 --video out/strip.png

Prints the success rate with a 95 % Wilson interval, mean episode length and failure reasons; the LAST line
printed is one JSON object with at least task, sensor, episodes, success_rate.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--list", action="store_true", help="print task and sensor names and exit")
    p.add_argument("--task")
    p.add_argument("--sensor", default="SimGelSight,SimWristFT", help="comma-separated sim sensor names")
    p.add_argument("--policy", default="expert", choices=["expert", "expert_notouch", "random"])
    p.add_argument("--checkpoint", default=None, help="trained policy directory (overrides --policy)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=1_000_000)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--tactile-size", type=int, default=32)
    p.add_argument("--replan-every", type=int, default=8, help="chunk rows executed per policy query")
    p.add_argument("--video", default=None, help="save a frame strip (PNG) of the first episode here")
    p.add_argument("--calibration", default=None, help="JSON per-sensor gain/offset/noise_std overrides")
    p.add_argument("--cache-dir", default=os.environ.get("FTP1_JAX_CACHE_DIR", ".jax_cache"))
    a = p.parse_args(argv)

    from ftp1_jax.sim import tactile
    from ftp1_jax.sim import tasks

    if a.list:
        print("tasks:")
        for name, t in tasks.TASKS.items():
            print(f"  {name:14s} {t.description}")
        print("sensors:")
        for name, typ in tactile.SENSOR_TYPES.items():
            print(f"  {name:14s} {typ}")
        print(json.dumps({"tasks": list(tasks.TASK_NAMES), "sensors": list(tactile.SENSOR_NAMES)}))
        return 0
    if not a.task:
        p.error("--task is required (or --list)")

    import jax

    jax.config.update("jax_compilation_cache_dir", a.cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    from ftp1_jax.sim import api
    from ftp1_jax.sim import video

    try:
        tasks.get_task(a.task)
        sensors = api.parse_sensors(a.sensor)
        calibration = json.loads(a.calibration) if a.calibration else None
        tactile.calibration_from_dict(calibration)
        policy = api.make_policy(a.policy, a.task, sensors, checkpoint=a.checkpoint, seed=a.seed)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    strip = video.FrameStrip(sensors, every=5) if a.video else None
    name = "checkpoint" if a.checkpoint else a.policy
    out = api.evaluate(
        policy,
        a.task,
        sensors,
        a.episodes,
        seed=a.seed,
        image_size=a.image_size,
        tactile_size=a.tactile_size,
        batch_size=min(a.batch_size, a.episodes),
        replan_every=a.replan_every,
        calibration=calibration,
        frame_hook=strip,
        policy_name=name,
    )
    lo, hi = out["ci95"]
    print(f"task {a.task}  policy {name}  sensors {out['sensor']}")
    print(
        f"success {out['successes']}/{out['episodes']} = {out['success_rate']:.3f}  (95% CI {lo:.3f}-{hi:.3f})"
    )
    print(
        f"mean episode length {out['mean_length']:.1f} control steps; {out['env_steps_per_s']:.0f} env-steps/s"
    )
    for r, c in out["failure_reasons"].items():
        print(f"  failure {r}: {c}")
    if strip is not None:
        out["video"] = strip.save(a.video)
        print(f"frame strip saved to {out['video']}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
