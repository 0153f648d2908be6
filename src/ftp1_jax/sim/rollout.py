"""Closed-loop batched rollouts: the one harness behind evaluation (expert, random, trained policies) and
data generation.

Policy interface: any object with ``infer(obs: dict) -> {"actions": np.ndarray (H, 120)}``. The observation
of one environment holds

- ``images/camera_main_rgb``, ``images/right_wrist_camera_rgb``: (S, S, 3) uint8 (only if the policy asks
  for images: attribute ``needs_images`` true, the default when absent);
- ``state``: the 120-D unified state the data pipeline builds from the written episode (wrist pose relative to
  itself = identity 6D, wrist x/y/z as 3 "arm joints" in dims 9..11, gripper opening in dim 44);
- ``tactile/<key>`` (N, *shape), ``tactile_area/<key>`` (N,) int32, ``tactile_sensor/<key>``,
  ``tactile_type/<key>`` for each configured sensor, keys ``right_tactile_<group>`` as the loader names them;
- ``prompt``: the task instruction; ``env_index``, ``privileged`` (true state, for scripted experts only).

Action execution (world frame; the gripper has a fixed orientation equal to the world's, so the FTP-1
relative wrist pose reduces to a world-frame offset): row k of a chunk queried at wrist position p moves the
wrist to ``p + a_k[0:3]``; the gripper opening is ``a_k[44]`` (absolute, metres). Rotation dims 3..8 and all
other dims are ignored. A policy's chunk is executed for ``replan_every`` rows before the next query.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from ftp1_jax.embodiment import unified
from ftp1_jax.sim import env as env_mod
from ftp1_jax.sim import experts
from ftp1_jax.sim import scene
from ftp1_jax.sim import tactile
from ftp1_jax.sim import tasks as tasks_mod

GRIPPER_DIM = unified.arm_slice("right", unified.HAND).start + unified.GRIPPER_HAND_SLOT  # 44
WRIST_DIMS = slice(0, 3)
ARM_JOINT_DIMS = slice(9, 12)
IDENTITY_9D = np.array([0, 0, 0, 1, 0, 0, 0, 1, 0], np.float64)
GROUP_NAMES = {
    "SimGelSight": "gelsight",
    "SimOptical2": "optical2",
    "SimTaxel4x4x3": "taxel4x4x3",
    "SimTaxel12x32": "taxel12x32",
    "SimWristFT": "wristft",
}
WRIST_RANGE = (np.array([-0.4, -0.4, 0.0]), np.array([0.4, 0.4, 0.5]))


def unified_state(wrist_pos: np.ndarray, opening: float) -> np.ndarray:
    """(120,) float64 state for one env: identity relative wrist pose, wrist xyz in 9..11, gripper at 44."""
    s = np.zeros(unified.ACTION_DIM, np.float64)
    s[0:9] = IDENTITY_9D
    s[ARM_JOINT_DIMS] = wrist_pos
    s[GRIPPER_DIM] = opening
    return s


def action_row(wrist_pos: np.ndarray, target: np.ndarray, opening: float) -> np.ndarray:
    """(120,) action row that moves the wrist from ``wrist_pos`` to ``target`` and sets ``opening``."""
    a = unified_state(target, opening)
    a[WRIST_DIMS] = target - wrist_pos
    return a


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate k/n."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, c - h), min(1.0, c + h)


# ---------------------------------------------------------------------------------------------------------
# built-in policies


class ExpertPolicy:
    """The task's scripted expert behind the policy interface (reads ``obs["privileged"]``). With
    ``reactive=False`` it ignores touch (no contact-triggered closing, slip reaction, search or force loop):
    the ablation that shows the tasks need touch."""

    needs_images = False

    def __init__(self, task: str, reactive: bool = True):
        self.expert = experts.Expert(task, reactive=reactive)

    def reset(self, env_index: int) -> None:
        self.expert.reset(env_index)

    def infer(self, obs: dict) -> dict:
        priv = obs["privileged"]
        tgt, op = self.expert.act(obs["env_index"], priv, obs["episode_info"])
        return {"actions": action_row(priv["wrist_pos"], tgt, op)[None]}


class RandomPolicy:
    """Uniform random wrist offsets (±3 cm) and openings, 8-row chunks."""

    needs_images = False

    def __init__(self, seed: int = 0, horizon: int = 8):
        self.rng = np.random.default_rng(seed)
        self.horizon = horizon

    def infer(self, obs: dict) -> dict:
        a = np.zeros((self.horizon, unified.ACTION_DIM))
        a[:, 0:9] = IDENTITY_9D
        a[:, WRIST_DIMS] = self.rng.uniform(-0.03, 0.03, (self.horizon, 3))
        a[:, GRIPPER_DIM] = self.rng.uniform(0.0, scene.MAX_OPENING, self.horizon)
        return {"actions": a}


# ---------------------------------------------------------------------------------------------------------
# the harness


@dataclasses.dataclass
class EpisodeResult:
    """Outcome of one episode; ``frames`` holds the recorded time-major arrays when recording."""

    seed: int
    success: bool
    reason: str
    length: int
    instruction: str
    frames: dict[str, np.ndarray] | None = None


def _np_priv(priv: dict, i: int) -> dict:
    return {k: v[i] for k, v in priv.items()}


def _ctrl(wrist_target: np.ndarray, opening: np.ndarray) -> np.ndarray:
    w = np.clip(wrist_target, *WRIST_RANGE)
    half = np.clip(opening, 0.0, scene.MAX_OPENING)[:, None] / 2
    return np.concatenate([w, half, half], axis=1).astype(np.float32)


def run_batch(
    sim: env_mod.SimEnv,
    policy,
    task: tasks_mod.Task,
    seeds: list[int],
    *,
    record: bool = False,
    replan_every: int = 1,
    horizon: int | None = None,
    key_seed: int = 0,
    frame_hook=None,
) -> list[EpisodeResult]:
    """Roll out one episode per seed in parallel (one vmapped env each) and judge it.

    record: keep per-frame cameras, state, tactile and instruction (the zarr fields); horizon: control-step
    limit (default the task's); frame_hook(t, cams, sens) is called with the batch's camera images
    {(B,S,S,3)} and sensors each step when given (used to save videos).
    """
    b = len(seeds)
    cfg = sim.config
    eps = [
        tasks_mod.sample_episode(task, s, env_mod.default_overrides(sim.mj_model), sim.ids, sim.mj_model.nq)
        for s in seeds
    ]
    horizon = horizon or task.horizon
    ov, data = sim.reset(
        {k: np.stack([e.overrides[k] for e in eps]) for k in env_mod.OVERRIDE_FIELDS},
        np.stack([e.qpos for e in eps]),
    )
    wrist = np.stack([e.qpos[list(sim.ids.wrist_qpos)] for e in eps]).astype(np.float64)
    opening = np.full(b, scene.MAX_OPENING)
    key = jax.random.PRNGKey(key_seed)
    key, k0 = jax.random.split(key)
    data, sens, priv = sim.step(ov, data, _ctrl(wrist, opening), np.zeros((b, 6), np.float32), k0)
    ft_bias = np.asarray(priv["wrist_ft_raw"])
    # re-read the sensors with the tare applied (one more settle step)
    key, k0 = jax.random.split(key)
    data, sens, priv = sim.step(ov, data, _ctrl(wrist, opening), ft_bias, k0)

    needs_images = bool(getattr(policy, "needs_images", True)) or record or frame_hook is not None
    for i in range(b):
        if hasattr(policy, "reset"):
            policy.reset(i)
    queues: list[list[np.ndarray]] = [[] for _ in range(b)]
    bases = wrist.copy()
    status = ["running"] * b
    reason = [""] * b
    length = [horizon] * b
    accs = [dict() for _ in range(b)]
    rec: list[dict[str, list]] = [dict() for _ in range(b)]
    groups = {n: f"right_tactile_{GROUP_NAMES[n]}" for n in cfg.sensors}

    for t in range(horizon):
        priv_np = jax.tree_util.tree_map(np.asarray, priv)
        sens_np = {k: np.asarray(v) for k, v in sens.items()}
        cams = jax.tree_util.tree_map(np.asarray, sim.render_cameras(ov, data)) if needs_images else None
        if frame_hook is not None:
            frame_hook(t, cams, sens_np)
        target = np.zeros((b, 3))
        for i in range(b):
            if status[i] != "running":
                target[i] = priv_np["wrist_pos"][i]
                continue
            p = _np_priv(priv_np, i)
            st = unified_state(p["wrist_pos"], float(p["opening"]))
            if record:
                r = rec[i]
                r.setdefault("state", []).append(st)
                for cam in env_mod.CAMERA_NAMES:
                    r.setdefault(cam, []).append(cams[cam][i])
                for n in cfg.sensors:
                    r.setdefault(n, []).append(sens_np[n][i])
            if not queues[i]:
                obs = {
                    "state": st,
                    "prompt": eps[i].instruction,
                    "env_index": i,
                    "privileged": p,
                    "episode_info": eps[i].info,
                }
                if cams is not None:
                    for cam in env_mod.CAMERA_NAMES:
                        obs[f"images/{cam}"] = cams[cam][i]
                for n in cfg.sensors:
                    g = groups[n]
                    obs[f"tactile/{g}"] = sens_np[n][i]
                    obs[f"tactile_area/{g}"] = np.array(tactile.sensor_areas(n), np.int32)
                    obs[f"tactile_sensor/{g}"] = n
                    obs[f"tactile_type/{g}"] = tactile.SENSOR_TYPES[n]
                acts = np.asarray(policy.infer(obs)["actions"], np.float64)
                if acts.ndim != 2 or acts.shape[1] != unified.ACTION_DIM or acts.shape[0] < 1:
                    raise ValueError(
                        f"run_batch: policy returned actions of shape {acts.shape}, expected (H, {unified.ACTION_DIM})"
                    )
                if not np.all(np.isfinite(acts)):
                    raise ValueError(f"run_batch: policy returned non-finite actions (env {i}, step {t})")
                queues[i] = list(acts[: max(1, min(replan_every, len(acts)))])
                bases[i] = p["wrist_pos"]
            a = queues[i].pop(0)
            target[i] = bases[i] + a[WRIST_DIMS]
            opening[i] = a[GRIPPER_DIM]
        key, k = jax.random.split(key)
        data, sens, priv = sim.step(ov, data, _ctrl(target, opening), ft_bias, k)
        priv_np = jax.tree_util.tree_map(np.asarray, priv)
        for i in range(b):
            if status[i] != "running":
                continue
            s, why = task.check(eps[i].info, _np_priv(priv_np, i), accs[i])
            reason[i] = why
            if s != "running":
                status[i] = s
                length[i] = t + 1
        if all(s != "running" for s in status):
            break

    out = []
    for i, e in enumerate(eps):
        frames = None
        if record:
            frames = {k: np.stack(v) for k, v in rec[i].items()}
        out.append(
            EpisodeResult(
                e.seed,
                status[i] == "success",
                "" if status[i] == "success" else reason[i],
                length[i],
                e.instruction,
                frames,
            )
        )
    return out


def summarize(task: str, sensors: tuple[str, ...], results: list[EpisodeResult], policy_name: str) -> dict:
    """Success rate with a 95 % Wilson interval, mean length and failure-reason counts."""
    n = len(results)
    k = sum(r.success for r in results)
    lo, hi = wilson_interval(k, n)
    reasons: dict[str, int] = {}
    for r in results:
        if not r.success:
            reasons[r.reason] = reasons.get(r.reason, 0) + 1
    return {
        "task": task,
        "sensor": ",".join(sensors),
        "policy": policy_name,
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "ci95": [lo, hi],
        "mean_length": float(np.mean([r.length for r in results])) if n else 0.0,
        "failure_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
    }
