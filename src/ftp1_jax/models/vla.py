"""The vision-language-action model: pi0, pi0.5, FTP-1 and Tactile-VLA as one code path.

Sequence = [prefix | (tactile) | suffix]:
- prefix: SigLIP tokens of each camera, then the embedded prompt (VLM expert);
- tactile (``ftp1``): 48 MTTS slot tokens (tactile expert);
- suffix: (pi0: a state token, then) the noisy action chunk (action expert).
Who attends to whom is a block table (``attention.py``); the flow-matching head is shared by all variants.
Convention (openpi's): t = 1 is noise, t = 0 is data; x_t = t·noise + (1 - t)·actions; target u = noise - actions.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.models import attention
from ftp1_jax.models import ftp1_parts
from ftp1_jax.models import gemma
from ftp1_jax.models import rtc as rtc_lib
from ftp1_jax.models import siglip
from ftp1_jax.models.observation import Observation
from ftp1_jax.models.observation import observation_from_batch
from ftp1_jax.models.observation import preprocess_images
from ftp1_jax.shared import array_typing as at

if TYPE_CHECKING:  # annotations only: ModelConfig.create imports this module
    from ftp1_jax.models.config import ModelConfig


@at.typecheck
def posemb_sincos(
    pos: at.Float[at.Array, " n"], dim: int, min_period: float, max_period: float
) -> at.Float[at.Array, "n d"]:
    """Sine-cosine embedding of scalar positions. pos: [B] -> [B, dim] (sin half, then cos half)."""
    if dim % 2:
        raise ValueError(f"embedding dim {dim} must be even")
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    angles = jnp.einsum("i,j->ij", pos, 1.0 / period * 2 * jnp.pi, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def euler_times(num_steps: int) -> np.ndarray:
    """The sampler's times [num_steps] float32: 1, 1 + dt, ... (dt = -1/num_steps), accumulated in float32 as a
    float32 loop counter would (so 1.0, 0.9, ..., 0.1 up to float32 rounding for 10 steps)."""
    if isinstance(num_steps, bool) or not isinstance(num_steps, int | np.integer) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive Python int (static), found {num_steps!r}")
    dt = np.float32(-1.0 / num_steps)
    times = np.empty(int(num_steps), np.float32)
    t = np.float32(1.0)
    for i in range(int(num_steps)):
        times[i] = t
        t = np.float32(t + dt)
    return times


@at.typecheck
def sample_flow_time(rng: at.PRNGKeyArray, batch_shape: tuple[int, ...]) -> at.Float[at.Array, "*batch"]:
    """t ~ Beta(1.5, 1)·0.999 + 0.001 (leans towards t = 1, the noise end). Returns batch_shape float32."""
    return jax.random.beta(rng, 1.5, 1, batch_shape) * 0.999 + 0.001


class VLA(nnx.Module):
    """Multi-expert flow-matching VLA. Build through ``ModelConfig.create``."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.action_dim = cfg.action_dim
        self.action_horizon = cfg.action_horizon
        vlm, act = cfg.vlm, cfg.action_expert
        self.img = siglip.Siglip(
            cfg.siglip, vlm.width, dtype=cfg.dtype, remat_policy=cfg.remat_policy, rngs=rngs
        )
        self.llm = gemma.Transformer(
            cfg.experts(),
            vocab_size=cfg.vocab_size,
            dtype=cfg.dtype,
            remat_policy=cfg.remat_policy,
            attention_impl=cfg.attention_impl,
            rngs=rngs,
        )
        self.action_in_proj = nnx.Linear(cfg.action_dim, act.width, rngs=rngs)
        self.action_out_proj = nnx.Linear(act.width, cfg.action_dim, rngs=rngs)
        if cfg.uses_adarms:
            self.time_mlp_in = nnx.Linear(act.width, act.width, rngs=rngs)
            self.time_mlp_out = nnx.Linear(act.width, act.width, rngs=rngs)
        else:
            self.state_proj = nnx.Linear(cfg.action_dim, act.width, rngs=rngs)
            self.action_time_mlp_in = nnx.Linear(2 * act.width, act.width, rngs=rngs)
            self.action_time_mlp_out = nnx.Linear(act.width, act.width, rngs=rngs)
        if cfg.rtc_prefix:
            # training-time RTC: a learned marker added to the action tokens of the clean prefix rows
            self.rtc_prefix_embed = nnx.Param(
                jax.random.normal(rngs.params(), (act.width,), jnp.float32) * 0.02
            )
        if cfg.has_tactile:  # built before the state encoder (the order the parameters are drawn in)
            self.tactile = ftp1_parts.TactileParts(cfg, rngs=rngs)
        if cfg.proprio_in_adarms:
            self.state_encoder = ftp1_parts.build_state_encoder(cfg, rngs)

    # --- layout ----------------------------------------------------------------------------------------------------
    @property
    def expert_names(self) -> tuple[str, ...]:
        return self.llm.expert_names

    def block_table(self) -> np.ndarray:
        """Block ids: 0 prefix, (1 tactile,) then the suffix blocks; see the module docstring."""
        if self.cfg.variant == "ftp1":
            # prefix sees prefix; tactile sees tactile; suffix sees everything (block-causal within the suffix).
            return np.array([[1, 0, 0], [0, 1, 0], [1, 1, 1]], dtype=bool)
        if self.cfg.variant == "pi0":
            return attention.causal_block_table(3)  # prefix, state, actions
        return attention.causal_block_table(2)  # prefix, actions

    @property
    def suffix_first_block(self) -> int:
        return 2 if self.cfg.variant == "ftp1" else 1

    # --- embeddings ------------------------------------------------------------------------------------------------
    def embed_prefix(self, obs: Observation) -> attention.Segment:
        """Image tokens of every camera (masked cameras included, marked invalid) then prompt tokens. Block 0."""
        images, masks = preprocess_images(obs, self.cfg.image_keys, self.cfg.image_size)
        tokens, valid = [], []
        for key in self.cfg.image_keys:
            t = self.img(images[key])
            tokens.append(t)
            valid.append(jnp.broadcast_to(masks[key][:, None], t.shape[:2]))
        if self.cfg.variant == "tactile_vla":
            t, v = self.tactile.tokens(obs)
            tokens.append(t.astype(tokens[0].dtype))
            valid.append(v)
        if obs.tokenized_prompt is not None:
            tokens.append(self.llm.embed(obs.tokenized_prompt))
            valid.append(obs.tokenized_prompt_mask.astype(bool))
        tokens = jnp.concatenate([t.astype(self.cfg.dtype) for t in tokens], axis=1)
        valid = jnp.concatenate(valid, axis=1)
        return attention.Segment.create(tokens, valid, np.zeros(tokens.shape[1], np.int32))

    def embed_tactile(self, obs: Observation) -> attention.Segment | None:
        """FTP-1: the 48 MTTS slot tokens, block 1 (None for variants without a tactile expert)."""
        if self.cfg.variant != "ftp1":
            return None
        tokens, valid = self.tactile.tokens(obs)
        return attention.Segment.create(tokens, valid, np.ones(tokens.shape[1], np.int32))

    @at.typecheck
    def time_embedding(self, timestep: at.Float[at.Array, "*e"]) -> at.Float[at.Array, "*e w"]:
        """adaRMS variants: swish(time_mlp_out(swish(time_mlp_in(sincos(t))))), timestep [B] -> [B, W_a]."""
        emb = posemb_sincos(timestep, self.cfg.action_expert.width, min_period=4e-3, max_period=4.0)
        return nnx.swish(self.time_mlp_out(nnx.swish(self.time_mlp_in(emb))))

    def proprio_condition(self, obs: Observation, time_cond: jax.Array) -> jax.Array:
        """``cfg.proprio_in_adarms``: [LN(mean_T state_encoder(state)) | LN(time_cond)] (``ftp1_parts``); state
        [B, S] or [B, T, S], time_cond [..., B, W_a] (leading axes share the state half) -> [..., B, 2·W_a]."""
        if not self.cfg.proprio_in_adarms:
            raise ValueError(
                f"proprio_condition: this {self.cfg.variant} model has no state encoder in its adaRMS condition "
                "(model.adarms_state_input)"
            )
        state = obs.state if obs.state.ndim == 3 else obs.state[:, None, :]
        return ftp1_parts.proprio_condition(self.state_encoder(state.astype(jnp.float32)), time_cond)

    @at.typecheck
    def time_condition(
        self, obs: Observation, timestep: at.Float[at.Array, " b"]
    ) -> at.Float[at.Array, "b c"] | None:
        """adaRMS condition [B, C]: ``time_embedding(t)``, plus FTP-1's proprioception half."""
        if not self.cfg.uses_adarms:
            return None
        cond = self.time_embedding(timestep)
        if self.cfg.proprio_in_adarms:
            cond = self.proprio_condition(obs, cond)
        return cond

    @at.typecheck
    def step_modulations(self, obs: Observation, times: at.Float[at.AnyArray, " s"]) -> gemma.AdaModulation:
        """adaRMS variants: the action expert's modulations for every sampler time at once, times [S] ->
        ``AdaModulation`` (layers [L, S, B, 2, 3·D_a], final [S, B, 3·D_a]); ``.index(i)`` is step i's.

        Same numbers as ``time_condition(obs, full((B,), times[i]))`` fed to every norm: the time MLP runs on the S
        times, the state half of the condition once, and each norm kind's projection is one matmul over all steps.
        """
        if not self.cfg.uses_adarms:
            raise ValueError(f"step_modulations: variant {self.cfg.variant!r} has no adaRMS conditioning")
        times = jnp.asarray(times, jnp.float32)
        if times.ndim != 1:
            raise ValueError(f"step_modulations: expected times of shape [steps], found {times.shape}")
        b = obs.batch_size
        emb = self.time_embedding(times)  # [S, W]
        cond = jnp.broadcast_to(emb[:, None, :], (times.shape[0], b, emb.shape[-1]))
        if self.cfg.proprio_in_adarms:
            cond = self.proprio_condition(obs, cond)
        return self.llm.ada_modulation("action", cond)

    def _action_tokens(self, noisy_actions: jax.Array, prefix_len: jax.Array | None) -> jax.Array:
        """action_in_proj of the chunk [B, AH, AD] -> [B, AH, W_a]; with ``prefix_len`` [B] (training-time RTC,
        ``cfg.rtc_prefix``) the first prefix_len[b] rows (the clean prefix) get the learned prefix marker added."""
        tokens = self.action_in_proj(noisy_actions)
        if prefix_len is None:
            return tokens
        if not self.cfg.rtc_prefix:
            raise ValueError(
                "prefix_len: this model was not trained with a clean action prefix (model.rtc_prefix = 0); "
                "use the guided RTC mode instead"
            )
        marked = rtc_lib.frozen_rows(prefix_len, noisy_actions.shape[1])[..., None]
        embed = self.rtc_prefix_embed[...].astype(tokens.dtype)
        return tokens + jnp.where(marked, embed, jnp.zeros_like(embed))

    def _action_segment(
        self, noisy_actions: jax.Array, prefix_len: jax.Array | None = None
    ) -> attention.Segment:
        """adaRMS variants: the suffix is the projected action chunk alone, one block. [B, AH, AD] -> [B, AH, W_a]."""
        b, ah = noisy_actions.shape[:2]
        blocks = np.full(ah, self.suffix_first_block, np.int32)
        return attention.Segment.create(
            self._action_tokens(noisy_actions, prefix_len), jnp.ones((b, ah), bool), blocks
        )

    @at.typecheck
    def embed_suffix(
        self,
        obs: Observation,
        noisy_actions: at.Float[at.Array, "b h a"],
        timestep: at.Float[at.Array, " b"],
        prefix_len: at.Int[at.Array, " b"] | None = None,
    ) -> tuple[attention.Segment, at.Float[at.Array, "b c"] | None]:
        """noisy_actions [B, AH, AD], timestep [B] -> (suffix segment, adaRMS condition [B, C] or None).
        prefix_len [B]: rows marked as the clean prefix (training-time RTC), or None."""
        if self.cfg.uses_adarms:
            return self._action_segment(noisy_actions, prefix_len), self.time_condition(obs, timestep)
        first = self.suffix_first_block
        action_tokens = self._action_tokens(noisy_actions, prefix_len)
        b, ah = noisy_actions.shape[:2]
        # pi0: a state token (own block), then action tokens mixed with the time embedding.
        state_token = self.state_proj(obs.state)[:, None, :]
        time_emb = posemb_sincos(timestep, self.cfg.action_expert.width, min_period=4e-3, max_period=4.0)
        time_tokens = jnp.broadcast_to(time_emb[:, None, :], action_tokens.shape)
        mixed = self.action_time_mlp_out(
            nnx.swish(self.action_time_mlp_in(jnp.concatenate([action_tokens, time_tokens], axis=-1)))
        )
        tokens = jnp.concatenate([state_token, mixed], axis=1)
        blocks = np.concatenate([[first], np.full(ah, first + 1)]).astype(np.int32)
        return attention.Segment.create(tokens, jnp.ones((b, ah + 1), bool), blocks), None

    # --- forward passes --------------------------------------------------------------------------------------------
    def _streams(self, prefix, tactile, suffix) -> list[jax.Array | None]:
        by_name = {"vlm": prefix, "tactile": tactile, "action": suffix}
        return [None if by_name[n] is None else by_name[n].tokens for n in self.expert_names]

    def _conds(self, cond: jax.Array | None) -> list[jax.Array | None]:
        return [cond if n == "action" else None for n in self.expert_names]

    @at.typecheck
    def velocity_full(
        self,
        obs: Observation,
        x_t: at.Float[at.Array, "b h a"],
        timestep: at.Float[at.Array, " b"],
        prefix_len: at.Int[at.Array, " b"] | None = None,
    ) -> at.Float[at.Array, "b h a"]:
        """One joint forward pass over [prefix | tactile | suffix]. x_t [B, AH, AD], timestep [B] -> v [B, AH, AD].
        prefix_len [B]: the clean action prefix's rows (training-time RTC), or None."""
        prefix = self.embed_prefix(obs)
        tactile = self.embed_tactile(obs)
        suffix, cond = self.embed_suffix(obs, x_t, timestep, prefix_len)
        segments = [s for s in (prefix, tactile, suffix) if s is not None]
        full = attention.concat_layouts(segments)
        mask = attention.make_attention_mask(
            full.blocks, full.blocks, full.valid, full.valid, self.block_table()
        )
        positions = attention.positions_from_valid(full.valid)
        outs, _ = self.llm(self._streams(prefix, tactile, suffix), positions, mask, self._conds(cond))
        return self.action_out_proj(outs[-1][:, -self.action_horizon :]).astype(jnp.float32)

    def fill_cache(self, obs: Observation) -> tuple[gemma.KVCache, attention.Segment]:
        """Prefix (and tactile) pass: their KV cache, computed once per observation, plus the cached layout."""
        prefix = self.embed_prefix(obs)
        tactile = self.embed_tactile(obs)
        cached = attention.concat_layouts([s for s in (prefix, tactile) if s is not None])
        mask = attention.make_attention_mask(
            cached.blocks, cached.blocks, cached.valid, cached.valid, self.block_table()
        )
        positions = attention.positions_from_valid(cached.valid)
        _, kv_cache = self.llm(self._streams(prefix, tactile, None), positions, mask)
        return kv_cache, cached

    @at.typecheck
    def velocity_cached(
        self,
        obs: Observation,
        kv_cache: gemma.KVCache,
        cached: attention.Segment,
        x_t: at.Float[at.Array, "b h a"],
        timestep: at.Float[at.Array, " b"] | None,
        *,
        modulation: gemma.AdaModulation | None = None,
        prefix_len: at.Int[at.Array, " b"] | None = None,
    ) -> at.Float[at.Array, "b h a"]:
        """Action-expert-only pass against the cached prefix/tactile keys. x_t [B, AH, AD], timestep [B] -> v [B, AH, AD].

        ``modulation`` (adaRMS variants): this step's precomputed ``step_modulations(...).index(i)``; then ``timestep``
        is not used (pass None). ``prefix_len`` [B]: the clean action prefix's rows (training-time RTC), or None.
        """
        if modulation is None:
            if timestep is None:
                raise ValueError(
                    "velocity_cached: give the timestep [B] or this step's precomputed modulation"
                )
            suffix, cond = self.embed_suffix(obs, x_t, timestep, prefix_len)
        elif not self.cfg.uses_adarms:
            raise ValueError(f"velocity_cached: variant {self.cfg.variant!r} takes no adaRMS modulation")
        else:
            suffix, cond = self._action_segment(x_t, prefix_len), None
        table = self.block_table()
        mask = jnp.concatenate(
            [
                attention.make_attention_mask(
                    suffix.blocks, cached.blocks, suffix.valid, cached.valid, table
                ),
                attention.make_attention_mask(
                    suffix.blocks, suffix.blocks, suffix.valid, suffix.valid, table
                ),
            ],
            axis=-1,
        )
        positions = attention.positions_from_valid(suffix.valid, offset=jnp.sum(cached.valid, axis=-1))
        streams = [suffix.tokens if n == "action" else None for n in self.expert_names]
        mods = [modulation if n == "action" else None for n in self.expert_names]
        outs, _ = self.llm(streams, positions, mask, self._conds(cond), kv_cache=kv_cache, modulations=mods)
        return self.action_out_proj(outs[-1][:, -self.action_horizon :]).astype(jnp.float32)

    # --- training and sampling -------------------------------------------------------------------------------------
    @at.typecheck
    def flow_loss(
        self,
        obs: Observation,
        actions: at.Float[at.Array, "b h a"],
        noise: at.Float[at.Array, "b h a"],
        time: at.Float[at.Array, " b"],
        prefix_len: at.Int[at.Array, " b"] | None = None,
    ) -> at.Float[at.Array, "b h a"]:
        """Per-element squared error (v - u)² [B, AH, AD] for given noise [B, AH, AD] and time [B].

        prefix_len [B] (training-time RTC): the first prefix_len[b] rows of x_t are the clean actions, marked as the
        prefix (``_action_tokens``); their error is still returned (``masked_loss`` leaves them out)."""
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        if prefix_len is not None:
            x_t = jnp.where(rtc_lib.frozen_rows(prefix_len, actions.shape[1])[..., None], actions, x_t)
        v_t = self.velocity_full(obs, x_t, time, prefix_len)
        return jnp.square(v_t - (noise - actions))

    @at.typecheck
    def per_step_loss(
        self, rng: at.PRNGKeyArray, obs: Observation, actions: at.Float[at.Array, "b h a"]
    ) -> at.Float[at.Array, "b h"]:
        """openpi's ``compute_loss``: noise and t drawn from ``rng``; per-step loss mean((v - u)², -1), [B, AH]."""
        _, noise_rng, time_rng = jax.random.split(rng, 3)
        noise = jax.random.normal(noise_rng, actions.shape)
        time = sample_flow_time(time_rng, actions.shape[:-2])
        return jnp.mean(self.flow_loss(obs, actions, noise, time), axis=-1)

    @at.typecheck
    def compute_loss(
        self, rng: at.PRNGKeyArray, batch: Mapping[str, Any], *, train: bool = False
    ) -> at.Float[at.Array, ""]:
        """The training contract: FTP-1's masked loss of one trainer batch dict (see ``models/observation.py``).

        rng: a key or raw uint32[2] key data. There is no augmentation or dropout in the model, so ``train`` only
        documents the call site.
        """
        del train
        if not jnp.issubdtype(jnp.asarray(rng).dtype, jax.dtypes.prng_key):
            rng = jax.random.wrap_key_data(jnp.asarray(rng, jnp.uint32))
        obs, actions, mask = observation_from_batch(batch, self.cfg)
        return self.masked_loss(rng, obs, actions, mask)

    @at.typecheck
    def masked_loss(
        self,
        rng: at.PRNGKeyArray,
        obs: Observation,
        actions: at.Float[at.Array, "b h a"],
        action_mask: at.Shaped[at.Array, "*#mask"],
    ) -> at.Float[at.Array, ""]:
        """FTP-1's loss: sum((v - u)² · mask) / max(sum(mask), 1) over the batch. action_mask broadcasts to actions.

        With ``cfg.train_flow_samples`` = K > 1, each example gets K (noise, t) draws that share one prefix and
        tactile pass (``fill_cache``, then ``velocity_cached`` on the K·B noisy chunks: the sampler's path, equal to
        the joint pass): the loss is the same masked mean over all K·B chunks, at the cost of K action-expert
        passes instead of K whole forwards.
        """
        _, noise_rng, time_rng = jax.random.split(rng, 3)
        k = self.cfg.train_flow_samples
        b, h = actions.shape[:2]
        prefix_len = None
        if self.cfg.rtc_prefix:
            # training-time RTC: a random-length clean prefix per draw, 0 .. rtc_prefix rows, left out of the loss
            prefix_len = jax.random.randint(jax.random.fold_in(rng, 1), (k * b,), 0, self.cfg.rtc_prefix + 1)
            keep = ~rtc_lib.frozen_rows(prefix_len, h)
            action_mask = jnp.broadcast_to(action_mask, actions.shape) * keep.reshape(k, b, h, 1)
            if k == 1:
                action_mask = action_mask[0]
        if k == 1:
            noise = jax.random.normal(noise_rng, actions.shape)
            time = sample_flow_time(time_rng, actions.shape[:-2])
            return masked_mse(self.flow_loss(obs, actions, noise, time, prefix_len), action_mask)
        noise = jax.random.normal(noise_rng, (k, *actions.shape)).reshape(-1, *actions.shape[1:])
        time = sample_flow_time(time_rng, (k, *actions.shape[:-2])).reshape(-1)
        return masked_mse(self.shared_prefix_flow_loss(obs, actions, noise, time, prefix_len), action_mask)

    @at.typecheck
    def shared_prefix_flow_loss(
        self,
        obs: Observation,
        actions: at.Float[at.Array, "b h a"],
        noise: at.Float[at.Array, "kb h a"],
        time: at.Float[at.Array, " kb"],
        prefix_len: at.Int[at.Array, " kb"] | None = None,
    ) -> at.Float[at.Array, "k b h a"]:
        """(v - u)² [K, B, AH, AD] of K = KB / B draws per example (draw-major: row j·B + i is example i), with
        one prefix/tactile pass for all K (``fill_cache`` + ``velocity_cached``). prefix_len [KB]: training-time RTC's
        clean prefix per noisy chunk (as in ``flow_loss``), or None."""
        b = actions.shape[0]
        if noise.shape[0] % b:
            raise ValueError(f"shared_prefix_flow_loss: {noise.shape[0]} noisy chunks for a batch of {b}")
        k = noise.shape[0] // b

        def tile(x: jax.Array, axis: int = 0) -> jax.Array:
            return jnp.concatenate([x] * k, axis=axis)

        kv_cache, cached = self.fill_cache(obs)
        x0 = tile(actions)
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * x0
        if prefix_len is not None:
            x_t = jnp.where(rtc_lib.frozen_rows(prefix_len, x0.shape[1])[..., None], x0, x_t)
        v_t = self.velocity_cached(
            jax.tree.map(tile, obs),
            tuple(tile(c, axis=1) for c in kv_cache),
            jax.tree.map(tile, cached),
            x_t,
            time,
            prefix_len=prefix_len,
        )
        return jnp.square(v_t - (noise - x0)).reshape(k, *actions.shape)

    @at.typecheck
    def denoise(
        self,
        obs: Observation,
        kv_cache: gemma.KVCache,
        cached: attention.Segment,
        noise: at.Float[at.Array, "b h a"],
        *,
        num_steps: int = 10,
        unroll: int | bool = 1,
        precompute: bool = True,
        prev: rtc_lib.PrevChunk | None = None,
        rtc: rtc_lib.RTCSettings | None = None,
    ) -> at.Float[at.Array, "b h a"]:
        """The sampler's step loop against a filled cache (``fill_cache``): ``num_steps`` Euler steps from noise
        [B, AH, AD] at t = 1 to t = 0 at the times of ``euler_times``. Returns x_0 [B, AH, AD] float32.

        ``precompute`` (adaRMS variants): every step's conditioning (time MLP, proprioception, all adaRMS
        projections) is computed before the loop (``step_modulations``) instead of inside each step; same numbers up
        to float32 rounding. ``unroll``: the loop's unroll factor (``jax.lax.fori_loop``; True unrolls it fully).
        ``prev`` (with ``rtc``, default ``RTCSettings()``): real-time chunking against the previous chunk
        (``_denoise_rtc``); None is the plain sampler.
        """
        if prev is not None:
            return self._denoise_rtc(
                obs,
                kv_cache,
                cached,
                noise,
                prev,
                rtc or rtc_lib.RTCSettings(),
                num_steps,
                unroll,
                precompute,
            )
        b = obs.batch_size
        times = euler_times(num_steps)
        dt = -1.0 / num_steps
        mods = self.step_modulations(obs, times) if precompute and self.cfg.uses_adarms else None
        times_arr = jnp.asarray(times)

        def step(i, x_t):
            if mods is None:
                v_t = self.velocity_cached(obs, kv_cache, cached, x_t, jnp.broadcast_to(times_arr[i], (b,)))
            else:
                v_t = self.velocity_cached(obs, kv_cache, cached, x_t, None, modulation=mods.index(i))
            return x_t + dt * v_t

        return jax.lax.fori_loop(0, len(times), step, noise.astype(jnp.float32), unroll=unroll)

    def _denoise_rtc(
        self,
        obs: Observation,
        kv_cache: gemma.KVCache,
        cached: attention.Segment,
        noise: jax.Array,
        prev: rtc_lib.PrevChunk,
        rtc: rtc_lib.RTCSettings,
        num_steps: int,
        unroll: int | bool,
        precompute: bool,
    ) -> jax.Array:
        """``denoise`` continuing ``prev`` (``models/rtc.py``). noise [B, AH, AD] -> x_0 [B, AH, AD] float32.

        ``"guided"``: each Euler step takes v and the vector-Jacobian product of the denoised estimate
        x̂_0(x) = x - t·v(x) with the weighted error W·(y - x̂_0) (one ``jax.vjp`` of the action expert in the same
        compiled step), and integrates v - min(beta, ((1-t)² + t²)/((1-t)·t))·g; the frozen rows of x_t are reset
        to t·noise + (1 - t)·y after every step (inpainting). ``"prefix"``: the frozen rows of x_t are y itself
        (the clean prefix the model was trained on, marked by ``prefix_len``) and the step is the plain one. In
        both, the returned frozen rows are exactly y in the dims of ``prev.dim_mask`` (the other dims are free).
        """
        b, h = noise.shape[:2]
        times = euler_times(num_steps)
        dt = -1.0 / num_steps
        mods = self.step_modulations(obs, times) if precompute and self.cfg.uses_adarms else None
        times_arr = jnp.asarray(times)
        y = jnp.asarray(prev.actions, jnp.float32)
        delay = jnp.clip(jnp.asarray(prev.delay, jnp.int32), 0, h)
        dim_mask = jnp.asarray(prev.dim_mask, jnp.float32)[:, None, :]  # [B, 1, A]
        frozen = rtc_lib.frozen_rows(delay, h)[..., None] & (dim_mask > 0)  # [B, H, A]
        noise = noise.astype(jnp.float32)
        prefix_len = delay if rtc.mode == "prefix" else None
        if rtc.mode == "prefix" and not self.cfg.rtc_prefix:
            raise ValueError(
                "RTC mode 'prefix' needs a model trained with model.rtc_prefix > 0; this one has rtc_prefix = 0"
            )
        weights = rtc_lib.guidance_weights(delay, jnp.maximum(prev.overlap, delay), h, rtc.schedule)
        weights = weights[..., None] * dim_mask  # [B, H, A]

        def velocity(i, x):
            if mods is None:
                return self.velocity_cached(
                    obs, kv_cache, cached, x, jnp.broadcast_to(times_arr[i], (b,)), prefix_len=prefix_len
                )
            return self.velocity_cached(
                obs, kv_cache, cached, x, None, modulation=mods.index(i), prefix_len=prefix_len
            )

        def step(i, x_t):
            t = times_arr[i]
            if rtc.mode == "prefix":
                v_t = velocity(i, x_t)
                x_next = x_t + dt * v_t
                return jnp.where(frozen, y, x_next)

            def denoised(x):
                v = velocity(i, x)
                return x - t * v, v

            x0_hat, vjp_fn, v_t = jax.vjp(denoised, x_t, has_aux=True)
            (g,) = vjp_fn(weights * (y - x0_hat))
            x_next = x_t + dt * (v_t - rtc_lib.guidance_scale(t, rtc.max_guidance) * g)
            t_next = t + dt
            return jnp.where(frozen, t_next * noise + (1.0 - t_next) * y, x_next)

        x_init = jnp.where(frozen, y, noise) if rtc.mode == "prefix" else noise
        x_0 = jax.lax.fori_loop(0, len(times), step, x_init, unroll=unroll)
        return jnp.where(frozen, y, x_0)

    @at.typecheck
    def sample_actions(
        self,
        rng: at.PRNGKeyArray | None,
        obs: Observation,
        *,
        num_steps: int = 10,
        noise: at.Float[at.Array, "b h a"] | None = None,
        unroll: int | bool = 1,
        precompute: bool = True,
        prev: rtc_lib.PrevChunk | None = None,
        rtc: rtc_lib.RTCSettings | None = None,
    ) -> at.Float[at.Array, "b h a"]:
        """Euler integration from t = 1 (noise) to 0 with the prefix/tactile KV cache: ``fill_cache`` then
        ``denoise`` (which takes ``unroll``, ``precompute`` and the real-time-chunking ``prev`` / ``rtc``: the
        previous chunk, its frozen delay rows and the guidance settings, ``models/rtc.py``). noise [B, AH, AD]
        (default: drawn from rng). Returns [B, AH, AD]; without ``prev`` exactly the plain sampler."""
        b = obs.batch_size
        if noise is None:
            noise = jax.random.normal(rng, (b, self.action_horizon, self.action_dim))
        kv_cache, cached = self.fill_cache(obs)
        return self.denoise(
            obs,
            kv_cache,
            cached,
            noise,
            num_steps=num_steps,
            unroll=unroll,
            precompute=precompute,
            prev=prev,
            rtc=rtc,
        )


@at.typecheck
def masked_mse(
    sq_err: at.Float[at.Array, "*dims"], mask: at.Shaped[at.Array, "*#dims"]
) -> at.Float[at.Array, ""]:
    """sum(sq_err · mask) / max(sum(mask), 1) with mask broadcast to sq_err's shape. Returns a scalar."""
    mask = jnp.broadcast_to(mask.astype(sq_err.dtype), sq_err.shape)
    return jnp.sum(sq_err * mask) / jnp.maximum(jnp.sum(mask), 1.0)
