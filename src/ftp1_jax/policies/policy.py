"""The trained FTP-1 policy: raw robot observation -> transforms -> sampled chunk -> robot actions.

``create_trained_policy(checkpoint_dir, domain=...)`` loads a checkpoint (``policies/checkpoint.py``) into a
``Policy``. ``infer(obs)``: drop the robot's ``ignored_keys`` and validate against ``input_spec``; apply
``transforms.inputs`` (``RobotInputs``, then the training config's own transforms, those the data pipeline applies
to every recorded frame); build the trainer's batch form (``data.trainer_batch``, ``models.batch.tokenize_batch``);
sample (``policies/sampler.py``: ``batch_observation``, the training step's model inputs, then
``VLA.sample_actions``); apply ``transforms.outputs`` (unnormalise, ``RobotOutputs``). Returns numpy
``{"actions": (H, A) float32, "policy_timing": {...}}``.

Real-time chunking (docs/realtime.md): ``infer(obs, prev_actions=..., delay=d)`` samples the chunk that continues
a previous one (robot actions in the new chunk's time frame), its first ``d`` control steps frozen to it and the
overlap guided towards it (``models/rtc.py``); without ``prev_actions`` the sampler is the plain one.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from flax import nnx

from ftp1_jax.data import normalize as norm_lib
from ftp1_jax.data import transforms as data_transforms
from ftp1_jax.data.source import to_model_sample
from ftp1_jax.data.trainer_batch import example_batch
from ftp1_jax.embodiment.schema import TactileGroupSpec
from ftp1_jax.models import batch as model_batch
from ftp1_jax.models import observation as observation_lib
from ftp1_jax.models import rtc as rtc_lib
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.models.observation import Observation
from ftp1_jax.policies import robots as robots_lib
from ftp1_jax.policies import transforms as robot_transforms
from ftp1_jax.policies.base import PolicyInputSpec
from ftp1_jax.policies.base import flatten_observation
from ftp1_jax.policies.base import validate_observation
from ftp1_jax.policies.checkpoint import load_checkpoint_config
from ftp1_jax.policies.checkpoint import resolve_checkpoint
from ftp1_jax.policies.sampler import Sampler
from ftp1_jax.policies.sampler import signature

# load_checkpoint_config is re-exported: scripts/serve_policy.py takes it and create_trained_policy from here.
__all__ = ["Policy", "create_trained_policy", "load_checkpoint_config"]


class Policy:
    """A trained VLA behind the ``BasePolicy`` interface (module docstring). Build with ``create_trained_policy``
    or directly from a model and its domain's stats (tests, benchmarks). ``transforms`` are the training config's
    (``policies.transforms.training_transforms``; from ``image_size`` and ``use_domain_condition`` if not given)."""

    # Row 0 of every chunk is the present state (FTP-1's actions are future states starting with the current
    # frame); an executor that replays set-points drops it (``ftp1_jax.sim.rollout``).
    chunk_starts_at_present = True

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
        transforms: data_transforms.Group | None = None,
        metadata: Mapping[str, Any] | None = None,
        unroll: int | bool = 1,
        precompute: bool = True,
        rtc: rtc_lib.RTCSettings | None = None,
    ):
        cfg: ModelConfig = model.cfg
        # real-time chunking settings (default: training-time RTC for a model trained with rtc_prefix, else guided)
        self.rtc = rtc or rtc_lib.RTCSettings(mode="prefix" if cfg.rtc_prefix else "guided")
        self.cfg, self.domain, self.norm_stats = cfg, domain, list(norm_stats)
        self.layout = robots_lib.get_robot_layout(robot)
        self.sampler = Sampler(model, num_steps=num_steps, unroll=unroll, precompute=precompute, seed=seed)
        self._tokenizer = tokenizer
        inputs = robot_transforms.robot_inputs(cfg, self.layout, tactile_groups or {}, domain, default_prompt)
        cams, groups = inputs.cameras, inputs.groups
        if transforms is None:
            data = {"image_size": image_size, "use_domain_condition": use_domain_condition}
            transforms = robot_transforms.training_transforms(cfg, self.norm_stats, domain=domain, data=data)
        self.transforms = data_transforms.Group(
            (inputs, *transforms.inputs), (*transforms.outputs, robot_transforms.RobotOutputs(self.layout))
        )
        resize = [t for t in transforms.inputs if isinstance(t, data_transforms.ResizeImages)]
        self.camera_size = resize[0].size if resize else (cfg.image_size, cfg.image_size)
        self._input_spec = robot_transforms.robot_input_spec(
            inputs, token_len=cfg.token_len, action_horizon=cfg.action_horizon, action_dim=cfg.action_dim
        )
        self._metadata = {
            "policy": "ftp1_jax.policies.policy.Policy",
            "model_variant": cfg.variant,
            "action_dim": self.action_dim,
            "action_horizon": cfg.action_horizon,
            "unified_action_dim": cfg.action_dim,
            "state_dim": self.layout.state_dim,
            "robot": self.layout.name,
            "domain": domain,
            "image_keys": [name for name, _ in cams],
            "model_image_keys": list(cfg.image_keys),
            "needs_images": self.needs_images,
            "chunk_starts_at_present": self.chunk_starts_at_present,
            "tactile_sensors": self.tactile_sensors,
            "tactile_encoders": [s.key for s in cfg.tactile_sensors],
            "tactile_groups": None if groups is None else {g.name: g.sensor.key for g in groups},
            "num_steps": self.sampler.num_steps,
            "token_len": cfg.token_len,
            "has_tokenizer": tokenizer is not None,
            **dict(metadata or {}),
        }

    # --- BasePolicy -----------------------------------------------------------------------------------------
    @property
    def input_spec(self) -> PolicyInputSpec:
        """The observation ``infer`` accepts (see ``docs/policy.md``)."""
        return self._input_spec

    @property
    def metadata(self) -> dict:
        """Facts sent to clients: action_dim, action_horizon, tactile_sensors, image_keys, needs_images, domain..."""
        return dict(self._metadata)

    @property
    def action_dim(self) -> int:
        """Width of the returned actions (the robot's action vector)."""
        return self.layout.action_dim

    @property
    def action_horizon(self) -> int:
        """Rows H of a returned chunk."""
        return self.cfg.action_horizon

    @property
    def tactile_sensors(self) -> list[str]:
        """Sensor names the checkpoint has encoders for."""
        return sorted({s.sensor for s in self.cfg.tactile_sensors})

    @property
    def needs_images(self) -> bool:
        """Whether the model reads cameras."""
        return bool(self.cfg.image_keys)

    @property
    def num_compiled(self) -> int:
        """Number of input signatures the sampler compiled so far."""
        return self.sampler.num_compiled

    @property
    def trace_count(self) -> int:
        """How often the sample function was traced (once per new input signature)."""
        return self.sampler.trace_count

    # --- transforms -----------------------------------------------------------------------------------------
    def _model_batch(self, flat: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Flat raw observation -> (the trainer's numeric batch form, B = 1; current unified state (120,))."""
        robot_in, *shared = self.transforms.inputs
        example = robot_in(flat)
        unified_state = example["state"][-1]
        example = data_transforms.apply(shared, example)
        robot_transforms.check_encoders(example, self.cfg.tactile_sensors)
        sample = to_model_sample(example, domain=self.domain, domain_id=0, norm_domain=self.domain)
        batch = example_batch(sample, self.cfg.image_keys, self.camera_size)
        if "tokenized_prompt" not in batch and self._tokenizer is None:
            raise ValueError(
                "observation key 'prompt': this policy has no tokenizer (pass tokenizer_path= to "
                "create_trained_policy, or put tokenizer.model in the checkpoint's assets/); send "
                "'tokenized_prompt' and 'tokenized_prompt_mask' instead"
            )
        batch = model_batch.tokenize_batch(batch, self._tokenizer, discrete_state=self.cfg.use_discrete_state)
        return model_batch.numeric_only(batch), unified_state

    def transform(self, obs: Mapping[str, Any]) -> tuple[Observation, np.ndarray]:
        """Validated raw observation -> (the model's ``Observation`` (B = 1), current unified state (120,))."""
        batch, unified_state = self._model_batch(flatten_observation(obs))
        return observation_lib.batch_observation(batch, self.cfg), unified_state

    def robot_actions(self, normed: np.ndarray, unified_state: np.ndarray) -> np.ndarray:
        """Normalised unified chunk (H, 120) -> robot actions (H, A) float32 (``transforms.outputs``)."""
        out = data_transforms.apply(self.transforms.outputs, {"actions": normed, "state": unified_state})
        return out["actions"]

    def _prepare(self, obs: Any, noise: np.ndarray | None) -> tuple[dict, np.ndarray, np.ndarray]:
        """Validate and transform one raw observation -> (model batch (B = 1), unified state (120,), noise
        (1, H, 120) float32: the given one, the observation's ``noise`` key, or drawn from the policy's key)."""
        if not isinstance(obs, Mapping):
            raise ValueError(f"infer: expected an observation dict, found {type(obs).__name__}")
        obs = {k: v for k, v in obs.items() if k not in self.layout.ignored_keys}
        validate_observation(obs, self._input_spec)
        flat = flatten_observation(obs)
        noise = flat.get("noise") if noise is None else noise
        batch, unified_state = self._model_batch(flat)
        if noise is None:
            return batch, unified_state, self.sampler.draw_noise()
        h, d = self.cfg.action_horizon, self.cfg.action_dim
        noise = np.asarray(noise, np.float32)
        if noise.shape not in ((h, d), (1, h, d)):
            raise ValueError(f"infer: noise must have shape ({h}, {d}), found {noise.shape}")
        return batch, unified_state, noise.reshape(1, h, d)

    def _model_prev(
        self, prev_actions: Any, delay: Any, unified_state: np.ndarray, where: str
    ) -> tuple[np.ndarray, int, int, np.ndarray]:
        """A previous chunk in robot actions (n, A), n <= H rows in the new chunk's time frame, and the delay d
        (control steps) -> (normalised unified (H, 120) float32 zero-padded, frozen rows (d, + 1 when chunks start
        at the present), overlap n, dim mask (120,) float32: ``_prev_dims``)."""
        h, a = self.cfg.action_horizon, self.action_dim
        prev = np.asarray(prev_actions, np.float64)
        if prev.ndim != 2 or prev.shape[1] != a or not 1 <= prev.shape[0] <= h:
            raise ValueError(f"{where}: prev_actions must have shape (n <= {h}, {a}), found {prev.shape}")
        if not np.all(np.isfinite(prev)):
            raise ValueError(f"{where}: prev_actions has non-finite values")
        if isinstance(delay, bool) or not isinstance(delay, int | np.integer) or delay < 0:
            raise ValueError(f"{where}: delay must be an int >= 0 (control steps), found {delay!r}")
        frozen = int(delay) + int(self.chunk_starts_at_present)
        if frozen > prev.shape[0]:
            raise ValueError(
                f"{where}: delay {delay} freezes {frozen} rows but prev_actions has only {prev.shape[0]}"
            )
        unified = robots_lib.actions_to_unified(prev, unified_state, self.layout)
        normed = norm_lib.normalize({"actions": unified}, self.norm_stats)["actions"]
        out = np.zeros((h, self.cfg.action_dim), np.float32)
        out[: prev.shape[0]] = normed
        return out, frozen, prev.shape[0], self._prev_dims

    @property
    def _prev_dims(self) -> np.ndarray:
        """(120,) float32: the unified dims a previous chunk defines: the robot's action dims whose norm stats
        round-trip through the norm stats (normalise(unnormalise(y)) == y). Under quantile stats a dim that was
        constant in the data comes back from the robot as that constant, i.e. a clipped normalised value the
        model never produces; freezing or guiding it would push the chunk off the data, so it stays free."""
        if getattr(self, "_prev_dims_cache", None) is None:
            probe = np.tile(np.array([[-0.5], [0.5]]), (1, self.cfg.action_dim))
            raw = norm_lib.unnormalize({"actions": probe}, self.norm_stats)["actions"]
            back = norm_lib.normalize({"actions": raw}, self.norm_stats)["actions"]
            mask = np.all(np.abs(np.asarray(back, np.float64) - probe) < 1e-3, axis=0)
            layout = np.zeros(self.cfg.action_dim, bool)
            layout[list(self.layout.action_dims)] = True
            self._prev_dims_cache = (mask & layout).astype(np.float32)
        return self._prev_dims_cache

    def _prev_chunk(self, parts: Sequence[tuple[np.ndarray, int, int, np.ndarray]]) -> rtc_lib.PrevChunk:
        """Stack per-row ``_model_prev`` results (B rows) into the sampler's ``PrevChunk`` (numpy leaves)."""
        return rtc_lib.PrevChunk(
            actions=np.stack([p[0] for p in parts]),
            delay=np.array([p[1] for p in parts], np.int32),
            overlap=np.array([p[2] for p in parts], np.int32),
            dim_mask=np.stack([p[3] for p in parts]),
        )

    def _no_prev(self) -> tuple[np.ndarray, int, int, np.ndarray]:
        """A batch row without a previous chunk: nothing frozen, nothing guided."""
        d = self.cfg.action_dim
        return np.zeros((self.cfg.action_horizon, d), np.float32), 0, 0, np.zeros(d, np.float32)

    # --- inference ------------------------------------------------------------------------------------------
    def infer(
        self,
        obs: dict,
        *,
        noise: np.ndarray | None = None,
        prev_actions: np.ndarray | None = None,
        delay: int = 0,
        rtc: rtc_lib.RTCSettings | None = None,
    ) -> dict:
        """One raw observation (no batch axis) -> ``{"actions": (H, A) float32, "policy_timing": {...}}``.

        ``noise`` (H, 120) (or the observation key ``noise``) fixes the sampler's initial noise; otherwise it
        is drawn from the policy's key (``seed``), split once per call. ``prev_actions`` (n <= H, A): the previous
        chunk's robot actions for the same control steps as this chunk's rows 0..n-1 (real-time chunking); its
        rows for the first ``delay`` control steps (those that execute before this chunk arrives) are frozen and
        the rest guide the overlap (``rtc``, default the policy's ``self.rtc``). None: the plain sampler.
        """
        t0 = time.perf_counter()
        batch, unified_state, noise = self._prepare(obs, noise)
        prev = None
        if prev_actions is not None:
            prev = self._prev_chunk([self._model_prev(prev_actions, delay, unified_state, "infer")])
        t1 = time.perf_counter()
        normed, compile_ms = self.sampler(batch, noise, prev, rtc or self.rtc)
        t2 = time.perf_counter()
        actions = self.robot_actions(normed[0], unified_state)
        t3 = time.perf_counter()
        timing = {"infer_ms": (t3 - t0) * 1e3, "transform_ms": (t1 - t0 + t3 - t2) * 1e3}
        timing |= {"model_ms": (t2 - t1) * 1e3 - compile_ms, "compile_ms": compile_ms}
        return {"actions": actions, "policy_timing": timing}

    def infer_batch(
        self,
        observations: Sequence[dict],
        *,
        noise: np.ndarray | None = None,
        prev_actions: Sequence[np.ndarray | None] | None = None,
        delays: Sequence[int] | None = None,
        rtc: rtc_lib.RTCSettings | None = None,
    ) -> list[dict]:
        """B raw observations -> B results of ``infer``, sampled in one call of the model at batch B.

        Each observation goes through the same transforms as ``infer``; ``noise`` (B, H, 120) fixes the initial
        noise per row (else each row draws its own, as ``infer`` would). The observations must share one input
        signature (same cameras, tactile groups and prompt length), as a batch of one robot's environments does.
        ``prev_actions`` / ``delays`` (B entries each; a None entry: no previous chunk for that row) are ``infer``'s
        real-time-chunking arguments per row; all rows then go through the RTC sampler.
        """
        if not observations:
            raise ValueError("infer_batch: expected at least one observation, found none")
        if noise is not None and np.shape(noise)[0] != len(observations):
            raise ValueError(
                f"infer_batch: noise has {np.shape(noise)[0]} rows for {len(observations)} observations"
            )
        t0 = time.perf_counter()
        parts = [self._prepare(o, None if noise is None else noise[i]) for i, o in enumerate(observations)]
        if len({signature(p[0]) for p in parts}) != 1:
            raise ValueError(
                "infer_batch: the observations differ in structure (cameras, tactile groups or shapes); "
                "batch only observations of one robot and sensor set"
            )
        batch = jax.tree.map(lambda *xs: np.concatenate(xs), *(p[0] for p in parts))
        prev = None
        if prev_actions is not None:
            if len(prev_actions) != len(observations):
                raise ValueError(
                    f"infer_batch: {len(prev_actions)} prev_actions entries for {len(observations)} observations"
                )
            delays = [0] * len(observations) if delays is None else list(delays)
            if len(delays) != len(observations):
                raise ValueError(f"infer_batch: {len(delays)} delays for {len(observations)} observations")
            prev = self._prev_chunk(
                [
                    self._no_prev()
                    if pa is None
                    else self._model_prev(pa, delays[i], p[1], f"infer_batch row {i}")
                    for i, (pa, p) in enumerate(zip(prev_actions, parts))
                ]
            )
        t1 = time.perf_counter()
        normed, compile_ms = self.sampler(batch, np.concatenate([p[2] for p in parts]), prev, rtc or self.rtc)
        t2 = time.perf_counter()
        out = [{"actions": self.robot_actions(normed[i], p[1])} for i, p in enumerate(parts)]
        timing = {"infer_ms": (time.perf_counter() - t0) * 1e3, "model_ms": (t2 - t1) * 1e3 - compile_ms}
        timing |= {"compile_ms": compile_ms, "batch": len(parts)}
        for o in out:
            o["policy_timing"] = timing
        return out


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
    sentencepiece model (default: ``assets/tokenizer.model`` if present). The transforms are the checkpoint's
    training config's (``training_transforms`` of its data settings).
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
    model = assets.load_model(cfg, dtype)
    cfg = model.cfg
    # The tokenizer training used: sentencepiece when a file is known, the byte tokenizer for toy vocabularies.
    tokenizer = model_batch.make_tokenizer(cfg, tokenizer_path or assets.tokenizer_path)
    return Policy(
        model,
        stats,
        domain=domain,
        robot=layout,
        tokenizer=tokenizer,
        num_steps=num_steps,
        default_prompt=default_prompt,
        seed=seed,
        tactile_groups=assets.tactile_groups,
        transforms=robot_transforms.training_transforms(cfg, stats, domain=domain, data=assets.data),
        metadata={"checkpoint": str(assets.root), "checkpoint_kind": assets.kind, "domains": assets.domains},
    )
