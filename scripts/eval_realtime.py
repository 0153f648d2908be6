#!/usr/bin/env python
"""Chunk execution under inference delay in the simulator: success and smoothness per execution mode and delay.

    python scripts/eval_realtime.py --checkpoint EXPORT_DIR [--prefix-checkpoint EXPORT_DIR] [--task lift_can]
        [--episodes 100] [--delays 0,2,4,8] [--modes sync,naive,rtc] [--batch-size 50] [--replan-every 8]
        [--image-size 32] [--tactile-size 32] [--video-delay 4] [--out DIR]

For every delay d (control steps) and mode (``sync``: the robot waits; ``naive``: switch to the new chunk when it
arrives; ``rtc``: inference-time RTC, guided sampling against the previous chunk with the paper's soft weights
(``exp``, beta 5); ``rtc_ones``: the same with weight 1 on the whole overlap), the policy of ``--checkpoint``
runs ``--episodes`` seeded episodes (seeds 1,000,000 on, the quickstart's) through ``sim.rollout.run_batch`` with
``Execution(mode, d)``; ``--prefix-checkpoint`` (a policy trained with ``model.rtc_prefix``) adds the row
``rtc_train`` (training-time RTC; ``--modes none`` runs only those). At d = 0 ``naive`` is ``sync`` by construction and is not run again. Prints
one line per cell: success with its 95 % Wilson interval, the mean wrist / gripper jump at chunk boundaries (mm),
the interior wrist step (mm), the jerk (m/s³) and held steps; writes ``results.json`` (updated after every cell),
the commanded set-points of the first episode of each cell (for ``scripts/plot_realtime.py``) and, at
``--video-delay``, a PNG strip of the first episode under ``naive`` beside ``rtc`` (``strip_naive_rtc.png``).
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import logging
import pathlib
import sys
import time

import numpy as np

SENSOR = "SimGelSight,SimWristFT"
SEED = 1_000_000
# guided-RTC settings per mode label: the paper's soft weights, and full weight on the whole overlap
GUIDED = {"rtc": ("exp", 5.0), "rtc_ones": ("ones", 5.0)}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--checkpoint", type=pathlib.Path, required=True, help="a trained policy's export directory"
    )
    p.add_argument("--prefix-checkpoint", type=pathlib.Path, default=None, help="a model.rtc_prefix policy")
    p.add_argument("--task", default="lift_can")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--delays", default="0,2,4,8")
    p.add_argument(
        "--modes", default="sync,naive,rtc", help="comma-separated modes, or none (rtc_train only)"
    )
    p.add_argument("--batch-size", type=int, default=50)
    p.add_argument("--replan-every", type=int, default=8, help="rows executed per chunk (s)")
    p.add_argument("--image-size", type=int, default=32)
    p.add_argument("--tactile-size", type=int, default=32)
    p.add_argument("--video-delay", type=int, default=4, help="delay of the naive-vs-rtc strip (-1: none)")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/realtime"))
    return p.parse_args(argv)


def _ints(text: str, what: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--{what} expects comma-separated ints, found {text!r}") from None
    if not values or min(values) < 0:
        raise SystemExit(f"--{what} expects ints >= 0, found {text!r}")
    return values


def run_cell(sim_env, policy, task, episodes, batch_size, replan_every, execution, hook=None):
    """``episodes`` seeded episodes under ``execution`` -> (summary with smoothness, first episode's commands)."""
    from ftp1_jax.sim import rollout
    from ftp1_jax.sim import smoothness
    from ftp1_jax.sim import tasks as tasks_mod

    tk = tasks_mod.get_task(task)
    seeds = list(range(SEED, SEED + episodes))
    results = []
    for i in range(0, episodes, batch_size):
        chunk = seeds[i : i + batch_size]
        real = len(chunk)
        chunk += [seeds[-1] + 10_000_000 + j for j in range(batch_size - real)]  # one compiled shape
        res = rollout.run_batch(
            sim_env, policy, tk, chunk, replan_every=replan_every, execution=execution, frame_hook=hook
        )
        hook = None
        results += res[:real]
    out = rollout.summarize(task, tuple(SENSOR.split(",")), results, execution.mode)
    out["smoothness"] = smoothness.smoothness(results)
    first = results[0]
    return out, {
        "commands": first.commands.tolist(),
        "switches": list(first.switches),
        "success": first.success,
    }


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    delays = _ints(args.delays, "delays")
    modes = [] if args.modes == "none" else [m.strip() for m in args.modes.split(",") if m.strip()]
    from ftp1_jax import sim
    from ftp1_jax.models.rtc import RTCSettings
    from ftp1_jax.sim import api as sim_api
    from ftp1_jax.sim import rollout
    from ftp1_jax.sim.video import FrameStrip

    known = ("sync", "naive", *GUIDED)
    bad = [m for m in modes if m not in known]
    if bad:
        print(f"unknown mode(s) {bad}; expected some of {known}", file=sys.stderr)
        return 2
    for path in (args.checkpoint, args.prefix_checkpoint):
        if path is not None and not path.exists():
            print(f"checkpoint {path} does not exist", file=sys.stderr)
            return 2
    args.out.mkdir(parents=True, exist_ok=True)
    env = sim_api.make_env(sim_api.parse_sensors(SENSOR), args.tactile_size, args.image_size)
    policies = {"base": sim.load_checkpoint_policy(args.checkpoint, args.task, SENSOR)}
    if args.prefix_checkpoint is not None:
        policies["prefix"] = sim.load_checkpoint_policy(args.prefix_checkpoint, args.task, SENSOR)
    cells = [(m, d, "base") for d in delays for m in modes if not (m == "naive" and d == 0)]
    if "prefix" in policies:
        cells += [("rtc_train", d, "prefix") for d in delays]
    rows, traces, strips = [], {}, {}
    for label, d, which in cells:
        mode = "rtc" if label in ("rtc_train", *GUIDED) else label
        if label in GUIDED:
            schedule, beta = GUIDED[label]
            policies[which].rtc = RTCSettings(mode="guided", max_guidance=beta, schedule=schedule)
        hook = None
        if d == args.video_delay and label in ("naive", "rtc"):
            hook = strips[label] = FrameStrip(env.config.sensors, every=6, max_rows=20)
        t0 = time.time()
        out, trace = run_cell(
            env,
            policies[which],
            args.task,
            args.episodes,
            min(args.batch_size, args.episodes),
            args.replan_every,
            rollout.Execution(mode, d),
            hook,
        )
        out |= {"label": label, "delay": d, "seconds": time.time() - t0}
        rows.append(out)
        traces[f"{label}_d{d}"] = trace
        s = out["smoothness"]
        lo, hi = out["ci95"]
        print(
            f"{label:9s} d={d}: {out['successes']}/{out['episodes']} ({lo:.2f}-{hi:.2f})  boundary jump wrist "
            f"{s['boundary_wrist_jump_mm']:.2f} mm, gripper {s['boundary_gripper_jump_mm']:.2f} mm; interior "
            f"step {s['interior_wrist_step_mm']:.2f} mm; jerk {s['jerk_m_s3']:.1f} m/s3; holds "
            f"{s['hold_steps_per_episode']:.1f}/episode; {out['failure_reasons']} ({out['seconds']:.0f} s)",
            flush=True,
        )
        (args.out / "results.json").write_text(json.dumps({"rows": rows}, indent=1) + "\n")
        (args.out / "traces.json").write_text(json.dumps(traces) + "\n")
    if len(strips) == 2 and all(s.rows for s in strips.values()):
        import imagecodecs

        imgs = [np.concatenate(strips[k].rows, axis=0) for k in ("naive", "rtc")]
        n = min(len(i) for i in imgs)
        gap = np.full((n, 4, 3), 255, np.uint8)
        path = args.out / "strip_naive_rtc.png"
        path.write_bytes(imagecodecs.png_encode(np.concatenate([imgs[0][:n], gap, imgs[1][:n]], axis=1)))
        print(f"strip: {path} (left naive, right rtc, d = {args.video_delay}, every 6th control step)")
    print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
