"""Sim benchmark speed: env-steps/s of physics + tactile rendering for 1 and 64 environments on CPU, camera
render time, and the wall time to generate N expert episodes of one task (zarr written).

    python benchmarks/bench_sim.py [--envs 1,64] [--steps 50] [--gen-task lift_can] [--gen-episodes 100]

An env-step is one control step (scene.SUBSTEPS = 10 MJX physics steps of 4 ms) plus every configured
tactile sensor. Compile time is reported separately (first call) and excluded from the rates.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--envs", default="1,64")
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--sensor", default="SimGelSight,SimTaxel4x4x3,SimWristFT")
    p.add_argument("--tactile-size", type=int, default=64)
    p.add_argument("--camera-size", type=int, default=224)
    p.add_argument("--gen-task", default="lift_can")
    p.add_argument("--gen-episodes", type=int, default=100)
    p.add_argument("--gen-camera-size", type=int, default=64)
    p.add_argument("--gen-batch", type=int, default=50)
    p.add_argument("--cache-dir", default=os.environ.get("FTP1_JAX_CACHE_DIR", ".jax_cache"))
    a = p.parse_args()

    import jax
    import numpy as np

    jax.config.update("jax_compilation_cache_dir", a.cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    from ftp1_jax.sim import api
    from ftp1_jax.sim import env as env_mod
    from ftp1_jax.sim import scene
    from ftp1_jax.sim import tasks

    report: dict = {"device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "sensors": a.sensor}
    sim = api.make_env(a.sensor, a.tactile_size, a.camera_size)
    task = tasks.get_task("lift_can")
    for b in [int(x) for x in a.envs.split(",")]:
        eps = [
            tasks.sample_episode(task, s, env_mod.default_overrides(sim.mj_model), sim.ids, sim.mj_model.nq)
            for s in range(b)
        ]
        ov, data = sim.reset(
            {k: np.stack([e.overrides[k] for e in eps]) for k in env_mod.OVERRIDE_FIELDS},
            np.stack([e.qpos for e in eps]),
        )
        ctrl = np.stack(
            [np.r_[e.qpos[list(sim.ids.wrist_qpos)] - [0, 0, 0.1], 0.01, 0.01] for e in eps]
        ).astype(np.float32)
        bias = np.zeros((b, 6), np.float32)
        key = jax.random.PRNGKey(0)
        t0 = time.time()
        out = sim.step(ov, data, ctrl, bias, key)
        jax.block_until_ready(out)
        compile_s = time.time() - t0
        data = out[0]
        t0 = time.time()
        for _ in range(a.steps):
            data, sens, _priv = sim.step(ov, data, ctrl, bias, key)
        jax.block_until_ready(sens)
        dt = time.time() - t0
        t0 = time.time()
        cams = sim.render_cameras(ov, data)
        jax.block_until_ready(cams)
        rcompile = time.time() - t0
        t0 = time.time()
        for _ in range(3):
            cams = sim.render_cameras(ov, data)
        jax.block_until_ready(cams)
        rdt = (time.time() - t0) / 3
        report[f"envs_{b}"] = {
            "step_compile_s": round(compile_s, 1),
            "env_steps_per_s": round(a.steps * b / dt, 1),
            "physics_steps_per_s": round(a.steps * b * scene.SUBSTEPS / dt, 1),
            "camera_compile_s": round(rcompile, 1),
            f"camera_render_s_per_batch_{a.camera_size}px_2cams": round(rdt, 3),
        }
        print(json.dumps({f"envs_{b}": report[f"envs_{b}"]}), flush=True)
    if a.gen_episodes > 0:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.time()
            g = api.generate(
                a.gen_task,
                a.sensor,
                a.gen_episodes,
                d,
                seed=0,
                image_size=a.gen_camera_size,
                tactile_size=a.tactile_size,
                batch_size=min(a.gen_batch, a.gen_episodes),
            )
            report["generate"] = {
                "task": a.gen_task,
                "episodes": g["episodes"],
                "frames": g["frames"],
                "camera_size": a.gen_camera_size,
                "seconds": round(time.time() - t0, 1),
                "expert_success_rate": g["expert_success_rate"],
            }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
