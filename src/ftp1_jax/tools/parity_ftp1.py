"""Parity against an FTP-1 fixture folder (checkpoint/, tiny_overrides.json, inputs.npz, fixture_meta.json).

For every batch ``bK`` it writes every array the fixture README names for ``outputs.npz``:

- ``bK/tactile/{tokens,pad_mask,pre_unified}``, ``bK/tactile/per_key/<tactile key>/encoder_tokens`` (+ ``vit_tokens``
  for image keys);
- ``bK/prefix/{embs,pad_mask}``;
- ``bK/loss/{x_t,u_t,v_t,per_element_sq_err,value}`` (the training forward at the given noise and time);
- ``bK/velocity/{v_cached,v_joint,adarms_cond,state_encoder_out,time_mlp_out}`` at ``velocity_x_t``, ``velocity_t``;
- ``bK/sample/{actions,times,x_steps,v_steps}`` (10 Euler steps from ``sample_noise``);
- ``bK/wrapper/{actions_norm,actions_denorm}``: the raw-observation path (raw state and tactile normalised with the
  checkpoint's normalization/, uint8 cameras, every camera visible as FTP-1's wrapper sets it, sample, unnormalise);

and ``constants/fourier_scaling_factor_f32``. It never opens ``outputs.npz``.
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from ftp1_jax.conversion import ftp1_tactile
from ftp1_jax.conversion.ftp1 import convert_ftp1
from ftp1_jax.conversion.ftp1 import model_config_from_ftp1
from ftp1_jax.data import normalize as norm_lib
from ftp1_jax.models.loading import model_from_params
from ftp1_jax.models.observation import Observation
from ftp1_jax.models.observation import TactileGroup
from ftp1_jax.models.tactile_encoders import fourier_scaling_factors
from ftp1_jax.models.vla import masked_mse


def batch_observation(inputs, name: str, batch: dict, *, raw: bool = False, stats=None) -> Observation:
    """The fixture batch ``name`` as an Observation: the normalised model inputs, or (``raw``) the wrapper's inputs,
    i.e. uint8 cameras all visible and raw state / tactile normalised by ``stats`` (per tactile key, stats found by
    its tokenizer key ``<sensor>_<type>_<shape>``, so two keys with one tokenizer, or one key name used by two
    domains with different sensors, stay apart)."""
    cams = batch["cameras_in_token_order"]
    if raw:
        images = {c: jnp.asarray(inputs[f"{name}/images_uint8/{c}"]) for c in cams}
        masks = {c: jnp.ones(inputs[f"{name}/image_masks/{c}"].shape, bool) for c in cams}
    else:
        images = {c: jnp.asarray(inputs[f"{name}/images/{c}"]) for c in cams}
        masks = {c: jnp.asarray(inputs[f"{name}/image_masks/{c}"]) for c in cams}
    keys = batch["tactile_keys_in_call_order"]
    state = np.asarray(inputs[f"{name}/state_raw" if raw else f"{name}/state"])
    tactile = {
        k: np.asarray(inputs[f"{name}/tactile_raw/{k}" if raw else f"{name}/tactile/{k}"]) for k in keys
    }
    areas = {k: np.asarray(inputs[f"{name}/tactile_areas/{k}"]) for k in keys}
    if raw:
        example = {"state": state}
        for k in keys:
            example[f"tactile/{k}"] = tactile[k]
            example[f"tactile_area/{k}"] = areas[k]
            example[f"tactile_sensor/{k}"] = batch["tactile"][k]["sensor"]
            example[f"tactile_type/{k}"] = batch["tactile"][k]["type"]
        normed = norm_lib.normalize(example, stats)
        state = np.asarray(normed["state"], np.float32)
        tactile = {k: np.asarray(normed[f"tactile/{k}"], np.float32) for k in keys}
    b = state.shape[0]
    groups = {}
    for k in keys:
        values = tactile[k]
        if values.ndim == len(batch["tactile"][k]["shape"]) + 1:  # (B, T=1, N, *D) -> (B, N, *D)
            values = values[:, 0]
        groups[k] = TactileGroup(
            batch["tokenizer_key_per_tactile_key"][k],
            jnp.asarray(values),
            jnp.asarray(areas[k], jnp.int32),
            jnp.ones((b,), bool),
        )
    return Observation(
        images=images,
        image_masks=masks,
        state=jnp.asarray(state, jnp.float32),
        tokenized_prompt=jnp.asarray(inputs[f"{name}/lang/tokens"], jnp.int32),
        tokenized_prompt_mask=jnp.asarray(inputs[f"{name}/lang/mask"]),
        tactile=groups,
    )


NUM_STEPS = 10


@jax.jit
def _compute(model, obs: Observation, raw_obs: Observation, g: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Every reference array of one batch (names as in ``outputs.npz``) but the wrapper's unnormalised actions:
    ``obs`` the model inputs, ``raw_obs`` the wrapper's (its sample is ``wrapper/actions_norm``). One compiled
    program for both paths: they share their weight-only work, which XLA then compiles once."""
    b = g["actions"].shape[0]
    out = {
        f"tactile/{k}": v for k, v in ftp1_tactile.tactile_intermediates(model.tactile, obs.tactile).items()
    }
    prefix = model.embed_prefix(obs)
    out["prefix/embs"], out["prefix/pad_mask"] = prefix.tokens, prefix.valid

    time, noise, actions = g["loss_time"], g["loss_noise"], g["actions"]
    x_t = time[:, None, None] * noise + (1 - time[:, None, None]) * actions
    v_t = model.velocity_full(obs, x_t, time)
    u_t = noise - actions
    out |= {
        "loss/x_t": x_t,
        "loss/u_t": u_t,
        "loss/v_t": v_t,
        "loss/per_element_sq_err": jnp.square(v_t - u_t),
    }
    out["loss/value"] = masked_mse(model.flow_loss(obs, actions, noise, time), g["action_masks"])

    t = jnp.broadcast_to(g["velocity_t"], (b,))
    cache, cached = model.fill_cache(obs)
    out["velocity/v_cached"] = model.velocity_cached(obs, cache, cached, g["velocity_x_t"], t)
    out["velocity/v_joint"] = model.velocity_full(obs, g["velocity_x_t"], t)
    out["velocity/time_mlp_out"] = model.time_embedding(t)
    out["velocity/adarms_cond"] = model.time_condition(obs, t)
    out["velocity/state_encoder_out"] = model.state_encoder(obs.state.reshape(b, -1, obs.state.shape[-1]))

    # The sampler step by step (FTP-1's loop: t from 1.0, t += dt in float32), and our sampler (VLA.sample_actions).
    dt = jnp.float32(-1.0 / NUM_STEPS)

    def euler(carry, _):
        x, step_t = carry
        v = model.velocity_cached(obs, cache, cached, x, jnp.broadcast_to(step_t, (b,)))
        return (x + dt * v, step_t + dt), (step_t, v, x + dt * v)

    x0 = g["sample_noise"].astype(jnp.float32)
    _, (times, vs, xs) = jax.lax.scan(euler, (x0, jnp.float32(1.0)), None, length=NUM_STEPS)
    out["sample/times"], out["sample/v_steps"] = times, vs
    out["sample/x_steps"] = jnp.concatenate([x0[None], xs], axis=0)
    out["sample/actions"] = model.sample_actions(
        jax.random.key(0), obs, num_steps=NUM_STEPS, noise=g["sample_noise"]
    )
    out["wrapper/actions_norm"] = model.sample_actions(
        jax.random.key(0), raw_obs, num_steps=NUM_STEPS, noise=g["sample_noise"]
    )
    return out


