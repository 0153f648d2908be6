"""A toy NNX model with FTP-1's training interface, its config, and a toy one-domain-per-device batch iterator
with JSON-able state (the training tests and ``benchmarks/bench_domain_step.py``). Sizes are tiny; targets are a
fixed function of the inputs, so loss falls.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

SENSORS = {"gel_a": 6, "taxel_b": 5, "ft_c": 3, "unused_d": 4}  # key -> feature size
# domain -> sensors present; no domain uses unused_d, so its encoder is never touched
DOMAINS = (("gel_a",), ("taxel_b",), ("gel_a", "ft_c"))
DOMAIN_NAMES = ("gripper_gel", "hand_taxel", "umi_gel_ft")
OBS_DIM = 8


@dataclasses.dataclass(frozen=True)
class ToyModelConfig:
    """Accepts the fields the project's model config uses in configs/train/ftp1_toy.toml."""

    variant: str = "ftp1"
    vlm_variant: Any = "dummy"  # the architecture fields are accepted and ignored by the toy
    action_expert_variant: Any = "dummy"
    tactile_expert_variant: Any = "dummy"
    siglip_variant: Any = "dummy"
    image_keys: Any = ()
    vocab_size: int = 0
    t3: Any = None
    tactile_sensors: Any = ()
    action_dim: int = 6
    action_horizon: int = 2
    max_token_len: int = 16
    image_size: int = 32
    dtype: str = "float32"
    attention_impl: str = "einsum"
    tokenizer_path: str | None = None
    tactile_shared_trunk: Any = None
    lora: Any = None  # accepted (configs with [model.lora]); the toy has no adapters
    width: int = 32

    def create(self, rngs: nnx.Rngs) -> ToyModel:
        return ToyModel(self, rngs)


@dataclasses.dataclass(frozen=True)
class ToyDataConfig:
    mixture: str = "toy_sim"
    root: str = ""
    seed: int = 0
    action_horizon: int = 4  # accepted like the project's DataConfig; the toy iterator follows the model

    def make_train_iterator(self, layout: Any) -> ToyIterator:
        return ToyIterator(
            layout.local_batch_size,
            layout.num_local_devices,
            self.seed,
            layout.process_index,
            layout.num_devices,
        )


class Encoder(nnx.Module):
    def __init__(self, in_dim: int, width: int, rngs: nnx.Rngs):
        self.proj = nnx.Linear(in_dim, width, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return jnp.tanh(self.proj(x))


class TactileBank(nnx.Module):
    def __init__(self, width: int, rngs: nnx.Rngs):
        self.encoders = nnx.Dict({k: Encoder(d, width, rngs) for k, d in SENSORS.items()})

    def __call__(self, batch: dict[str, jax.Array], width: int) -> jax.Array:
        b = batch["state"].shape[0]
        total = jnp.zeros((b, width), jnp.float32)
        for key in SENSORS:
            present = batch[f"tactile_present/{key}"]
            x = batch[f"tactile/{key}"]
            enc = self.encoders[key]
            feat = jax.lax.cond(jnp.any(present), lambda x=x, enc=enc: enc(x), lambda: jnp.zeros((b, width)))
            total = total + feat * present[:, None]
        return total


class ToyModel(nnx.Module):
    def __init__(self, cfg: ToyModelConfig, rngs: nnx.Rngs):
        self.cfg = cfg
        w = cfg.width
        self.trunk_in = nnx.Linear(OBS_DIM, w, rngs=rngs)
        self.tactile = TactileBank(w, rngs)
        self.hidden = nnx.Linear(w, 2 * w, rngs=rngs)
        self.head = nnx.Linear(2 * w, cfg.action_horizon * cfg.action_dim, rngs=rngs)

    def compute_loss(self, rng: jax.Array, batch: dict[str, jax.Array], *, train: bool) -> jax.Array:
        """Masked MSE: sum(err^2 * mask) / max(sum(mask), 1) over the given batch; scalar."""
        cfg = self.cfg
        h = self.trunk_in(batch["state"]) + self.tactile(batch, cfg.width)
        h = jax.nn.gelu(self.hidden(jnp.tanh(h)))
        pred = self.head(h).reshape(-1, cfg.action_horizon, cfg.action_dim)
        target = batch["actions"]
        if train:
            key = jax.random.wrap_key_data(rng) if rng.dtype == jnp.uint32 else rng
            target = target + 0.01 * jax.random.normal(key, target.shape)
        mask = batch["action_mask"].astype(jnp.float32)
        err = jnp.square(pred - target) * mask
        return jnp.sum(err) / jnp.maximum(jnp.sum(mask), 1.0)


def make_device_batch(
    rng: np.random.Generator, domain: int, b: int, cfg: ToyModelConfig
) -> dict[str, np.ndarray]:
    """One device's one-domain rows."""
    state = rng.normal(size=(b, OBS_DIM)).astype(np.float32)
    out: dict[str, np.ndarray] = {"state": state}
    signal = state[:, :1].repeat(cfg.action_horizon * cfg.action_dim, 1)
    for key, dim in SENSORS.items():
        present = key in DOMAINS[domain]
        x = rng.normal(size=(b, dim)).astype(np.float32) if present else np.zeros((b, dim), np.float32)
        out[f"tactile/{key}"] = x
        out[f"tactile_present/{key}"] = np.full((b,), present)
        if present:
            signal = signal + 0.5 * np.tanh(x[:, :1])
    actions = np.sin(signal + domain).reshape(b, cfg.action_horizon, cfg.action_dim).astype(np.float32)
    mask = np.ones((b, cfg.action_horizon, cfg.action_dim), bool)
    mask[:, :, cfg.action_dim - 1 - domain :] = False  # domains use different action dims
    out["actions"] = actions
    out["action_mask"] = mask
    out["domain_id"] = np.full((b,), domain, np.int32)
    return out


def stack(batches: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}


class ToyIterator:
    """Round-robin domains over devices (FTP-1's DomainBatchSampler dealing); state = batches served."""

    domain_names = DOMAIN_NAMES

    def __init__(
        self,
        local_batch: int,
        num_local: int,
        seed: int,
        process_index: int = 0,
        num_devices: int | None = None,
        cfg: ToyModelConfig | None = None,
        nan_at: int | None = None,
        bad_value: float = np.nan,
    ):
        self.local_batch, self.num_local, self.seed = local_batch, num_local, seed
        self.process_index = process_index
        self.num_devices = num_devices or num_local
        self.cfg = cfg or ToyModelConfig(action_dim=120, action_horizon=4)
        self.nan_at = nan_at
        self.bad_value = bad_value
        self.served = 0

    def __iter__(self) -> ToyIterator:
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        n = self.served
        rows = []
        for local in range(self.num_local):
            d = self.process_index * self.num_local + local
            domain = (n * self.num_devices + d) % len(DOMAINS)
            rng = np.random.default_rng([self.seed, n, d])
            rows.append(make_device_batch(rng, domain, self.local_batch, self.cfg))
        batch = stack(rows)
        if self.nan_at is not None and n == self.nan_at:
            batch["state"][: self.local_batch] = self.bad_value
        self.served += 1
        return batch

    def get_state(self) -> dict[str, Any]:
        return {"served": self.served, "seed": self.seed}

    def set_state(self, state: dict[str, Any]) -> None:
        if state["seed"] != self.seed:
            raise ValueError(
                f"iterator state is for seed {state['seed']}, this iterator has seed {self.seed}"
            )
        self.served = int(state["served"])

    def norm_stats(self) -> dict[str, Any]:
        return {"toy": {"mean": [0.0], "std": [1.0]}}
