"""Parity against an openpi fixture folder (config.json, checkpoint/, inputs.npz).

Builds our model from ``config.json``, converts ``checkpoint/params`` through the openpi importer and writes our
``prefix_tokens``, ``prefix_out``, ``kv_cache_k``, ``kv_cache_v``, ``loss_given``, ``step_v_t`` and
``sample_actions``. It never opens the fixture's ``outputs.npz``. The explicit noise/time inputs of the loss, step
and sampler references (``loss_given_noise``, ``loss_given_time``, ``step_x_t``, ``step_time``, ``sample_noise``,
``sample_num_steps``) are taken from ``--given GIVEN.npz`` when given; otherwise they are drawn from the fixture's
seeds and written to PRED.npz alongside the results, so a run is always reproducible.
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from ftp1_jax.conversion.openpi import convert_openpi
from ftp1_jax.conversion.openpi import read_openpi_params
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.models.loading import model_from_params
from ftp1_jax.models.loading import param_shapes
from ftp1_jax.models.observation import Observation

GIVEN_KEYS = (
    "loss_given_noise",
    "loss_given_time",
    "step_x_t",
    "step_time",
    "sample_noise",
    "sample_num_steps",
)


def model_config_from_fixture(config: dict) -> ModelConfig:
    """Our ModelConfig for an openpi fixture's ``config.json``."""
    g = config["gemma"]
    s = config["siglip"]
    patch = s["patch_size"][0] if isinstance(s["patch_size"], list) else s["patch_size"]
    keys = ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
    return ModelConfig(
        variant="pi05" if config["pi05"] else "pi0",
        vlm_variant={k: g["paligemma"][k] for k in keys},
        action_expert_variant={k: g["action_expert"][k] for k in keys},
        siglip_variant={
            "width": s["width"],
            "depth": s["depth"],
            "mlp_dim": s["mlp_dim"],
            "num_heads": s["num_heads"],
            "patch_size": patch,
        },
        image_size=int(config["image_resolution"][0]),
        image_keys=tuple(config["image_keys"]),
        action_dim=int(config["action_dim"]),
        action_horizon=int(config["action_horizon"]),
        max_token_len=int(config["max_token_len"]),
        vocab_size=int(config["vocab_size"]),
        dtype=config.get("dtype", "float32"),
    )


def observation_from_npz(inputs, image_keys) -> Observation:
    """The fixture's inputs.npz -> Observation."""
    return Observation(
        images={k: jnp.asarray(inputs[f"image/{k}"]) for k in image_keys},
        image_masks={k: jnp.asarray(inputs[f"image_mask/{k}"]) for k in image_keys},
        state=jnp.asarray(inputs["state"]),
        tokenized_prompt=jnp.asarray(inputs["tokenized_prompt"]),
        tokenized_prompt_mask=jnp.asarray(inputs["tokenized_prompt_mask"]),
    )


def _given_inputs(given: pathlib.Path | None, config: dict, actions: np.ndarray) -> dict[str, np.ndarray]:
    if given is not None:
        with np.load(given) as g:
            missing = [k for k in GIVEN_KEYS if k not in g]
            if missing:
                raise KeyError(f"{given}: missing explicit inputs {missing}")
            return {k: np.asarray(g[k]) for k in GIVEN_KEYS}
    rng = np.random.default_rng(config.get("seeds", {}).get("input_seed", 0))
    b = actions.shape[0]
    return {
        "loss_given_noise": rng.standard_normal(actions.shape).astype(np.float32),
        "loss_given_time": rng.uniform(0.001, 1.0, (b,)).astype(np.float32),
        "step_x_t": rng.standard_normal(actions.shape).astype(np.float32),
        "step_time": np.float32(config.get("step_time", 0.5)),
        "sample_noise": rng.standard_normal(actions.shape).astype(np.float32),
        "sample_num_steps": np.int32(config.get("sample_num_steps", 10)),
    }


def run(fixture: pathlib.Path, out: pathlib.Path, given: pathlib.Path | None = None) -> dict[str, np.ndarray]:
    """Compute our arrays for the fixture and write them to ``out`` (npz); returns them."""
    config = json.loads((fixture / "config.json").read_text())
    cfg = model_config_from_fixture(config)
    flat, _ = convert_openpi(read_openpi_params(fixture / "checkpoint" / "params"), param_shapes(cfg))
    model = model_from_params(cfg, flat)
    with np.load(fixture / "inputs.npz") as inputs:
        obs = observation_from_npz(inputs, cfg.image_keys)
        actions = np.asarray(inputs["actions"])
    g = _given_inputs(given, config, actions)

    @jax.jit
    def compute(obs, actions, g):
        prefix = model.embed_prefix(obs)
        kv_cache, cached = model.fill_cache(obs)
        from ftp1_jax.models import attention

        mask = attention.make_attention_mask(
            prefix.blocks, prefix.blocks, prefix.valid, prefix.valid, model.block_table()
        )
        outs, _ = model.llm([prefix.tokens, None], attention.positions_from_valid(prefix.valid), mask)
        loss = jnp.mean(model.flow_loss(obs, actions, g["loss_given_noise"], g["loss_given_time"]), axis=-1)
        b = actions.shape[0]
        step_v = model.velocity_cached(
            obs, kv_cache, cached, g["step_x_t"], jnp.broadcast_to(g["step_time"], (b,))
        )
        return {
            "prefix_tokens": prefix.tokens,
            "prefix_mask": prefix.valid,
            "prefix_out": outs[0],
            "kv_cache_k": kv_cache[0],
            "kv_cache_v": kv_cache[1],
            "loss_given": loss,
            "step_v_t": step_v,
        }

    result = {k: np.asarray(v) for k, v in compute(obs, jnp.asarray(actions), g).items()}
    sample = jax.jit(model.sample_actions, static_argnames="num_steps")
    result["sample_actions"] = np.asarray(
        sample(
            jax.random.key(0), obs, num_steps=int(g["sample_num_steps"]), noise=jnp.asarray(g["sample_noise"])
        )
    )
    if given is None:
        result.update({k: np.asarray(v) for k, v in g.items()})
    np.savez(out, **result)
    return result
