#!/usr/bin/env python
"""The toy run on the simulated tactile benchmark, end to end, on a CPU.

    python scripts/quickstart.py [--out runs/quickstart] [--tasks lift_can] [--episodes N]
        [--eval-episodes 100] [--steps N] [--eval-every N] [--curve-episodes N] [--set KEY=VALUE ...]

1. generate scripted-expert episodes for each task (C MuJoCo on a CPU, MJX on an accelerator; FTP-1's zarr
   format), unless present;
2. compute their per-domain normalisation statistics;
3. train the toy FTP-1 (`configs/train/ftp1_toy_sim.toml`) on them, evaluating it in the simulator every
   ``--eval-every`` steps on a fixed seed set (the learning curve, written to metrics.jsonl and TensorBoard);
4. evaluate the final policy closed loop on ``--eval-episodes`` seeded episodes beside the scripted expert
   and a random policy, with 95 % intervals;
5. print the success table and the curve (the last line is one JSON object with every number).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import pathlib
import sys
import time

SENSOR = "SimGelSight,SimWristFT"
EPISODES = 200  # expert demonstrations per task
CURVE_EPISODES = 20  # episodes per learning-curve point (fixed seeds)
GEN_BATCH = 25  # environments per generation batch
EVAL_BATCH = 50  # environments per evaluation batch


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/quickstart"))
    parser.add_argument("--tasks", default="lift_can", help="comma-separated sim task names")
    parser.add_argument("--episodes", type=int, default=EPISODES, help="expert episodes generated per task")
    parser.add_argument(
        "--eval-episodes", type=int, default=100, help="final closed-loop episodes per task and policy"
    )
    parser.add_argument("--steps", type=int, default=None, help="training steps (default: the config's)")
    parser.add_argument(
        "--eval-every", type=int, default=None, help="steps between learning-curve points (0: none)"
    )
    parser.add_argument(
        "--curve-episodes", type=int, default=CURVE_EPISODES, help="episodes per learning-curve point"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a training-config override (e.g. model.rtc_prefix=9: training-time RTC, docs/realtime.md)",
    )
    parser.add_argument("--image-size", type=int, default=32, help="simulated camera resolution")
    parser.add_argument("--tactile-size", type=int, default=32, help="simulated gel-pad image resolution")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    for noisy in ("absl", "orbax", "jax"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    from ftp1_jax import sim
    from ftp1_jax.data.config import DomainConfig
    from ftp1_jax.data.norm_stats import compute_norm_stats
    from ftp1_jax.sim import api as sim_api
    from ftp1_jax.sim.train_eval import SimEvaluator
    from ftp1_jax.training import train
    from ftp1_jax.training.config import get_config

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in sim.TASK_NAMES]
    if unknown:
        print(f"unknown task(s) {unknown}; known: {list(sim.TASK_NAMES)}", file=sys.stderr)
        return 2
    t_start = time.time()
    data_root = args.out / "sim_data"
    env = sim_api.make_env(sim_api.parse_sensors(SENSOR), args.tactile_size, args.image_size)

    # 1. data
    for task in tasks:
        store = data_root / task / f"{task}.zarr"
        if store.exists():
            print(f"[data] {store} exists, kept")
            continue
        summary = sim.generate(
            task,
            SENSOR,
            episodes=args.episodes,
            out_dir=data_root / task,
            image_size=args.image_size,
            tactile_size=args.tactile_size,
            batch_size=GEN_BATCH,
            sim=env,
        )
        print(
            f"[data] {task}: {summary['episodes']} episodes, {summary['frames']} frames, {summary['seconds']:.0f} s"
        )

    # 2. norm stats
    overrides = {"checkpoint_dir": str(args.out / "train"), "overwrite": "true"}
    if args.steps is not None:
        overrides["num_train_steps"] = str(args.steps)
    if args.eval_every is not None:
        overrides["eval.every"] = str(args.eval_every)
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            print(f"--set expects KEY=VALUE, found {item!r}", file=sys.stderr)
            return 2
        overrides[key] = value
    overrides.update(
        {
            "eval.episodes": str(args.curve_episodes),
            "eval.image_size": str(args.image_size),
            "eval.tactile_size": str(args.tactile_size),
            "eval.sensor": SENSOR,
        }
    )
    cfg = get_config("ftp1_toy_sim", overrides)
    domains = tuple(DomainConfig(name=f"Sim_{t}", path=str((data_root / t).resolve())) for t in tasks)
    stats_dir = args.out / "norm_stats"
    data_cfg = dataclasses.replace(cfg.data, domains=domains, norm_stats_dir=str(stats_dir.resolve()))
    compute_norm_stats(data_cfg, stats_dir)
    print(f"[stats] {stats_dir}")

    # 3. training, with the learning curve
    cfg = dataclasses.replace(cfg, data=data_cfg)
    t_train = time.time()
    result = train.main(cfg, evaluator_factory=SimEvaluator if cfg.eval.every > 0 else None)
    records = result["records"]
    train_minutes = (time.time() - t_train) / 60
    print(
        f"[train] loss {records[0]['loss']:.4f} -> {records[-1]['loss']:.4f} over {result['final_step']} steps "
        f"({train_minutes:.1f} min, curve included)"
    )
    curve = [
        {"step": e["step"], "task": task, **{k: r[k] for k in ("success_rate", "ci95", "episodes")}}
        for e in result["evals"]
        for task, r in e["eval"].items()
    ]
    export = pathlib.Path(result["run_dir"]) / "export"

    # 4. evaluation
    rows = []
    for task in tasks:
        for name in ("trained", "expert", "random"):
            policy = sim.load_checkpoint_policy(export, task, SENSOR) if name == "trained" else name
            out = sim.evaluate(
                policy,
                task,
                SENSOR,
                episodes=args.eval_episodes,
                image_size=args.image_size,
                tactile_size=args.tactile_size,
                batch_size=min(EVAL_BATCH, args.eval_episodes),
                sim=env,
                policy_name=name,
            )
            rows.append(
                {
                    "task": task,
                    "policy": name,
                    **{k: out[k] for k in ("success_rate", "ci95", "episodes", "failure_reasons")},
                }
            )
            lo, hi = out["ci95"]
            print(
                f"[eval] {task:14s} {name:8s} {out['success_rate']:.2f} (95 % CI {lo:.2f}-{hi:.2f}, "
                f"{out['episodes']} episodes) {out['failure_reasons']}"
            )

    # 5. tables
    print()
    print("learning curve (success on the fixed curve seeds):")
    for c in curve:
        print(f"  step {c['step']:5d} {c['task']:14s} {c['success_rate']:.2f} ({c['episodes']} episodes)")
    print(f"{'task':14s} " + " ".join(f"{p:>8s}" for p in ("trained", "expert", "random")))
    for task in tasks:
        rates = {r["policy"]: r["success_rate"] for r in rows if r["task"] == task}
        print(f"{task:14s} " + " ".join(f"{rates[p]:8.2f}" for p in ("trained", "expert", "random")))
    print(
        json.dumps(
            {
                "minutes": round((time.time() - t_start) / 60, 1),
                "train_minutes": round(train_minutes, 1),
                "final_loss": records[-1]["loss"],
                "results": rows,
                "curve": curve,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
