"""Python entry points of the sim benchmark: ``generate`` (FTP-1-contract zarr episodes), ``evaluate``
(closed-loop success rate) and ``load_checkpoint_policy`` (the trained-policy hook)."""

from __future__ import annotations

import pathlib
import time

import numpy as np

from ftp1_jax.embodiment import unified
from ftp1_jax.serving.builtin_policies import RandomPolicy
from ftp1_jax.sim import env as env_mod
from ftp1_jax.sim import rollout
from ftp1_jax.sim import scene
from ftp1_jax.sim import smoothness as smooth_mod
from ftp1_jax.sim import tactile
from ftp1_jax.sim import tasks as tasks_mod

DEFAULT_SENSORS = ("SimGelSight", "SimWristFT")
INSTRUCTION_WIDTH = 100
TAIL_STEPS = 10  # control steps (0.4 s) recorded past a demonstration's success step


def parse_sensors(sensor: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """``"A,B"`` or a sequence -> validated tuple of sim sensor names."""
    names = (
        tuple(s.strip() for s in sensor.split(",") if s.strip()) if isinstance(sensor, str) else tuple(sensor)
    )
    return tactile.check_sensor_names(names, "sensor")


def make_env(
    sensors,
    tactile_size: int = 32,
    camera_size: int = 64,
    calibration: dict | None = None,
    backend: str = "auto",
) -> env_mod.SimEnv:
    """A SimEnv for the given sensors and image sizes (calibration overrides as in ``tactile``; ``backend`` as
    ``EnvConfig.backend``: "auto", "mujoco" or "mjx")."""
    calib = tactile.calibration_from_dict(calibration)
    return env_mod.SimEnv(
        env_mod.EnvConfig(parse_sensors(sensors), tactile_size, camera_size, tuple(calib.items()), backend)
    )


def _batches(seeds: list[int], batch_size: int) -> list[tuple[list[int], int]]:
    """Split seeds into batches of exactly ``batch_size`` (the last padded with extra seeds, so one compiled
    shape serves all); returns (seeds, number of real ones)."""
    out = []
    for i in range(0, len(seeds), batch_size):
        chunk = seeds[i : i + batch_size]
        real = len(chunk)
        pad = [seeds[-1] + 10_000_000 + j for j in range(batch_size - real)]
        out.append((chunk + pad, real))
    return out


def episode_to_zarr(
    frames: dict[str, np.ndarray], instruction: str, sensors: tuple[str, ...]
) -> dict[str, np.ndarray]:
    """Recorded frames of one episode -> the FTP-1 zarr contract dict (time-major arrays, T frames)."""
    state = frames["state"]
    t = state.shape[0]
    wrist = state[:, rollout.ARM_JOINT_DIMS].astype(np.float32)
    out: dict[str, np.ndarray] = {
        "timestamps": np.arange(t, dtype=np.float64) * scene.CONTROL_DT,
        "camera_main_rgb": frames["camera_main_rgb"],
        "right_wrist_camera_rgb": frames["right_wrist_camera_rgb"],
        "right_wrist_pose": np.concatenate([wrist, np.zeros((t, 3), np.float32)], axis=1),
        "right_arm_joints": wrist,
        "right_hand_joints": state[:, rollout.GRIPPER_DIM : rollout.GRIPPER_DIM + 1].astype(np.float32),
        "right_hand_joints_idx": np.full((t, 1), unified.GRIPPER_HAND_SLOT, np.int64),
        "sub_task_instruction": np.array(
            [instruction.ljust(INSTRUCTION_WIDTH)] * t, dtype=f"<U{INSTRUCTION_WIDTH}"
        ),
    }
    for name in sensors:
        g = rollout.GROUP_NAMES[name]
        areas = tactile.sensor_areas(name)
        out[f"right_tactile_data_{g}"] = frames[name]
        out[f"right_tactile_area_{g}"] = np.tile(np.array(areas, np.int64), (t, 1))
        out[f"right_tactile_sensor_{g}"] = np.array([name] * t)
        out[f"right_tactile_type_{g}"] = np.array([tactile.sensor_type(name)] * t)
    return out


def generate(
    task: str,
    sensor="SimGelSight,SimWristFT",
    episodes: int = 4,
    out_dir: str | pathlib.Path = "data/sim",
    seed: int = 0,
    image_size: int = 64,
    tactile_size: int = 32,
    batch_size: int = 8,
    image_codec: str = "none",
    only_successes: bool = True,
    calibration: dict | None = None,
    sim: env_mod.SimEnv | None = None,
    tail_steps: int = TAIL_STEPS,
    store_name: str | None = None,
) -> dict:
    """Roll out the scripted expert and write ``episodes`` successful episodes to ``out_dir/<task>.zarr``
    (``out_dir/<store_name>`` when given: shards of one domain written by parallel processes, each with its own
    seed range, are separate ``*.zarr`` stores of one domain folder).

    Seeds run from ``seed`` upwards in batches of exactly ``batch_size`` envs (one compiled shape); failed
    expert episodes are skipped when ``only_successes``. A successful episode is recorded for ``tail_steps``
    control steps past its success step (``rollout.run_batch``), so the demonstrations show the task carried
    through rather than stopping at the success threshold. Returns a
    summary dict (path, episodes written, frames, expert success rate, seconds).
    """
    from ftp1_jax.data.zarr_io import ZarrEpisodeWriter

    t0 = time.time()
    tk = tasks_mod.get_task(task)
    sensors = parse_sensors(sensor)
    if episodes < 1:
        raise ValueError(f"generate: episodes must be >= 1, found {episodes}")
    sim = sim or make_env(sensors, tactile_size, image_size, calibration)
    missing = [n for n in sensors if n not in sim.config.sensors]
    if missing:
        raise ValueError(
            f"generate: the env does not compute sensor(s) {missing}; it has {list(sim.config.sensors)}"
        )
    store_name = store_name or f"{task}.zarr"
    if not store_name.endswith(".zarr") or "/" in store_name:
        raise ValueError(f"generate: store_name must be a file name ending in .zarr, found {store_name!r}")
    path = pathlib.Path(out_dir) / store_name
    writer = ZarrEpisodeWriter(path, image_codec=image_codec)
    written, frames, tried, ok = 0, 0, 0, 0
    next_seed = seed
    while written < episodes:
        if tried > 3 * episodes + 2 * batch_size:
            raise RuntimeError(
                f"generate: expert for {task} succeeded {ok}/{tried} times; cannot fill {episodes} episodes"
            )
        need = episodes - written
        seeds = list(range(next_seed, next_seed + batch_size))
        next_seed += batch_size
        res = rollout.run_batch(
            sim, rollout.ExpertPolicy(task), tk, seeds, record=True, tail_steps=tail_steps
        )
        for r in res[: max(need, 0) if not only_successes else batch_size]:
            tried += 1
            ok += r.success
            if written >= episodes or (only_successes and not r.success):
                continue
            writer.add_episode(episode_to_zarr(r.frames, r.instruction, sensors))
            written += 1
            frames += len(r.frames["state"])
    writer.close()
    return {
        "task": task,
        "sensor": ",".join(sensors),
        "path": str(path),
        "episodes": written,
        "frames": frames,
        "expert_success_rate": ok / max(tried, 1),
        "seconds": time.time() - t0,
    }


def load_checkpoint_policy(checkpoint_dir: str | pathlib.Path, task: str, sensor):
    """THE HOOK for trained policies: build a policy from a training checkpoint for closed-loop eval.

    Uses ``ftp1_jax.policies.policy.create_trained_policy(checkpoint_dir, domain="Sim_<task>", robot="sim")``
    (the sim robot layout, ``configs/robots/sim.toml``); the returned object must have
    ``infer(obs) -> {"actions": (H, 120)}``. When it exposes ``action_dim`` or ``tactile_sensors``, they are
    checked against the sim (120 and the requested sensor names).
    """
    try:
        from ftp1_jax.policies.policy import create_trained_policy
    except ImportError as e:
        raise RuntimeError(
            "load_checkpoint_policy: ftp1_jax.policies.policy.create_trained_policy could not be imported "
            f"({e}); use --policy expert or --policy random"
        ) from e
    path = pathlib.Path(checkpoint_dir)
    if not path.exists():
        raise FileNotFoundError(f"load_checkpoint_policy: checkpoint directory {path} does not exist")
    policy = create_trained_policy(path, domain=f"Sim_{task}", robot="sim")
    check_policy_compatible(policy, parse_sensors(sensor), where=str(path))
    return policy


def check_policy_compatible(policy, sensors: tuple[str, ...], where: str) -> None:
    """Raise ValueError if the policy's declared action dim or tactile sensors do not fit the sim. A policy that
    declares no tactile sensor at all (a pi05 model) takes no touch and fits any sensor set."""
    dim = getattr(policy, "action_dim", None)
    if dim is not None and int(dim) != unified.ACTION_DIM:
        raise ValueError(f"{where}: policy action dim is {dim}, the sim needs {unified.ACTION_DIM}")
    known = getattr(policy, "tactile_sensors", None)
    if known:
        missing = [s for s in sensors if s not in set(known)]
        if missing:
            raise ValueError(
                f"{where}: policy was not trained with sim sensor(s) {missing}; it knows {sorted(known)}"
            )


def random_policy(seed: int = 0) -> RandomPolicy:
    """The sim's random baseline (docs/sim.md): 8-row chunks of uniform +-3 cm right-wrist offsets and uniform
    gripper openings in [0, scene.MAX_OPENING], from its own generator seeded with ``seed``."""
    return RandomPolicy(
        noise="uniform", scale=0.03, opening_range=(0.0, scene.MAX_OPENING), action_horizon=8, seed=seed
    )


def make_policy(policy: str, task: str, sensor, checkpoint: str | None = None, seed: int = 0):
    """``"expert"``, ``"expert_notouch"`` (the touch ablation), ``"random"`` or a checkpoint directory -> a
    policy object."""
    if checkpoint:
        return load_checkpoint_policy(checkpoint, task, sensor)
    if policy == "expert":
        return rollout.ExpertPolicy(task)
    if policy == "expert_notouch":
        return rollout.ExpertPolicy(task, reactive=False)
    if policy == "random":
        return random_policy(seed)
    raise ValueError(f"unknown policy {policy!r}; expected 'expert', 'random' or a --checkpoint directory")


def evaluate(
    policy,
    task: str,
    sensor="SimGelSight,SimWristFT",
    episodes: int = 4,
    seed: int = 1_000_000,
    image_size: int = 64,
    tactile_size: int = 32,
    batch_size: int = 8,
    replan_every: int = 8,
    horizon: int | None = None,
    sim: env_mod.SimEnv | None = None,
    frame_hook=None,
    policy_name: str | None = None,
    calibration: dict | None = None,
    execution: rollout.Execution | None = None,
) -> dict:
    """Closed-loop success rate of ``policy`` (an object, or "expert"/"random") on ``episodes`` seeded
    episodes (seeds ``seed..seed+episodes-1``), ``batch_size`` envs at a time (the last batch is padded, so one
    compiled shape serves every call with that batch size). Returns the summary
    dict of :func:`rollout.summarize` plus ``seconds`` and ``env_steps_per_s``. ``execution``: an inference delay
    and execution mode (``rollout.Execution``, docs/realtime.md); then the summary also holds ``execution`` and
    the ``smoothness`` of the commanded set-points (``sim.smoothness.smoothness``)."""
    t0 = time.time()
    tk = tasks_mod.get_task(task)
    sensors = parse_sensors(sensor)
    name = policy_name or (policy if isinstance(policy, str) else type(policy).__name__)
    if isinstance(policy, str):
        policy = make_policy(policy, task, sensors, seed=seed)
    if isinstance(policy, rollout.ExpertPolicy):
        replan_every = 1
    check_policy_compatible(policy, sensors, where="evaluate")
    sim = sim or make_env(sensors, tactile_size, image_size, calibration)
    results = []
    steps = 0
    hook = frame_hook
    for seeds, real in _batches(list(range(seed, seed + episodes)), batch_size):
        res = rollout.run_batch(
            sim,
            policy,
            tk,
            seeds,
            replan_every=replan_every,
            horizon=horizon,
            frame_hook=hook,
            execution=execution,
        )
        hook = None  # only the first batch feeds the video
        results += res[:real]
        steps += sum(r.length for r in res[:real])
    out = rollout.summarize(task, sensors, results, name)
    if execution is not None:
        out["execution"] = {"mode": execution.mode, "delay": execution.delay, "replan_every": replan_every}
        out["smoothness"] = smooth_mod.smoothness(results)
    dt = time.time() - t0
    out["seconds"] = dt
    out["env_steps_per_s"] = steps / dt
    return out
