"""Closed-loop batched rollouts: the one harness behind evaluation (expert, random, trained policies) and
data generation.

Policy interface: any object with ``infer(obs: dict) -> {"actions": np.ndarray (H, 120)}``. The observation
of one environment holds

- ``images/camera_main_rgb``, ``images/right_wrist_camera_rgb``: (S, S, 3) uint8 (only if the policy asks
  for images: attribute ``needs_images`` true, the default when absent);
- ``state``: the 120-D unified state the data pipeline builds from the written episode (wrist pose relative to
  itself = identity 6D, wrist x/y/z as 3 "arm joints" in dims 9..11, gripper opening in dim 44). These are the
  controller's **set-points** (the last commanded wrist position and gripper opening), not the measured values:
  under load a position-controlled finger stops at the object while its command is millimetres tighter (that
  gap is the grip force), so a policy trained on measured openings would command a grasp with no force;
- ``tactile/<key>`` (N, *shape), ``tactile_area/<key>`` (N,) int32, ``tactile_sensor/<key>``,
  ``tactile_type/<key>`` for each configured sensor, keys ``right_tactile_<group>`` as the loader names them
  (none for a policy whose ``tactile_sensors`` is empty: a model without touch);
- ``prompt``: the task instruction; ``env_index``, ``privileged`` (true state, for scripted experts only).

Action execution (world frame; the gripper has a fixed orientation equal to the world's, so the FTP-1
relative wrist pose reduces to a world-frame offset): row k of a chunk queried at wrist set-point p moves the
wrist to ``p + a_k[0:3]``; the gripper opening is ``a_k[44]`` (absolute, metres). Rotation dims 3..8 and all
other dims are ignored. A policy's chunk is executed for ``replan_every`` rows before the next query. A policy
whose chunks start at the present (``chunk_starts_at_present`` true, as every FTP-1 policy: row 0 of a chunk is
the current state, the training data's "actions are future states") has row 0 dropped: its row k is executed
at control step k - 1 after the query, so recorded set-points replay exactly.

A policy with ``infer_batch(list[obs]) -> list[{"actions": ...}]`` is queried once per control step for all
environments that need a new chunk (padded to the batch size, so one compiled shape serves the run);
otherwise ``infer`` is called per environment.

Inference delay (``execution=Execution(mode, delay)``, docs/realtime.md): each environment's chunks go through a
client-side ``serving.realtime_broker.RealtimeChunkBroker``; a reply is applied ``delay`` control steps after its
query while the environment keeps executing the current chunk (``"naive"``, ``"rtc"``) or holds its set-point
(``"sync"``). In ``"rtc"`` mode the query carries the rest of the current chunk, re-expressed relative to the
wrist set-point of the new query, as ``infer_batch(..., prev_actions=, delays=)``. Each episode then records its
commanded set-points and the steps where a new chunk took over (``EpisodeResult.commands`` / ``switches``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from ftp1_jax.embodiment import unified
from ftp1_jax.policies.robots import get_robot_layout
from ftp1_jax.serving.realtime_broker import MODES as EXECUTION_MODES
from ftp1_jax.serving.realtime_broker import RealtimeChunkBroker
from ftp1_jax.sim import env as env_mod
from ftp1_jax.sim import experts
from ftp1_jax.sim import scene
from ftp1_jax.sim import tactile
from ftp1_jax.sim import tasks as tasks_mod

GRIPPER_DIM = unified.arm_slice("right", unified.HAND).start + unified.GRIPPER_HAND_SLOT  # 44
WRIST_DIMS = slice(0, 3)
ARM_JOINT_DIMS = slice(9, 12)
IDENTITY_9D = np.array([0, 0, 0, 1, 0, 0, 0, 1, 0], np.float64)
# {sim sensor: group} of the sim robot layout's right_tactile_<group> (configs/robots/sim.toml)
GROUP_NAMES = {
    g.sensor.sensor: g.name.removeprefix("right_tactile_") for g in get_robot_layout("sim").tactile or ()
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
        return {"actions": action_row(np.asarray(obs["state"])[ARM_JOINT_DIMS], tgt, op)[None]}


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
    # with an ``Execution``: (T, 4) commanded wrist x/y/z and opening per control step, the steps at which a new
    # chunk's first row was commanded, and the steps with nothing to command (held set-point)
    commands: np.ndarray | None = None
    switches: tuple[int, ...] = ()
    hold_steps: int = 0


@dataclasses.dataclass(frozen=True)
class Execution:
    """How chunks execute under an inference delay: ``mode`` in ``"sync"``, ``"naive"``, ``"rtc"``
    (``serving.realtime_broker``) and ``delay`` in control steps."""

    mode: str = "sync"
    delay: int = 0

    def __post_init__(self) -> None:
        if self.mode not in EXECUTION_MODES:
            raise ValueError(f"Execution: mode must be one of {EXECUTION_MODES}, found {self.mode!r}")
        if isinstance(self.delay, bool) or not isinstance(self.delay, int) or self.delay < 0:
            raise ValueError(f"Execution: delay must be an int >= 0 (control steps), found {self.delay!r}")


def _np_priv(priv: dict, i: int) -> dict:
    return {k: v[i] for k, v in priv.items()}


def _setpoint(wrist_target: np.ndarray, opening: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Commanded (B,3) wrist targets and (B,) openings clipped to the actuator ranges: the set-points."""
    return np.clip(wrist_target, *WRIST_RANGE), np.clip(opening, 0.0, scene.MAX_OPENING)


