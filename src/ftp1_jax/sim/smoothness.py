"""Smoothness of executed chunks: jumps of the commanded set-points at chunk boundaries, and the jerk.

Inputs are the ``EpisodeResult.commands`` (T, 4) (commanded wrist x/y/z in metres, gripper opening in metres, one
row per control step) and ``switches`` (the control steps whose command was the first row of a new chunk) that
``rollout.run_batch(..., execution=...)`` records.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ftp1_jax.sim import scene


def boundary_steps(commands: np.ndarray, switches: Sequence[int]) -> np.ndarray:
    """Control steps t >= 1 (within ``commands``) where a chunk other than the first took over. Returns int (K,)."""
    t = np.asarray([s for s in list(switches)[1:] if 1 <= s < len(commands)], np.int64)
    return t


def episode_smoothness(commands: np.ndarray, switches: Sequence[int], dt: float = scene.CONTROL_DT) -> dict:
    """Per-episode sums for ``smoothness``: commands (T, 4), switches (steps) -> dict of sums and counts.

    wrist jump at boundary t: ||w_t - w_{t-1}|| (m); gripper jump: |g_t - g_{t-1}| (m); the other steps' wrist
    step ||w_t - w_{t-1}|| for reference; jerk: ||w_t - 3 w_{t-1} + 3 w_{t-2} - w_{t-3}|| / dt³ (m/s³) over
    every step t >= 3.
    """
    c = np.asarray(commands, np.float64)
    if c.ndim != 2 or c.shape[1] != 4:
        raise ValueError(f"episode_smoothness: commands must have shape (T, 4), found {c.shape}")
    out = {"boundaries": 0, "wrist_jump": 0.0, "gripper_jump": 0.0, "steps": 0, "wrist_step": 0.0}
    out |= {"jerk_n": 0, "jerk": 0.0}
    if len(c) < 2:
        return out
    d = np.diff(c, axis=0)  # d[t - 1] = c[t] - c[t - 1]
    wrist = np.linalg.norm(d[:, :3], axis=1)
    grip = np.abs(d[:, 3])
    b = boundary_steps(c, switches)
    inner = np.ones(len(d), bool)
    inner[b - 1] = False
    out |= {
        "boundaries": len(b),
        "wrist_jump": float(wrist[b - 1].sum()),
        "gripper_jump": float(grip[b - 1].sum()),
    }
    out |= {"steps": int(inner.sum()), "wrist_step": float(wrist[inner].sum())}
    if len(c) >= 4:
        j = np.linalg.norm(np.diff(c[:, :3], n=3, axis=0), axis=1) / dt**3
        out |= {"jerk_n": len(j), "jerk": float(j.sum())}
    return out


def smoothness(results: Sequence, dt: float = scene.CONTROL_DT) -> dict:
    """Smoothness of a set of ``EpisodeResult`` with recorded commands (pooled over episodes).

    Returns ``boundary_wrist_jump_mm`` (mean wrist jump at chunk boundaries), ``boundary_gripper_jump_mm``,
    ``interior_wrist_step_mm`` (mean wrist step at the other steps: the motion itself), ``jerk_m_s3`` (mean jerk
    magnitude of the commanded wrist), ``boundaries`` (count) and ``hold_steps_per_episode``.
    """
    missing = [i for i, r in enumerate(results) if r.commands is None]
    if missing:
        raise ValueError(
            f"smoothness: episodes {missing[:5]} have no recorded commands (run_batch(..., execution=...))"
        )
    tot: dict[str, float] = {}
    for r in results:
        for k, v in episode_smoothness(r.commands, r.switches, dt).items():
            tot[k] = tot.get(k, 0) + v
    n = max(len(results), 1)
    nb = max(tot.get("boundaries", 0), 1)
    return {
        "boundaries": int(tot.get("boundaries", 0)),
        "boundary_wrist_jump_mm": 1e3 * tot.get("wrist_jump", 0.0) / nb,
        "boundary_gripper_jump_mm": 1e3 * tot.get("gripper_jump", 0.0) / nb,
        "interior_wrist_step_mm": 1e3 * tot.get("wrist_step", 0.0) / max(tot.get("steps", 0), 1),
        "jerk_m_s3": tot.get("jerk", 0.0) / max(tot.get("jerk_n", 0), 1),
        "hold_steps_per_episode": sum(r.hold_steps for r in results) / n,
    }
