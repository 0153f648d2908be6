"""Random model inputs for any ``ModelConfig``: an ``Observation`` (``fake_obs``), a trainer batch dict
(``fake_batch``, the trainer's form of ``docs/data.md``), as openpi's ``fake_obs``, and norm stats for a policy
(``synthetic_norm_stats``).

Tactile groups take ``areas[sensor]`` function areas; by default every image / matrix sensor two slots of its own
(0, 1, then 2, 3, ...), a state sensor the wrist's (15) and a binary sensor one left-hand slot (28).
"""

from __future__ import annotations

from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

import jax.numpy as jnp
import numpy as np

from ftp1_jax.data.normalize import NormStats
from ftp1_jax.embodiment.schema import image_hwc
from ftp1_jax.models.batch import ByteTokenizer
from ftp1_jax.models.batch import numeric_only
from ftp1_jax.models.batch import tokenize_batch
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.models.observation import Observation
from ftp1_jax.models.observation import TactileGroup

PROMPTS = ("pick up the cube.", "wipe the board.")
WRIST_AREA = 15
BINARY_AREA = 28


def default_areas(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """{sensor name: function areas} of the model's tactile encoders (module docstring)."""
    out: dict[str, tuple[int, ...]] = {}
    pairs = 0
    for s in cfg.tactile_sensors:
        if s.type == "state":
            out[s.sensor] = (WRIST_AREA,)
        elif s.type == "binary":
            out[s.sensor] = (BINARY_AREA,)
        else:
            out[s.sensor] = (2 * pairs, 2 * pairs + 1)
            pairs += 1
    return out


def _areas(cfg: ModelConfig, areas: Mapping[str, Sequence[int]] | None) -> dict[str, tuple[int, ...]]:
    out = default_areas(cfg)
    out.update({k: tuple(v) for k, v in (areas or {}).items()})
    return out


def fake_obs(
    cfg: ModelConfig,
    batch: int = 2,
    seed: int = 0,
    *,
    tactile_scale: float = 1.0,
    present: Mapping[str, Sequence[bool]] | None = None,
    areas: Mapping[str, Sequence[int]] | None = None,
    prompt_lengths: Sequence[int] | None = None,
    camera_masks: Mapping[str, Sequence[bool]] | None = None,
) -> Observation:
    """An ``Observation`` of ``batch`` rows: cameras (B, s, s, 3) float32 in [-1, 1] (masks True unless
    ``camera_masks[cam]``), prompt ids (B, L) (all valid, or the first ``prompt_lengths[b]`` of row b, the rest
    0), state (B, 1, A) for tactile variants else (B, A), and per tactile encoder a group named after its
    sensor: values (B, N, *shape) (binary 0/1, else ``tactile_scale`` * N(0, 1)), areas, ``present[sensor]``."""
    rng = np.random.default_rng(seed)
    s = cfg.image_size
    images = {k: jnp.asarray(rng.uniform(-1, 1, (batch, s, s, 3)), jnp.float32) for k in cfg.image_keys}
    masks = {
        k: jnp.asarray(np.asarray((camera_masks or {}).get(k, [True] * batch), bool)[:batch])
        for k in cfg.image_keys
    }
    tokens = rng.integers(3, cfg.vocab_size, (batch, cfg.token_len)).astype(np.int32)
    if prompt_lengths is None:
        valid = np.ones(tokens.shape, bool)
    else:
        valid = np.arange(cfg.token_len)[None] < np.asarray(prompt_lengths[:batch])[:, None]
        tokens = np.where(valid, tokens, 0)
    groups = {}
    slots = _areas(cfg, areas)
    for spec in cfg.tactile_sensors:
        n = len(slots[spec.sensor])
        if spec.type == "binary":
            values = rng.integers(0, 2, (batch, n, *spec.shape)).astype(np.float32)
        else:
            values = tactile_scale * rng.standard_normal((batch, n, *spec.shape)).astype(np.float32)
        p = np.asarray((present or {}).get(spec.sensor, [True] * batch), bool)
        groups[spec.sensor] = TactileGroup(
            spec.key,
            jnp.asarray(values),
            jnp.asarray(np.tile(np.asarray(slots[spec.sensor], np.int32), (batch, 1))),
            jnp.asarray(p),
        )
    state_shape = (batch, 1, cfg.action_dim) if cfg.has_tactile else (batch, cfg.action_dim)
    return Observation(
        images=images,
        image_masks=masks,
        state=jnp.asarray(rng.standard_normal(state_shape), jnp.float32),
        tokenized_prompt=jnp.asarray(tokens),
        tokenized_prompt_mask=jnp.asarray(valid),
        tactile=groups,
    )


def fake_batch(
    cfg: ModelConfig,
    rows: int = 2,
    seed: int = 0,
    *,
    image_size: int | None = None,
    mask_fraction: float | None = None,
    areas: Mapping[str, Sequence[int]] | None = None,
    tokenize: bool = True,
) -> dict[str, Any]:
    """A trainer batch of ``rows`` rows: ``state`` (R, 1, 120), ``actions`` / ``action_mask`` (R, H, 120) (mask
    all ones, or uniform < ``mask_fraction``), ``images/<cam>`` (R, s, s, 3) uint8 (s: ``image_size``, default the
    model's), ``image_masks/<cam>``, per tactile encoder K ``tactile/<K>`` (R, 1, N, *shape) float32,
    ``tactile_area/<K>`` (R, N), ``tactile_present/<K>``, ``domain_id`` (R,) zeros, and the prompts: with
    ``tokenize`` the model-ready numeric dict (``tokenized_prompt`` / ``_mask`` (R, L) from a ``ByteTokenizer``),
    else the raw ``prompt`` / ``domain`` strings."""
    rng = np.random.default_rng(seed)
    h = cfg.action_horizon
    mask = (
        np.ones((rows, h, 120), np.float32)
        if mask_fraction is None
        else (rng.uniform(size=(rows, h, 120)) < mask_fraction).astype(np.float32)
    )
    b: dict[str, Any] = {
        "state": rng.standard_normal((rows, 1, 120)).astype(np.float32),
        "actions": rng.standard_normal((rows, h, 120)).astype(np.float32),
        "action_mask": mask,
        "prompt": np.array([PROMPTS[i % len(PROMPTS)] for i in range(rows)]),
        "domain": np.array(["A"] * rows),
        "domain_id": np.zeros(rows, np.int32),
    }
    size = image_size or cfg.image_size
    for cam in cfg.image_keys:
        b[f"images/{cam}"] = rng.integers(0, 256, (rows, size, size, 3), dtype=np.uint8)
        b[f"image_masks/{cam}"] = np.ones(rows, bool)
    slots = _areas(cfg, areas)
    for s in cfg.tactile_sensors:
        a = np.asarray(slots[s.sensor], np.int32)
        b[f"tactile/{s.key}"] = rng.standard_normal((rows, 1, a.size, *s.shape)).astype(np.float32)
        b[f"tactile_area/{s.key}"] = np.tile(a[None], (rows, 1))
        b[f"tactile_present/{s.key}"] = np.ones(rows, bool)
    if not tokenize:
        return b
    return numeric_only(tokenize_batch(b, ByteTokenizer(cfg.vocab_size, cfg.token_len)))


def synthetic_norm_stats(cfg: ModelConfig, seed: int = 0) -> list[NormStats]:
    """[domain, shared] z-score ``NormStats`` for ``cfg``'s state and actions (A-D: random means near 0, stds in
    0.5..2) and every tactile encoder (image: mean 0, std 0.5 after ``div255_mul2_minus1``; binary: ignored;
    others: mean 0, std 1), as a ``Policy`` takes them."""
    rng = np.random.default_rng(seed)
    d = cfg.action_dim
    params = {
        "state": {"mean": rng.normal(0, 0.1, d).tolist(), "std": rng.uniform(0.5, 2, d).tolist()},
        "actions": {"mean": rng.normal(0, 0.1, d).tolist(), "std": rng.uniform(0.5, 2, d).tolist()},
        "tactile": {},
    }
    norm_dim = {"state": list(range(d)), "actions": list(range(d)), "tactile": {}}
    data_dim = {"state": d, "actions": d, "tactile": {}}
    for s in cfg.tactile_sensors:
        if s.type == "binary":
            params["tactile"][s.key], width = "ignore", s.shape[-1]
        elif s.type == "image":
            width = image_hwc(s.shape)[1] if len(s.shape) == 3 else s.shape[-1]
            params["tactile"][s.key] = {
                "mean": [0.0] * width,
                "std": [0.5] * width,
                "input_preprocess": "div255_mul2_minus1",
            }
        else:
            width = s.shape[-1]
            params["tactile"][s.key] = {
                "mean": np.zeros(s.shape).tolist(),
                "std": np.ones(s.shape).tolist(),
            }
        norm_dim["tactile"][s.key] = list(range(width))
        data_dim["tactile"][s.key] = width
    stats = NormStats.from_json(
        {
            "norm_type": "zscore",
            "norm_time_dim": False,
            "params": params,
            "norm_dim": norm_dim,
            "data_dim": data_dim,
        }
    )
    return [stats, NormStats.empty()]
