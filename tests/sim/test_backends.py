"""The two physics backends of ``sim.env`` (C MuJoCo on a CPU, MJX on an accelerator) integrate the same
model: the expert solves a task under each, one control step from the same state agrees to within the
float32/float64 and solver differences, and bad backend names or batch sizes are refused."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from ftp1_jax.sim import env as env_mod
from ftp1_jax.sim import rollout
from ftp1_jax.sim import tasks

SENSORS = ("SimGelSight", "SimWristFT")


def _env(backend: str) -> env_mod.SimEnv:
    return env_mod.SimEnv(env_mod.EnvConfig(SENSORS, tactile_size=16, camera_size=32, backend=backend))


@pytest.fixture(scope="module")
def envs():
    return {b: _env(b) for b in ("mujoco", "mjx")}


def test_auto_picks_c_mujoco_on_a_cpu():
    assert jax.default_backend() == "cpu"
    assert env_mod.resolve_backend("auto") == "mujoco" and _env("auto").backend == "mujoco"
    with pytest.raises(ValueError, match=r"expected one of \('auto', 'mjx', 'mujoco'\), found 'bullet'"):
        env_mod.EnvConfig(SENSORS, backend="bullet")


def test_one_step_agrees_between_backends(envs):
    task = tasks.get_task("lift_can")
    out = {}
    for name, sim in envs.items():
        eps = [
            tasks.sample_episode(task, s, env_mod.default_overrides(sim.mj_model), sim.ids, sim.mj_model.nq)
            for s in (3, 4)
        ]
        ov, data = sim.reset(
            {k: np.stack([e.overrides[k] for e in eps]) for k in env_mod.OVERRIDE_FIELDS},
            np.stack([e.qpos for e in eps]),
        )
        wrist = np.stack([e.qpos[list(sim.ids.wrist_qpos)] for e in eps])
        ctrl = np.concatenate([wrist + np.array([0.0, 0.0, -0.01]), np.full((2, 2), 0.03)], axis=1).astype(
            np.float32
        )
        for _ in range(3):
            data, sens, priv = sim.step(ov, data, ctrl, np.zeros((2, 6), np.float32), jax.random.PRNGKey(0))
        cams = sim.render_cameras(ov, data)
        out[name] = (
            jax.tree_util.tree_map(np.asarray, priv),
            {k: np.asarray(v) for k, v in sens.items()},
            cams,
        )
    (p_c, s_c, c_c), (p_x, s_x, c_x) = out["mujoco"], out["mjx"]
    # free fall of nothing, wrist and fingers driven by the same position servos: millimetre agreement
    np.testing.assert_allclose(p_c["wrist_pos"], p_x["wrist_pos"], atol=1e-3)
    np.testing.assert_allclose(p_c["opening"], p_x["opening"], atol=1e-3)
    np.testing.assert_allclose(p_c["obj_pos"], p_x["obj_pos"], atol=1e-3)
    assert p_c["finite"].all() and p_x["finite"].all()
    for k in s_c:
        assert s_c[k].shape == s_x[k].shape and s_c[k].dtype == s_x[k].dtype
    for k in c_c:  # cameras see the same scene (the wrist moved by the same millimetres)
        assert np.mean(np.abs(np.asarray(c_c[k], np.int16) - np.asarray(c_x[k], np.int16))) < 4.0


@pytest.mark.parametrize("backend", ["mujoco", "mjx"])
def test_expert_lifts_the_can_under_each_backend(envs, backend):
    task = tasks.get_task("lift_can")
    res = rollout.run_batch(envs[backend], rollout.ExpertPolicy("lift_can"), task, [0, 1])
    assert all(r.success for r in res), [(r.seed, r.reason) for r in res]


def test_batch_mismatch_is_refused(envs):
    sim = envs["mujoco"]
    task = tasks.get_task("lift_can")
    ep = tasks.sample_episode(task, 0, env_mod.default_overrides(sim.mj_model), sim.ids, sim.mj_model.nq)
    ov, data = sim.reset({k: ep.overrides[k][None] for k in env_mod.OVERRIDE_FIELDS}, ep.qpos[None])
    with pytest.raises(ValueError, match=r"ctrl has batch 2, the state has 1 envs"):
        sim.step(ov, data, np.zeros((2, 5), np.float32), np.zeros((2, 6), np.float32), jax.random.PRNGKey(0))
