"""The oracle: the expert's recorded chunks, served through a trained ``Policy``'s own transforms.

It separates plumbing from learning. ``OraclePolicy(policy, source)`` answers each query with the action chunk
the training pipeline built for that frame of the recorded demonstration (``data.source.DomainSource``:
normalised future set-points), passed through the policy's output transforms (unnormalise, unified ->
robot actions), after checking that the policy's input transforms turn the simulator's observation into the
same normalised state the pipeline trained on. If the two paths disagree anywhere (state layout,
normalisation, relative/absolute actions, the chunk's first row, the executor's base), the replay drifts from
the demonstration and the episode fails, or the state check raises and names the frame.

The episode is identified by its first observed state (each seed starts the wrist elsewhere); afterwards
the oracle advances ``replan_every`` frames per query, as the executor does.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ftp1_jax.policies.base import validate_observation


class OraclePolicy:
    """Replays a recorded sim domain through ``policy``'s transforms (module docstring)."""

    chunk_starts_at_present = True
    needs_images = True

    def __init__(self, policy: Any, source: Any, *, replan_every: int = 8, atol: float = 1e-4):
        self.policy = policy
        self.replan_every = int(replan_every)
        self.atol = float(atol)
        states: dict[int, dict[int, np.ndarray]] = {}
        actions: dict[int, dict[int, np.ndarray]] = {}
        for i in range(len(source)):
            fi, e, t = source.locate(i)
            s = source[i]
            states.setdefault((fi, e), {})[t] = np.asarray(s["state"], np.float64).reshape(-1)
            actions.setdefault((fi, e), {})[t] = np.asarray(s["actions"], np.float64)
        self.episodes = []
        for key in sorted(states):
            frames = sorted(states[key])
            self.episodes.append(
                {
                    "where": f"{source.domain.name} file {key[0]} episode {key[1]}",
                    "states": np.stack([states[key][t] for t in frames]),
                    "actions": np.stack([actions[key][t] for t in frames]),
                }
            )
        self.cursor: dict[int, tuple[int, int] | None] = {}

    def reset(self, env_index: int) -> None:
        """Forget which recorded episode env ``env_index`` replays."""
        self.cursor[env_index] = None

    def infer(self, obs: dict) -> dict:
        """Raw sim observation -> ``{"actions": (H, 120)}``, the recorded chunk of the matched frame."""
        env = int(obs["env_index"])
        clean = {k: v for k, v in obs.items() if k not in self.policy.layout.ignored_keys}
        validate_observation(clean, self.policy.input_spec)
        observation, unified_state = self.policy.transform(clean)
        state = np.asarray(observation.state, np.float64).reshape(-1)
        cur = self.cursor.get(env)
        if cur is None:
            dist = [float(np.abs(ep["states"][0] - state).max()) for ep in self.episodes]
            e = int(np.argmin(dist))
            if dist[e] > self.atol:
                raise ValueError(
                    f"oracle: no recorded episode starts at this state (nearest {self.episodes[e]['where']}, "
                    f"max abs difference {dist[e]:.2e} > {self.atol})"
                )
            cur = (e, 0)
        e, t = cur
        ep = self.episodes[e]
        past_end = t >= len(ep["states"])  # the recording ended: hold its last chunk
        t = min(t, len(ep["states"]) - 1)
        err = float(np.abs(ep["states"][t] - state).max())
        if err > self.atol and not past_end:
            raise ValueError(
                f"oracle: at {ep['where']} frame {t} the policy's input transforms give a normalised state "
                f"that differs from the training pipeline's by {err:.2e} (> {self.atol})"
            )
        self.cursor[env] = (e, t + self.replan_every)
        return {"actions": self.policy.robot_actions(ep["actions"][t], unified_state)}
