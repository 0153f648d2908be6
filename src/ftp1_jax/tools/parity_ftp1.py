"""Parity against an FTP-1 fixture folder (checkpoint/, tiny_overrides.json, inputs.npz, fixture_meta.json).

For every batch ``bK`` it writes ``bK/tactile/tokens``, ``bK/prefix/embs``, ``bK/loss/value``,
``bK/velocity/v_cached``, ``bK/velocity/v_joint``, ``bK/sample/actions`` and ``bK/wrapper/actions_denorm``
(the raw-observation path: normalise with the checkpoint's normalization/, sample, unnormalise). It never opens
``outputs.npz``.
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from ftp1_jax.conversion.ftp1 import convert_ftp1
from ftp1_jax.conversion.ftp1 import model_config_from_ftp1
from ftp1_jax.data import normalize as norm_lib
from ftp1_jax.models.loading import model_from_params
from ftp1_jax.models.observation import Observation
from ftp1_jax.models.observation import TactileGroup
from ftp1_jax.models.vla import masked_mse


def batch_observation(inputs, name: str, batch: dict, *, raw: bool = False, stats=None) -> Observation:
    """The fixture batch ``name`` as an Observation (normalised inputs, or the raw ones normalised by ``stats``)."""
    cams = batch["cameras_in_token_order"]
    if raw:
        images = {c: jnp.asarray(inputs[f"{name}/images_uint8/{c}"]) for c in cams}
    else:
        images = {c: jnp.asarray(inputs[f"{name}/images/{c}"]) for c in cams}
    masks = {c: jnp.asarray(inputs[f"{name}/image_masks/{c}"]) for c in cams}
    state = np.asarray(inputs[f"{name}/state_raw" if raw else f"{name}/state"])
    tactile = {
        k: np.asarray(inputs[f"{name}/tactile_raw/{k}" if raw else f"{name}/tactile/{k}"])
        for k in batch["tactile"]
    }
    areas = {k: np.asarray(inputs[f"{name}/tactile_areas/{k}"]) for k in batch["tactile"]}
    if raw:
        # Stats are keyed by tokenizer key; they are shared by every area of that key.
        by_key = {batch["tokenizer_key_per_tactile_key"][k]: k for k in tactile}
        normed = norm_lib.normalize(
            {"state": state, "tactile": {tk: tactile[k] for tk, k in by_key.items()}}, stats
        )
        state = np.asarray(normed["state"], np.float32)
        tactile = {k: np.asarray(normed["tactile"][tk], np.float32) for tk, k in by_key.items()}
    b = state.shape[0]
    groups = {
        k: TactileGroup(
            batch["tokenizer_key_per_tactile_key"][k],
            jnp.asarray(
                tactile[k][:, 0] if tactile[k].ndim == len(batch["tactile"][k]["shape"]) + 1 else tactile[k]
            ),
            jnp.asarray(areas[k], jnp.int32),
            jnp.ones((b,), bool),
        )
        for k in batch["tactile_keys_in_call_order"]
    }
    return Observation(
        images=images,
        image_masks=masks,
        state=jnp.asarray(state, jnp.float32),
        tokenized_prompt=jnp.asarray(inputs[f"{name}/lang/tokens"], jnp.int32),
        tokenized_prompt_mask=jnp.asarray(inputs[f"{name}/lang/mask"]),
        tactile=groups,
    )


@jax.jit
def _compute(model, obs: Observation, g: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Every reference array of one batch except the wrapper path."""
    b = g["actions"].shape[0]
    t = jnp.broadcast_to(g["velocity_t"], (b,))
    cache, cached = model.fill_cache(obs)
    tactile, prefix = model.embed_tactile(obs), model.embed_prefix(obs)
    sq_err = model.flow_loss(obs, g["actions"], g["loss_noise"], g["loss_time"])
    return {
        "tactile/tokens": tactile.tokens,
        "tactile/pad_mask": tactile.valid,
        "prefix/embs": prefix.tokens,
        "prefix/pad_mask": prefix.valid,
        "loss/value": masked_mse(sq_err, g["action_masks"]),
        "velocity/v_cached": model.velocity_cached(obs, cache, cached, g["velocity_x_t"], t),
        "velocity/v_joint": model.velocity_full(obs, g["velocity_x_t"], t),
        "sample/actions": model.sample_actions(jax.random.key(0), obs, num_steps=10, noise=g["sample_noise"]),
    }


@jax.jit
def _sample(model, obs: Observation, noise: jax.Array) -> jax.Array:
    return model.sample_actions(jax.random.key(0), obs, num_steps=10, noise=noise)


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

        result.update({f"{name}/{k}": np.asarray(v) for k, v in _compute(model, obs, g).items()})
        stats = norm_lib.load_domain_stats(
            ckpt / "normalization",
            batch["domain"],
            mode=train_cfg.get("independent_norm_mode", "all"),
            norm_time_dim=bool(train_cfg.get("norm_time_dim", False)),
            norm_type=train_cfg.get("norm_type", "zscore"),
        )
        raw_obs = batch_observation(inputs, name, batch, raw=True, stats=stats)
        normed = _sample(model, raw_obs, g["sample_noise"])
        denorm = norm_lib.unnormalize({"actions": np.asarray(normed, np.float64)}, stats)["actions"]
        result[f"{name}/wrapper/actions_denorm"] = np.asarray(denorm, np.float32)
    np.savez(out, **result)
    return result
