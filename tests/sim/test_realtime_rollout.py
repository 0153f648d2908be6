"""The sim harness under an inference delay (rollout.run_batch(execution=...)) and the smoothness measure."""

from __future__ import annotations

import numpy as np
import pytest

from ftp1_jax.sim import api
from ftp1_jax.sim import rollout
from ftp1_jax.sim import smoothness
from ftp1_jax.sim import tasks

H, S = 16, 8  # chunk rows (row 0: the present), rows executed per chunk


class _Ramp:
    """Chunks that start at the present and move the wrist +1 mm in x per row, each chunk with its own z offset
    (query j: +j mm), so a switch between chunks is visible in z; records the RTC arguments it gets."""

    needs_images = False
    chunk_starts_at_present = True

    def __init__(self):
        self.calls = 0
        self.prev: list[tuple[np.ndarray | None, int]] = []

    def infer(self, obs: dict, *, prev_actions=None, delay: int = 0) -> dict:
        a = np.zeros((H, 120))
        a[:, 0] = 1e-3 * np.arange(H)
        a[:, 2] = 1e-3 * self.calls
        a[:, rollout.GRIPPER_DIM] = 0.08
        self.calls += 1
        self.prev.append((None if prev_actions is None else np.array(prev_actions), delay))
        return {"actions": a}


@pytest.fixture(scope="module")
def sim():
    return api.make_env(("SimWristFT",), tactile_size=16, camera_size=32)


def _run(sim, mode, delay, steps=40):
    policy = _Ramp()
    (res,) = rollout.run_batch(
        sim,
        policy,
        tasks.get_task("lift_can"),
        [5],
        replan_every=S,
        horizon=steps,
        execution=rollout.Execution(mode, delay),
    )
    return res, policy


def test_zero_delay_equals_the_synchronous_harness(sim):
    (plain,) = rollout.run_batch(sim, _Ramp(), tasks.get_task("lift_can"), [5], replan_every=S, horizon=40)
    res, _ = _run(sim, "sync", 0)
    assert (res.success, res.reason, res.length) == (plain.success, plain.reason, plain.length)
    assert res.switches == (0, 8, 16, 24, 32) and res.hold_steps == 0
    x = res.commands[:, 0]
    np.testing.assert_allclose(np.diff(x), 1e-3, atol=1e-9)  # the ramp carries on across boundaries


def test_naive_switches_at_the_arrival_step_and_sync_waits(sim):
    d = 4
    res, _ = _run(sim, "naive", d)
    assert res.switches == (4, 12, 20, 28, 36) and res.hold_steps == d
    z = res.commands[:, 2]
    z0 = z[0]
    # chunk j adds j mm in z to the set-point of its query (chunk j - 1's): the jump happens exactly at the
    # switch steps
    for j, t in enumerate(res.switches):
        end = res.switches[j + 1] if j + 1 < len(res.switches) else len(z)
        np.testing.assert_allclose(z[t:end], z0 + 1e-3 * j * (j + 1) / 2, atol=1e-9)
    # x keeps the ramp: the new chunk's rows are aligned in time with its query (row d + 1 at the switch)
    np.testing.assert_allclose(np.diff(res.commands[d:, 0]), 1e-3, atol=1e-9)
    sync, _ = _run(sim, "sync", d)
    assert sync.switches == (4, 16, 28) and sync.hold_steps == 4 * d  # waits d steps per query


def test_rtc_sends_the_rest_of_the_chunk_relative_to_the_new_query(sim):
    d = 2
    res, policy = _run(sim, "rtc", d)
    assert res.switches == (2, 10, 18, 26, 34)
    assert policy.prev[0] == (None, 0)
    prev, delay = policy.prev[1]
    # query 1 at step 8, 6 steps into chunk 0 (started at step 2): rows 6.. of chunk 0 in the new frame, whose
    # base is chunk 0's target at step 8 (its row 6: +6 mm in x), so prev's x starts at 0 and rises 1 mm a row
    assert delay == d and prev.shape == (H - 6, 120)
    np.testing.assert_allclose(prev[:, 0], 1e-3 * np.arange(H - 6), atol=1e-9)
    np.testing.assert_allclose(prev[:, 2], 0.0, atol=1e-9)  # chunk 0's z, same z base


def test_smoothness_measures_jumps_at_boundaries_and_jerk():
    c = np.zeros((10, 4))
    c[:, 0] = 1e-3 * np.arange(10)  # 1 mm a step
    c[5:, 1] = 3e-3  # a 3 mm jump in y at step 5
    c[5:, 3] = 2e-3  # and 2 mm in the gripper
    r = rollout.EpisodeResult(0, False, "", 10, "", commands=c, switches=(0, 5), hold_steps=1)
    s = smoothness.smoothness([r])
    assert s["boundaries"] == 1
    assert s["boundary_wrist_jump_mm"] == pytest.approx(np.hypot(1, 3))
    assert s["boundary_gripper_jump_mm"] == pytest.approx(2.0)
    assert s["interior_wrist_step_mm"] == pytest.approx(1.0)
    # third differences of the 3 mm step: 3 * (1, -2, 1) mm around it, 0 elsewhere -> mean over the 7 of them
    dt = 0.04
    assert s["jerk_m_s3"] == pytest.approx(3e-3 * (1 + 2 + 1) / 7 / dt**3)
    assert s["hold_steps_per_episode"] == 1.0
    with pytest.raises(ValueError, match="no recorded commands"):
        smoothness.smoothness([rollout.EpisodeResult(0, False, "", 1, "")])
