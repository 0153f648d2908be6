"""The trained FTP-1 policy: raw robot observation -> transforms -> sampled chunk -> robot actions.

``create_trained_policy(config, checkpoint_dir, domain=...)`` (or ``create_trained_policy(checkpoint_dir,
domain=...)``) loads a checkpoint and returns a ``Policy`` whose ``infer(obs)`` does, for one example:

1. drop the robot's ``ignored_keys``; validate against ``input_spec`` (the server does the same);
2. cameras -> the training pipeline's size; state (robot layout) -> unified 120-D -> normalised with the
   domain's stats; tactile groups -> encoder shape -> normalised; prompt -> formatted -> tokenised (or
   ``tokenized_prompt`` / ``tokenized_prompt_mask`` given directly);
3. one jitted ``VLA.sample_actions`` per input signature (prefix + tactile KV cache filled once, the action
   expert per Euler step), model state passed as an argument, optional fixed ``noise``;
4. unnormalise the chunk, map it to the robot layout (relative dims + current state) and return numpy
   ``{"actions": (H, A) float32, "policy_timing": {...}}``.

The checkpoint layouts it reads are ``policies/checkpoint.py``'s; LoRA adapters of a training step are merged into
the base weights.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.data import normalize as norm_lib
from ftp1_jax.data.errors import DataError
from ftp1_jax.embodiment.schema import TactileGroupSpec
from ftp1_jax.embodiment.schema import match_sensor
from ftp1_jax.embodiment.unified import NUM_TACTILE_SLOTS
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.models.loading import model_from_params
from ftp1_jax.models.lora import merge_lora_params
from ftp1_jax.models.observation import Observation
from ftp1_jax.models.observation import TactileGroup
from ftp1_jax.policies import robots as robots_lib
from ftp1_jax.policies import transforms as T
from ftp1_jax.policies.base import ArraySpec
from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.policies.base import StringSpec
from ftp1_jax.policies.base import flatten_observation
from ftp1_jax.policies.base import validate_observation
from ftp1_jax.policies.checkpoint import load_checkpoint_config
from ftp1_jax.policies.checkpoint import resolve_checkpoint

# load_checkpoint_config is re-exported: scripts/serve_policy.py takes it and create_trained_policy from here.
__all__ = ["Policy", "create_trained_policy", "load_checkpoint_config"]

logger = logging.getLogger(__name__)

FLOAT_DTYPES = ("float32", "float64")
INT_DTYPES = ("int32", "int64")


# ---------------------------------------------------------------------------------------------------------
# tactile groups


def _resolve_groups(
    cfg: ModelConfig,
    layout: robots_lib.RobotLayout,
    tactile_groups: Mapping[str, Mapping[str, TactileGroupSpec]],
    domain: str,
) -> tuple[TactileGroupSpec, ...] | None:
    """The groups the policy accepts, each with the model's encoder as its sensor, or None (any group: no layout
    groups and no tactile config). The robot's groups come first; else the checkpoint's groups of ``domain``,
    all optional (a missing group leaves its slots empty). An optional robot group the checkpoint cannot
    encode is not offered."""
    if not cfg.has_tactile:
        return ()
    declared = layout.tactile
    if declared is None:
        declared = tuple(tactile_groups.get(domain, {}).values())
        if not declared:
            return None
        where = f"tactile config of domain {domain!r}"
    else:
        where = f"robot {layout.name!r}"
    groups = []
    for g in declared:
        s = g.sensor
        try:
            enc = match_sensor(
                cfg.tactile_sensors, s.sensor, s.type, s.shape, where=f"{where} group {g.name!r}"
            )
        except ValueError:
            if g.required or layout.tactile is None:
                raise
            continue
        groups.append(dataclasses.replace(g, sensor=enc))
    return tuple(groups)


# ---------------------------------------------------------------------------------------------------------
# the policy


def _signature(tree: Any) -> tuple:
    leaves, treedef = jax.tree.flatten(tree)
    return (str(treedef), tuple((tuple(np.shape(x)), np.asarray(x).dtype.str) for x in leaves))


class Policy:
    """A trained VLA behind the ``BasePolicy`` interface (module docstring). Build with ``create_trained_policy``
    or directly from a model and its domain's stats (tests, benchmarks)."""

    def __init__(
        self,
        model: nnx.Module,
        norm_stats: Sequence[norm_lib.NormStats],
        *,
        domain: str,
        robot: str | robots_lib.RobotLayout | Mapping[str, Any] | None = None,
        tokenizer: Any = None,
        num_steps: int = 10,
        default_prompt: str | None = None,
        seed: int = 0,
        image_size: tuple[int, int] | None = None,
        use_domain_condition: bool = False,
        tactile_groups: Mapping[str, Mapping[str, TactileGroupSpec]] | None = None,
        metadata: Mapping[str, Any] | None = None,
        unroll: int | bool = 1,
        precompute: bool = True,
    ):
        cfg: ModelConfig = model.cfg
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, found {num_steps}")
        self.cfg = cfg
        self.layout = robots_lib.get_robot_layout(robot)
        self.domain = domain
        self.norm_stats = list(norm_stats)
        self.num_steps = int(num_steps)
        self.unroll = unroll  # the sampler's step-loop options (VLA.denoise)
        self.precompute = bool(precompute)
        self.default_prompt = default_prompt
        self.use_domain_condition = bool(use_domain_condition)
        self.camera_size = tuple(image_size or (cfg.image_size, cfg.image_size))
        self._tokenizer = tokenizer
        self._graphdef, self._state = nnx.split(model)
        self._rng = jax.random.key(seed)
        self._groups = _resolve_groups(cfg, self.layout, tactile_groups or {}, domain)
        cams = self.layout.cameras
        if cams is None:
            cams = tuple((k[:-2] if k.endswith("_0") else k, k) for k in cfg.image_keys)
        unknown = [m for _, m in cams if m not in cfg.image_keys]
        if unknown:
            raise ValueError(
                f"robot {self.layout.name!r}: cameras map to {unknown}, which are not model image keys "
                f"{list(cfg.image_keys)}"
            )
        self._cameras = cams
        self._compiled: dict[tuple, Any] = {}
        self.trace_count = 0  # how often the sample function was traced (one per new input signature)
        self._noise_fn = jax.jit(
            lambda key: jax.random.normal(key, (1, cfg.action_horizon, cfg.action_dim), jnp.float32)
        )
        self._sample_fn = jax.jit(self._sample)
        self._input_spec = self._make_input_spec()
        self._metadata = self._make_metadata(metadata or {})

    # --- BasePolicy -----------------------------------------------------------------------------------------
    @property
    def input_spec(self) -> PolicyInputSpec:
        """The observation ``infer`` accepts (see ``docs/policy.md``)."""
        return self._input_spec

    @property
    def metadata(self) -> dict:
        """Facts sent to clients: action_dim, action_horizon, tactile_sensors, image_keys, needs_images, domain..."""
        return dict(self._metadata)

    # Row 0 of every chunk is the present state (FTP-1's actions are future states starting with the current
    # frame); an executor that replays set-points drops it (``ftp1_jax.sim.rollout``).
    chunk_starts_at_present = True

    @property
    def action_dim(self) -> int:
        """Width of the returned actions (the robot's action vector)."""
        return self.layout.action_dim

    @property
    def action_horizon(self) -> int:
        return self.cfg.action_horizon

    @property
    def tactile_sensors(self) -> list[str]:
        """Sensor names the checkpoint has encoders for."""
        return sorted({s.sensor for s in self.cfg.tactile_sensors})

    @property
    def needs_images(self) -> bool:
        return bool(self.cfg.image_keys)

    def _make_input_spec(self) -> PolicyInputSpec:
        fields: dict[str, Any] = {}
        for name, _ in self._cameras:
            fields[f"images/{name}"] = ArraySpec((None, None, 3), ("uint8",))
        fields["state"] = ArraySpec((self.layout.state_dim,), FLOAT_DTYPES)
        fields["prompt"] = StringSpec(required=False, label="prompt")
        fields["tokenized_prompt"] = ArraySpec((self.cfg.token_len,), INT_DTYPES, required=False)
        fields["tokenized_prompt_mask"] = ArraySpec((self.cfg.token_len,), ("bool",), required=False)
        fields["noise"] = ArraySpec(
            (self.cfg.action_horizon, self.cfg.action_dim), FLOAT_DTYPES, required=False
        )
        for g in self._groups or ():
            n, enc = len(g.areas), g.sensor
            shape = (n, None, None, 3) if enc.type == "image" and len(enc.shape) == 3 else (n, *enc.shape)
            if enc.type == "image" and len(enc.shape) == 2:
                shape = (n, None, None)
            dtypes = ("uint8", *FLOAT_DTYPES) if enc.type == "image" else (*FLOAT_DTYPES, "bool", *INT_DTYPES)
            fields[f"tactile/{g.name}"] = ArraySpec(shape, dtypes, required=g.required)
            fields[f"tactile_area/{g.name}"] = ArraySpec((n,), INT_DTYPES, required=False)
            fields[f"tactile_sensor/{g.name}"] = StringSpec(frozenset({enc.sensor}), "sensor", required=False)
            fields[f"tactile_type/{g.name}"] = StringSpec(
                frozenset({enc.type}), "tactile type", required=False
            )
        return PolicyInputSpec(fields=fields, allow_extra=self._groups is None)

    def _make_metadata(self, extra: Mapping[str, Any]) -> dict:
        groups = None if self._groups is None else {g.name: g.sensor.key for g in self._groups}
        return {
            "policy": "ftp1_jax.policies.policy.Policy",
            "model_variant": self.cfg.variant,
            "action_dim": self.action_dim,
            "action_horizon": self.cfg.action_horizon,
            "unified_action_dim": self.cfg.action_dim,
            "state_dim": self.layout.state_dim,
            "robot": self.layout.name,
            "domain": self.domain,
            "image_keys": [name for name, _ in self._cameras],
            "model_image_keys": list(self.cfg.image_keys),
            "needs_images": self.needs_images,
            "tactile_sensors": self.tactile_sensors,
            "tactile_encoders": [s.key for s in self.cfg.tactile_sensors],
            "tactile_groups": groups,
            "num_steps": self.num_steps,
            "token_len": self.cfg.token_len,
            "has_tokenizer": self._tokenizer is not None,
            **dict(extra),
        }

    # --- transforms -----------------------------------------------------------------------------------------
    def _prompt_tokens(
        self, flat: Mapping[str, Any], norm_state: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        if "tokenized_prompt" in flat or "tokenized_prompt_mask" in flat:
            if "tokenized_prompt" not in flat or "tokenized_prompt_mask" not in flat:
                raise ValueError(
                    "observation: 'tokenized_prompt' and 'tokenized_prompt_mask' must be given together "
                    f"(found only {'tokenized_prompt' if 'tokenized_prompt' in flat else 'tokenized_prompt_mask'})"
                )
            return np.asarray(flat["tokenized_prompt"], np.int32), np.asarray(
                flat["tokenized_prompt_mask"], bool
            )
        text = flat.get("prompt", self.default_prompt)
        if text is None:
            raise ValueError(
                "observation: expected 'prompt' (or 'tokenized_prompt' + 'tokenized_prompt_mask'); found neither, "
                "and the policy has no default_prompt"
            )
        if isinstance(text, np.ndarray):
            text = str(text.reshape(-1)[0]) if text.size else ""
        if self._tokenizer is None:
            raise ValueError(
                "observation key 'prompt': this policy has no tokenizer (pass tokenizer_path= to "
                "create_trained_policy, or put tokenizer.model in the checkpoint's assets/); send "
                "'tokenized_prompt' and 'tokenized_prompt_mask' instead"
            )
        prompt = T.format_prompt(text, domain=self.domain, use_domain_condition=self.use_domain_condition)
        state = norm_state.reshape(-1) if self.cfg.use_discrete_state else None
        ids, mask = self._tokenizer.tokenize(prompt, state)
        return np.asarray(ids, np.int32), np.asarray(mask, bool)

    def _tactile(self, flat: Mapping[str, Any]) -> dict[str, TactileGroup]:
        names = sorted({k.split("/", 1)[1] for k in flat if k.startswith("tactile/")})
        resolved = {g.name: g for g in self._groups or ()}
        out = {}
        for name in names:
            where = f"observation key 'tactile/{name}'"
            values = np.asarray(flat[f"tactile/{name}"])
            sensor = flat.get(f"tactile_sensor/{name}")
            sensor = None if sensor is None else str(np.asarray(sensor).reshape(-1)[0])
            ttype = flat.get(f"tactile_type/{name}")
            ttype = None if ttype is None else str(np.asarray(ttype).reshape(-1)[0])
            if name in resolved:
                enc, default_areas = resolved[name].sensor, resolved[name].areas
            else:
                if sensor is None:
                    raise ValueError(
                        f"{where}: 'tactile_sensor/{name}' is required for a group the policy does not know"
                    )
                shape = values.shape[1:]
                enc = match_sensor(
                    self.cfg.tactile_sensors, sensor, ttype, shape if ttype != "image" else None, where=where
                )
                default_areas = None
            if ttype is not None and ttype != enc.type:
                raise ValueError(
                    f"{where}: tactile_type {ttype!r} does not match the encoder {enc.key} ({enc.type})"
                )
            areas = flat.get(f"tactile_area/{name}", default_areas)
            areas = None if areas is None else np.asarray(areas).reshape(-1)
            if areas is None or areas.size == 0 or areas.dtype.kind not in "iu":
                raise ValueError(
                    f"{where}: 'tactile_area/{name}' (function-area slots, one per area) is required"
                )
            if values.ndim < 1 or values.shape[0] != areas.size:
                raise ValueError(
                    f"{where}: expected {areas.size} areas (one per slot {areas.tolist()}) on axis 0, found shape {values.shape}"
                )
            if areas.min() < 0 or areas.max() >= NUM_TACTILE_SLOTS:
                raise ValueError(
                    f"observation key 'tactile_area/{name}': slots must be in 0..{NUM_TACTILE_SLOTS - 1}, "
                    f"found {areas.tolist()}"
                )
            if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
                raise ValueError(f"{where}: non-finite values")
            v = T.prepare_tactile(values, enc, where)
            try:
                v = T.normalize_tactile(v, enc.key, self.norm_stats)
            except DataError as err:
                raise ValueError(f"{where}: {err}") from err
            out[name] = TactileGroup(enc.key, v[None], areas.astype(np.int32)[None], np.ones((1,), bool))
        return out

    def transform(self, obs: Mapping[str, Any]) -> tuple[Observation, np.ndarray]:
        """Validated raw observation -> (batched numpy ``Observation`` (B = 1), current unified state (120,))."""
        flat = flatten_observation(obs)
        state = np.asarray(flat["state"], np.float64)
        if not np.all(np.isfinite(state)):
            raise ValueError(
                f"observation key 'state': non-finite values at {np.flatnonzero(~np.isfinite(state)).tolist()}"
            )
        unified_state = robots_lib.state_to_unified(state, self.layout)
        norm_state = T.normalize_state(unified_state[None], self.norm_stats)  # (T=1, 120)
        images, masks = {}, {}
        for name, key in self._cameras:
            images[key] = T.resize_camera(
                flat[f"images/{name}"], self.camera_size, f"observation key 'images/{name}'"
            )[None]
            masks[key] = np.ones((1,), bool)
        for key in self.cfg.image_keys:
            if key not in images:  # a model camera this robot does not have: black and masked out
                images[key] = np.zeros((1, *self.camera_size, 3), np.uint8)
                masks[key] = np.zeros((1,), bool)
        ids, mask = self._prompt_tokens(flat, norm_state)
        observation = Observation(
            images=images,
            image_masks=masks,
            state=norm_state[None],
            tokenized_prompt=ids[None],
            tokenized_prompt_mask=mask[None],
            tactile=self._tactile(flat),
        )
        return observation, unified_state

    # --- sampling -------------------------------------------------------------------------------------------
    def _sample(self, state: nnx.State, obs: Observation, noise: jax.Array) -> jax.Array:
        self.trace_count += 1
        model = nnx.merge(self._graphdef, state)
        return model.sample_actions(
            jax.random.key(0),
            obs,
            num_steps=self.num_steps,
            noise=noise,
            unroll=self.unroll,
            precompute=self.precompute,
        )

    def _compiled_for(self, obs: Observation, noise: np.ndarray) -> tuple[Any, float]:
        sig = _signature((obs, noise))
        fn = self._compiled.get(sig)
        if fn is not None:
            return fn, 0.0
        t0 = time.perf_counter()
        fn = self._sample_fn.lower(self._state, obs, noise).compile()
        self._compiled[sig] = fn
        ms = (time.perf_counter() - t0) * 1e3
        logger.info("compiled the sample function for a new input signature in %.0f ms", ms)
        return fn, ms

    @property
    def num_compiled(self) -> int:
        """Number of input signatures compiled so far."""
        return len(self._compiled)

    def _prepare(self, obs: Any, noise: np.ndarray | None) -> tuple[Observation, np.ndarray, np.ndarray]:
        """Validate and transform one raw observation -> (Observation (B = 1), unified state (120,), noise
        (1, H, 120) float32: the given one, the observation's ``noise`` key, or drawn from the policy's key)."""
        if not isinstance(obs, Mapping):
            raise ValueError(f"infer: expected an observation dict, found {type(obs).__name__}")
        obs = {k: v for k, v in obs.items() if k not in self.layout.ignored_keys}
        validate_observation(obs, self._input_spec)
        flat = flatten_observation(obs)
        noise = flat.get("noise") if noise is None else noise
        observation, unified_state = self.transform(obs)
        h, d = self.cfg.action_horizon, self.cfg.action_dim
        if noise is None:
            self._rng, key = jax.random.split(self._rng)
            noise = np.asarray(self._noise_fn(key))
        else:
            noise = np.asarray(noise, np.float32)
            if noise.shape not in ((h, d), (1, h, d)):
                raise ValueError(f"infer: noise must have shape ({h}, {d}), found {noise.shape}")
            noise = noise.reshape(1, h, d)
        return observation, unified_state, noise

    def robot_actions(self, normed: np.ndarray, unified_state: np.ndarray) -> np.ndarray:
        """Normalised unified chunk (H, 120) -> robot actions (H, A) float32."""
        actions = T.unnormalize_actions(normed, self.norm_stats)
        return robots_lib.unified_to_actions(actions, unified_state, self.layout).astype(np.float32)

    def infer(self, obs: dict, *, noise: np.ndarray | None = None) -> dict:
        """One raw observation (no batch axis) -> ``{"actions": (H, A) float32, "policy_timing": {...}}``.

        ``noise`` (H, 120) (or the observation key ``noise``) fixes the sampler's initial noise; otherwise it
        is drawn from the policy's key (``seed``), split once per call.
        """
        t0 = time.perf_counter()
        observation, unified_state, noise = self._prepare(obs, noise)
        t1 = time.perf_counter()
        fn, compile_ms = self._compiled_for(observation, noise)
        t2 = time.perf_counter()
        normed = np.asarray(fn(self._state, observation, noise))[0]
        t3 = time.perf_counter()
        robot_actions = self.robot_actions(normed, unified_state)
        t4 = time.perf_counter()
        return {
            "actions": robot_actions,
            "policy_timing": {
                "infer_ms": (t4 - t0) * 1e3,
                "transform_ms": (t1 - t0 + t4 - t3) * 1e3,
                "model_ms": (t3 - t2) * 1e3,
                "compile_ms": compile_ms,
            },
        }

    def infer_batch(self, observations: Sequence[dict], *, noise: np.ndarray | None = None) -> list[dict]:
        """B raw observations -> B results of ``infer``, sampled in one call of the model at batch B.

        Each observation goes through the same transforms as ``infer``; ``noise`` (B, H, 120) fixes the initial
        noise per row (else each row draws its own, as ``infer`` would). The observations must share one input
        signature (same cameras, tactile groups and prompt length), as a batch of one robot's environments does.
        """
        if not observations:
            raise ValueError("infer_batch: expected at least one observation, found none")
        if noise is not None and np.shape(noise)[0] != len(observations):
            raise ValueError(
                f"infer_batch: noise has {np.shape(noise)[0]} rows for {len(observations)} observations"
            )
        t0 = time.perf_counter()
        parts = [self._prepare(o, None if noise is None else noise[i]) for i, o in enumerate(observations)]
        sigs = {_signature(p[0]) for p in parts}
        if len(sigs) != 1:
            raise ValueError(
                "infer_batch: the observations differ in structure (cameras, tactile groups or shapes); "
                "batch only observations of one robot and sensor set"
            )
        observation = jax.tree.map(lambda *xs: np.concatenate(xs), *(p[0] for p in parts))
        batch_noise = np.concatenate([p[2] for p in parts])
        fn, compile_ms = self._compiled_for(observation, batch_noise)
        t1 = time.perf_counter()
        normed = np.asarray(fn(self._state, observation, batch_noise))
        t2 = time.perf_counter()
        out = [{"actions": self.robot_actions(normed[i], p[1])} for i, p in enumerate(parts)]
        timing = {
            "infer_ms": (time.perf_counter() - t0) * 1e3,
            "model_ms": (t2 - t1) * 1e3,
            "compile_ms": compile_ms,
            "batch": len(parts),
        }
        for o in out:
            o["policy_timing"] = timing
        return out


# ---------------------------------------------------------------------------------------------------------
# construction


def create_trained_policy(
    config: ModelConfig | str | os.PathLike,
    checkpoint_dir: str | os.PathLike | None = None,
    *,
    domain: str | None = None,
    tokenizer_path: str | os.PathLike | None = None,
    num_steps: int = 10,
    dtype: str | None = None,
    robot: str | robots_lib.RobotLayout | Mapping[str, Any] | None = None,
    default_prompt: str | None = None,
    seed: int = 0,
) -> Policy:
    """Load a checkpoint (any layout of ``resolve_checkpoint``) into a ``Policy``.

    ``create_trained_policy(config, dir, domain=D)`` uses ``config`` (e.g. ``load_checkpoint_config(dir)``);
    ``create_trained_policy(dir, domain=D)`` reads it from the assets. ``domain`` picks the norm stats (None:
    the only one); ``robot`` a layout (name in ``configs/robots/``, a ``RobotLayout`` or dict; None: identity);
    ``dtype`` (e.g. ``"bfloat16"``) sets the compute dtype and casts the parameters; ``tokenizer_path`` a
    sentencepiece model (default: ``assets/tokenizer.model`` if present).
    """
    if checkpoint_dir is None:
        if isinstance(config, ModelConfig):
            raise TypeError("create_trained_policy(config, checkpoint_dir, ...): checkpoint_dir is missing")
        checkpoint_dir, config = config, None
    layout = robots_lib.get_robot_layout(robot)  # fail on a bad robot before loading weights
    assets = resolve_checkpoint(checkpoint_dir)
    cfg = assets.config if config is None else config
    if not isinstance(cfg, ModelConfig):
        raise TypeError(f"create_trained_policy: expected a ModelConfig, found {type(cfg).__name__}")
    domain, stats = assets.stats_for(domain)
    if dtype is not None:
        cfg = cfg.replace(dtype=str(jnp.dtype(dtype)))
    params = assets.load_params()
    if cfg.lora.active:  # a LoRA training step: serve the merged weights (exports are merged already)
        params = merge_lora_params(params, cfg.lora)
        cfg = cfg.without_lora()
    model = model_from_params(cfg, params, dtype=None if dtype is None else jnp.dtype(dtype))
    from ftp1_jax.models.batch import make_tokenizer

    # The tokenizer training used: sentencepiece when a file is known, the byte tokenizer for toy vocabularies.
    tokenizer = make_tokenizer(cfg, tokenizer_path or assets.tokenizer_path)
    return Policy(
        model,
        stats,
        domain=domain,
        robot=layout,
        tokenizer=tokenizer,
        num_steps=num_steps,
        default_prompt=default_prompt,
        seed=seed,
        image_size=assets.data["image_size"],
        use_domain_condition=assets.data["use_domain_condition"],
        tactile_groups=assets.tactile_groups,
        metadata={"checkpoint": str(assets.root), "checkpoint_kind": assets.kind, "domains": assets.domains},
    )