def _ctrl(wrist: np.ndarray, opening: np.ndarray) -> np.ndarray:
    """(B,5) float32 actuator controls for clipped set-points: wrist x/y/z, then each finger's half-opening."""
    half = opening[:, None] / 2
    return np.concatenate([wrist, half, half], axis=1).astype(np.float32)


def _observation(
    st: np.ndarray, ep, i: int, p: dict, cams, sens_np: dict, sensors, groups: dict[str, str]
) -> dict:
    """The policy observation of env ``i`` (module docstring)."""
    obs = {"state": st, "prompt": ep.instruction, "env_index": i, "privileged": p, "episode_info": ep.info}
    if cams is not None:
        for cam in env_mod.CAMERA_NAMES:
            obs[f"images/{cam}"] = cams[cam][i]
    for n in sensors:
        g = groups[n]
        obs[f"tactile/{g}"] = sens_np[n][i]
        obs[f"tactile_area/{g}"] = np.array(tactile.sensor_areas(n), np.int32)
        obs[f"tactile_sensor/{g}"] = n
        obs[f"tactile_type/{g}"] = tactile.sensor_type(n)
    return obs


def _query(
    policy, observations: list[dict], batch: int, prev: list | None = None, delays: list[int] | None = None
) -> list[np.ndarray]:
    """Chunks (H,120) for the observations: one ``infer_batch`` call (padded to ``batch`` with copies of the
    first observation) when the policy has it, else one ``infer`` per observation. ``prev`` / ``delays``: the
    real-time-chunking arguments per observation (``Policy.infer_batch``), or None."""
    kw = {}
    if hasattr(policy, "infer_batch"):
        pad = batch - len(observations)
        if prev is not None:
            kw = {"prev_actions": list(prev) + [None] * pad, "delays": list(delays) + [0] * pad}
        outs = policy.infer_batch(observations + [observations[0]] * pad, **kw)[: len(observations)]
    elif prev is not None:
        outs = [
            policy.infer(o) if pa is None else policy.infer(o, prev_actions=pa, delay=d)
            for o, pa, d in zip(observations, prev, delays)
        ]
    else:
        outs = [policy.infer(o) for o in observations]
    return [np.asarray(o["actions"], np.float64) for o in outs]