def run(fixture: pathlib.Path, out: pathlib.Path) -> dict[str, np.ndarray]:
    """Compute our arrays for every batch of the fixture, write them to ``out`` (npz) and return them."""
    ckpt = fixture / "checkpoint"
    meta = json.loads((fixture / "fixture_meta.json").read_text())
    sizes = fixture / "tiny_overrides.json"
    sizes = sizes if sizes.exists() else None
    train_cfg = (
        json.loads((ckpt / "train_config.json").read_text()) if (ckpt / "train_config.json").exists() else {}
    )
    flat = None
    result: dict[str, np.ndarray] = {}
    with np.load(fixture / "inputs.npz") as npz:
        inputs = {k: npz[k] for k in npz}
    for batch in meta["batches"]:
        name = batch["name"]
        cfg = model_config_from_ftp1(
            ckpt, sizes=sizes, image_keys=tuple(batch["cameras_in_token_order"]), dtype="float32"
        )
        if flat is None:
            flat, _ = convert_ftp1(ckpt, cfg)
        model = model_from_params(cfg, flat)
        obs = batch_observation(inputs, name, batch)
        g = {
            k: jnp.asarray(inputs[f"{name}/{k}"])
            for k in (
                "actions",
                "action_masks",
                "loss_noise",
                "loss_time",
                "velocity_x_t",
                "velocity_t",
                "sample_noise",
            )
        }
        stats = norm_lib.load_domain_stats(
            ckpt / "normalization",
            batch["domain"],
            mode=train_cfg.get("independent_norm_mode", "all"),
            norm_time_dim=bool(train_cfg.get("norm_time_dim", False)),
            norm_type=train_cfg.get("norm_type", "zscore"),
        )
        raw_obs = batch_observation(inputs, name, batch, raw=True, stats=stats)
        result.update({f"{name}/{k}": np.asarray(v) for k, v in _compute(model, obs, raw_obs, g).items()})
        normed = result[f"{name}/wrapper/actions_norm"]
        denorm = norm_lib.unnormalize({"actions": normed.astype(np.float64)}, stats)["actions"]
        result[f"{name}/wrapper/actions_denorm"] = np.asarray(denorm, np.float32)
        if "constants/fourier_scaling_factor_f32" not in result:
            bank = model.tactile.config
            result["constants/fourier_scaling_factor_f32"] = fourier_scaling_factors(
                bank.fourier_dim, bank.fourier_min_period, bank.fourier_max_period
            )
    np.savez(out, **result)
    return result
