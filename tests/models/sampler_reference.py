"""The sampler as it was before issue 16 (conditioning inside each step of a while loop), for the tests that the
precomputed / unrolled sampler keeps its numbers."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def reference_sampler(model, obs, noise, num_steps):
    """The sampler as it was before issue 16: conditioning computed inside each step of a while loop."""
    b = obs.batch_size
    dt = -1.0 / num_steps
    kv_cache, cached = model.fill_cache(obs)

    def step(carry):
        x_t, time = carry
        v_t = model.velocity_cached(obs, kv_cache, cached, x_t, jnp.broadcast_to(time, (b,)))
        return x_t + dt * v_t, time + dt

    x_0, _ = jax.lax.while_loop(
        lambda c: c[1] >= -dt / 2, step, (noise.astype(jnp.float32), jnp.float32(1.0))
    )
    return x_0


def sampler_variants(model, obs, noise, num_steps):
    """(reference, precomputed, per-step, precomputed + fully unrolled, precomputed + unroll 2) in one jit."""

    @jax.jit
    def run(o, n):
        sample = lambda **kw: model.sample_actions(None, o, num_steps=num_steps, noise=n, **kw)  # noqa: E731
        return (
            reference_sampler(model, o, n, num_steps),
            sample(),
            sample(precompute=False),
            sample(unroll=True),
            sample(unroll=2),
        )

    return [np.asarray(x) for x in run(obs, noise)]