def _rebase(rows: np.ndarray, old_base: np.ndarray, new_base: np.ndarray) -> np.ndarray:
    """Chunk rows (n, 120) relative to the wrist set-point ``old_base`` -> relative to ``new_base`` (same
    targets)."""
    out = np.array(rows, np.float64)
    out[:, WRIST_DIMS] += old_base - new_base
    return out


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
    tail_steps: int = 0,
    execution: Execution | None = None,
) -> list[EpisodeResult]:
    """Roll out one episode per seed in parallel (one vmapped env each) and judge it.

    record: keep per-frame cameras, state, tactile and instruction (the zarr fields); horizon: control-step
    limit (default the task's); frame_hook(t, cams, sens) is called with the batch's camera images
    {(B,S,S,3)} and sensors each step when given (used to save videos); tail_steps: control steps a successful
    episode keeps running (and recording) after its success step, within ``horizon``. Demonstrations need
    that tail: an episode cut at its first success frame teaches a policy to stop exactly at the success
    threshold (the last command, which crosses it, is never a recorded state). ``length`` stays the success
    step. execution: the inference delay and the execution mode (module docstring); None: the synchronous
    harness (a chunk is computed at no cost in control steps).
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
    wrist, opening = _setpoint(
        np.stack([e.qpos[list(sim.ids.wrist_qpos)] for e in eps]).astype(np.float64),
        np.full(b, scene.MAX_OPENING),
    )
    key = jax.random.PRNGKey(key_seed)
    key, k0 = jax.random.split(key)
    data, sens, priv = sim.step(ov, data, _ctrl(wrist, opening), np.zeros((b, 6), np.float32), k0)
    ft_bias = np.asarray(priv["wrist_ft_raw"])
    # re-read the sensors with the tare applied (one more settle step)
    key, k0 = jax.random.split(key)
    data, sens, priv = sim.step(ov, data, _ctrl(wrist, opening), ft_bias, k0)

    needs_images = bool(getattr(policy, "needs_images", True)) or record or frame_hook is not None
    skip = 1 if getattr(policy, "chunk_starts_at_present", False) else 0
    for i in range(b):
        if hasattr(policy, "reset"):
            policy.reset(i)
    queues: list[list[np.ndarray]] = [[] for _ in range(b)]
    brokers = None
    if execution is not None:
        brokers = [
            RealtimeChunkBroker(execute=replan_every, delay=execution.delay, mode=execution.mode, skip=skip)
            for _ in range(b)
        ]
    commands: list[list[np.ndarray]] = [[] for _ in range(b)]
    bases = wrist.copy()
    status = ["running"] * b
    tail = [tail_steps] * b
    reason = [""] * b
    length = [horizon] * b
    accs = [dict() for _ in range(b)]
    rec: list[dict[str, list]] = [dict() for _ in range(b)]
    groups = {n: f"right_tactile_{GROUP_NAMES[n]}" for n in cfg.sensors}
    # A policy that declares no tactile sensor (a pi05 model) takes no touch: its observations carry none.
    declared = getattr(policy, "tactile_sensors", None)
    observed = () if declared is not None and len(declared) == 0 else cfg.sensors

    for t in range(horizon):
        priv_np = jax.tree_util.tree_map(np.asarray, priv)
        sens_np = {k: np.asarray(v) for k, v in sens.items()}
        states = [unified_state(wrist[i], float(opening[i])) for i in range(b)]
        active = [status[i] == "running" or (status[i] == "success" and tail[i] > 0) for i in range(b)]
        if brokers is None:
            asking = [i for i in range(b) if active[i] and not queues[i]]
        else:
            requests = {i: brokers[i].poll() for i in range(b) if active[i]}
            asking = [i for i, r in requests.items() if r is not None]
        # cameras only on the steps that use them: a query, a recorded frame or a video frame
        render = needs_images and (bool(asking) or record or frame_hook is not None)
        cams = jax.tree_util.tree_map(np.asarray, sim.render_cameras(ov, data)) if render else None
        if frame_hook is not None:
            frame_hook(t, cams, sens_np)
        if asking:
            prev = delays = None
            if brokers is not None and execution.mode == "rtc":
                reqs = [requests[i] for i in asking]
                prev = [
                    None if r.prev_actions is None else _rebase(r.prev_actions, r.prev_frame, wrist[i])
                    for i, r in zip(asking, reqs)
                ]
                delays = [r.delay for r in reqs]
            chunks = _query(
                policy,
                [
                    _observation(states[i], eps[i], i, _np_priv(priv_np, i), cams, sens_np, observed, groups)
                    for i in asking
                ],
                b,
                prev,
                delays,
            )
            for i, acts in zip(asking, chunks):
                if acts.ndim != 2 or acts.shape[1] != unified.ACTION_DIM or acts.shape[0] < 1 + skip:
                    raise ValueError(
                        f"run_batch: policy returned actions of shape {acts.shape}, expected "
                        f"(H >= {1 + skip}, {unified.ACTION_DIM})"
                    )
                if not np.all(np.isfinite(acts)):
                    raise ValueError(f"run_batch: policy returned non-finite actions (env {i}, step {t})")
                if brokers is not None:
                    brokers[i].deliver(acts, wrist[i].copy())
                    continue
                acts = acts[skip:]
                queues[i] = list(acts[: max(1, min(replan_every, len(acts)))])
                bases[i] = wrist[i]
        target, new_open = wrist.copy(), opening.copy()
        for i in range(b):
            if not active[i]:
                continue
            if record:
                r = rec[i]
                r.setdefault("state", []).append(states[i])
                for cam in env_mod.CAMERA_NAMES:
                    r.setdefault(cam, []).append(cams[cam][i])
                for n in cfg.sensors:
                    r.setdefault(n, []).append(sens_np[n][i])
            if brokers is None:
                a = queues[i].pop(0)
                target[i] = bases[i] + a[WRIST_DIMS]
                new_open[i] = a[GRIPPER_DIM]
                continue
            row = brokers[i].act()
            if row is not None:  # else hold the set-point
                target[i] = row[1] + row[0][WRIST_DIMS]
                new_open[i] = row[0][GRIPPER_DIM]
        wrist, opening = _setpoint(target, new_open)
        if brokers is not None:
            for i in range(b):
                if active[i]:
                    commands[i].append(np.concatenate([wrist[i], opening[i : i + 1]]))
        key, k = jax.random.split(key)
        data, sens, priv = sim.step(ov, data, _ctrl(wrist, opening), ft_bias, k)
        priv_np = jax.tree_util.tree_map(np.asarray, priv)
        for i in range(b):
            if status[i] == "success" and active[i]:
                tail[i] -= 1
            if status[i] != "running":
                continue
            st, why = task.check(eps[i].info, _np_priv(priv_np, i), accs[i])
            reason[i] = why
            if st != "running":
                status[i] = st
                length[i] = t + 1
        if not any(s == "running" or (s == "success" and n > 0) for s, n in zip(status, tail)):
            break

    out = []
    for i, e in enumerate(eps):
        frames = None
        if record:
            frames = {k: np.stack(v) for k, v in rec[i].items()}
        extra = {}
        if brokers is not None:
            extra = {
                "commands": np.stack(commands[i]) if commands[i] else np.zeros((0, 4)),
                "switches": tuple(brokers[i].switches),
                "hold_steps": brokers[i].hold_steps,
            }
        out.append(
            EpisodeResult(
                e.seed,
                status[i] == "success",
                "" if status[i] == "success" else reason[i],
                length[i],
                e.instruction,
                frames,
                **extra,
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
