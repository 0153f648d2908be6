"""Model configuration: one frozen dataclass for every variant, and named presets as TOML in ``configs/models/``.

Variants are the same code with different parts switched on:

| variant       | suffix (action expert input)        | time conditioning       | tactile                          |
|---------------|-------------------------------------|-------------------------|----------------------------------|
| ``pi0``       | state token + action tokens          | MLP mixed into tokens   | none                             |
| ``pi05``      | action tokens                        | adaRMS (width W)        | none                             |
| ``ftp1``      | action tokens                        | adaRMS [LN(state)|LN(t)] | tokens -> a tactile expert       |
| ``tactile_vla``| action tokens                       | adaRMS [LN(state)|LN(t)] | tokens projected into the prefix |
"""

from __future__ import annotations

import dataclasses
from typing import Any

from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models import gemma
from ftp1_jax.models import siglip
from ftp1_jax.models.lora import LoRAConfig
from ftp1_jax.models.vit import ViTGeometry
from ftp1_jax.shared.configs import config_dir
from ftp1_jax.shared.presets import deep_merge
from ftp1_jax.shared.presets import load_preset
from ftp1_jax.shared.presets import preset_names

VARIANTS = ("pi0", "pi05", "ftp1", "tactile_vla")
# ModelConfig.t3: required keys (the per-sensor encoder's geometry; width is shared with the trunk, which FTP-1 feeds
# the encoder tokens without a projection), then the optional trunk keys (default: the encoder's value).
T3_KEYS = ("width", "num_heads", "mlp_dim", "encoder_depth", "trunk_depth", "patch")
T3_OPTIONAL_KEYS = ("trunk_num_heads", "trunk_mlp_dim")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything needed to build a model. Geometry fields take a variant name or an explicit dict."""

    variant: str = "pi05"
    vlm_variant: Any = "gemma_2b"
    action_expert_variant: Any = "gemma_300m"
    tactile_expert_variant: Any = "gemma_small"
    siglip_variant: str = "So400m/14"
    siglip_overrides: dict = dataclasses.field(default_factory=dict)
    image_size: int = 224
    image_keys: tuple[str, ...] = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
    action_dim: int = 32
    action_horizon: int = 50
    max_token_len: int | None = None
    vocab_size: int = gemma.PALIGEMMA_VOCAB_SIZE
    # PaliGemma's sentencepiece model (paligemma_tokenizer.model); None: the toy byte tokenizer (toy vocabularies).
    tokenizer_path: str | None = None
    discrete_state_input: bool | None = None
    # FTP-1's ``state_input_mode='adarms'`` (a Fourier state encoder conditioning the action expert). None: by
    # variant (ftp1 and tactile_vla). True on a pi05 model gives it the state the way FTP-1 takes it: the sim's
    # pi05 arm (configs/train/pi05_sim.toml), whose toy byte tokenizer has no discrete-state prompt.
    adarms_state_input: bool | None = None
    state_dim: int | None = None
    dtype: str = "bfloat16"
    remat_policy: str = "nothing_saveable"
    # Training only: (noise, t) draws per example in the flow-matching loss, sharing one prefix/tactile pass
    # (VLA.masked_loss). 1 is openpi's and FTP-1's loss; K > 1 lowers the gradient noise of the action chunk for
    # about K action-expert passes more (docs/training.md, "Flow samples per example").
    train_flow_samples: int = 1
    # Training-time real-time chunking (arXiv 2512.05964, docs/realtime.md): each draw conditions on a clean action
    # prefix of 0 .. rtc_prefix rows (uniform), marked by a learned embedding, with the loss on the other rows only.
    # 0 (the default) is off: FTP-1's loss and parameters unchanged.
    rtc_prefix: int = 0
    # "einsum": openpi's exact attention (parity tests); "xla" / "cudnn": jax.nn.dot_product_attention, the latter a
    # fused kernel on GPU (bf16/fp16 only).
    attention_impl: str = "einsum"
    # Tactile (ftp1 / tactile_vla): the encoders, their token width (None -> tactile expert width, or the VLM width
    # for tactile_vla) and the T3 image-encoder geometry (keys in T3_KEYS; the trunk takes the encoder's heads and
    # MLP width unless the optional trunk_num_heads / trunk_mlp_dim say otherwise, as FTP-1's
    # tactile_tokenizer_config.t3 allows).
    tactile_sensors: tuple[TactileSensor, ...] = ()
    tactile_token_dim: int | None = None
    t3: dict = dataclasses.field(
        default_factory=lambda: {
            "width": 768,
            "num_heads": 12,
            "encoder_depth": 3,
            "trunk_depth": 9,
            "mlp_dim": 3072,
            "patch": 16,
        }
    )
    fourier_dim: int = 8
    # Build the shared T3 image trunk even without an image sensor (None: only when some sensor is of type image),
    # so that a checkpoint's trunk can be kept for sensors added at fine-tuning.
    tactile_shared_trunk: bool | None = None
    # LoRA adapters on some experts' attention / MLP weights (models/lora.py); the default has none.
    lora: LoRAConfig = dataclasses.field(default_factory=LoRAConfig)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown model variant {self.variant!r}; expected one of {VARIANTS}")
        if not isinstance(self.train_flow_samples, int) or self.train_flow_samples < 1:
            raise ValueError(
                f"model config train_flow_samples: expected an int >= 1, found {self.train_flow_samples!r}"
            )
        if self.adarms_state_input and self.variant == "pi0":
            raise ValueError(
                "model config adarms_state_input=true: the pi0 variant has no adaRMS conditioning (its state is a "
                "suffix token); use it with pi05, ftp1 or tactile_vla"
            )
        if isinstance(self.rtc_prefix, bool) or not isinstance(self.rtc_prefix, int) or self.rtc_prefix < 0:
            raise ValueError(f"model config rtc_prefix: expected an int >= 0, found {self.rtc_prefix!r}")
        if self.rtc_prefix >= self.action_horizon:
            raise ValueError(
                f"model config rtc_prefix: expected fewer rows than action_horizon {self.action_horizon}, "
                f"found {self.rtc_prefix}"
            )
        sensors = tuple(
            TactileSensor.from_dict(s, where="model config tactile_sensors") for s in self.tactile_sensors
        )
        object.__setattr__(self, "tactile_sensors", sensors)
        object.__setattr__(self, "image_keys", tuple(self.image_keys))
        _check_t3(self.t3)
        if isinstance(self.lora, dict):
            object.__setattr__(self, "lora", LoRAConfig.from_dict(self.lora))
        if not isinstance(self.lora, LoRAConfig):
            raise ValueError(f"model config lora: expected a LoRA table, found {self.lora!r}")
        names = ["vlm", "tactile", "action"] if self.variant == "ftp1" else ["vlm", "action"]
        unknown = [e for e in self.lora.experts if e not in names]
        if unknown:
            raise ValueError(
                f"lora.experts {unknown}: the {self.variant} model has the experts {names}; pick among those"
            )

    # --- derived -------------------------------------------------------------------------------------------------
    @property
    def has_tactile(self) -> bool:
        return self.variant in ("ftp1", "tactile_vla")

    @property
    def uses_adarms(self) -> bool:
        return self.variant != "pi0"

    @property
    def proprio_in_adarms(self) -> bool:
        """FTP-1's ``state_input_mode='adarms'``: a Fourier state encoder conditions the action expert."""
        if self.adarms_state_input is not None:
            return self.adarms_state_input
        return self.variant in ("ftp1", "tactile_vla")

    @property
    def token_len(self) -> int:
        if self.max_token_len is not None:
            return self.max_token_len
        return 48 if self.variant == "pi0" else 200

    @property
    def use_discrete_state(self) -> bool:
        return self.variant == "pi05" if self.discrete_state_input is None else self.discrete_state_input

    @property
    def vlm(self) -> gemma.GemmaConfig:
        return gemma.get_gemma_config(self.vlm_variant)

    @property
    def action_expert(self) -> gemma.GemmaConfig:
        return gemma.get_gemma_config(self.action_expert_variant)

    @property
    def tactile_expert(self) -> gemma.GemmaConfig:
        return gemma.get_gemma_config(self.tactile_expert_variant)

    @property
    def siglip(self) -> siglip.SiglipConfig:
        return siglip.get_siglip_config(
            self.siglip_variant, image_size=self.image_size, **self.siglip_overrides
        )

    @property
    def t3_encoder(self) -> ViTGeometry:
        """The per-sensor T3 image encoder's geometry, from ``t3`` (its image input: the bank's, per sensor)."""
        t3 = self.t3
        return ViTGeometry(t3["width"], t3["encoder_depth"], t3["num_heads"], t3["mlp_dim"])

    @property
    def t3_trunk(self) -> ViTGeometry:
        """The shared T3 trunk's geometry, from ``t3`` (heads and MLP width default to the encoder's)."""
        t3 = self.t3
        return ViTGeometry(
            t3["width"],
            t3["trunk_depth"],
            t3.get("trunk_num_heads", t3["num_heads"]),
            t3.get("trunk_mlp_dim", t3["mlp_dim"]),
        )

    @property
    def adarms_cond_dim(self) -> int:
        w = self.action_expert.width
        return 2 * w if self.proprio_in_adarms else w

    @property
    def tactile_width(self) -> int:
        if self.tactile_token_dim is not None:
            return self.tactile_token_dim
        return self.tactile_expert.width if self.variant == "ftp1" else self.vlm.width

    def experts(self) -> list[gemma.ExpertSpec]:
        """Expert streams in sequence order: [vlm, (tactile), action]."""
        specs = [gemma.ExpertSpec("vlm", self.vlm)]
        if self.variant == "ftp1":
            specs.append(gemma.ExpertSpec("tactile", self.tactile_expert))
        cond = self.adarms_cond_dim if self.uses_adarms else None
        specs.append(gemma.ExpertSpec("action", self.action_expert, adarms_cond_dim=cond))
        adapted = self.lora.experts if isinstance(self.lora, LoRAConfig) else ()
        return [dataclasses.replace(s, lora=self.lora) if s.name in adapted else s for s in specs]

    # --- construction --------------------------------------------------------------------------------------------
    def create(self, rngs):
        """Build the model (``nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0)))`` for an abstract one)."""
        from ftp1_jax.models.vla import VLA

        return VLA(self, rngs=rngs)

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    def without_lora(self) -> ModelConfig:
        """This config with no adapters: the model that ``lora.merge_lora_params`` of its params fits."""
        return dataclasses.replace(self, lora=dataclasses.replace(self.lora, experts=()))

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """Build from a plain dict (e.g. a TOML table); unknown keys are an error naming them. A ``base`` key names
        a preset that ``d`` is merged over (``shared.presets.deep_merge``, as preset files and training configs)."""
        d = dict(d)
        base = d.pop("base", None)
        if base:
            d = deep_merge(load_preset(config_dir("models"), base, "model config"), d)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown model config field(s) {unknown}; known fields: {sorted(names)}")
        start = cls()
        if isinstance(d.get("lora"), dict):  # a partial table (e.g. one CLI override) keeps the other values
            d["lora"] = LoRAConfig.from_dict(d["lora"], base=start.lora)
        return dataclasses.replace(start, **d)

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["tactile_sensors"] = [s.to_dict() for s in self.tactile_sensors]
        out["image_keys"] = list(self.image_keys)
        return out


def _check_t3(t3: dict) -> None:
    """``ModelConfig.t3`` must have every key of ``T3_KEYS``, only known keys, and positive integer values."""
    missing = [k for k in T3_KEYS if k not in t3]
    unknown = sorted(set(t3) - set(T3_KEYS) - set(T3_OPTIONAL_KEYS))
    if missing or unknown:
        raise ValueError(
            f"ModelConfig.t3: missing keys {missing}, unknown keys {unknown}; expected {list(T3_KEYS)} "
            f"and optionally {list(T3_OPTIONAL_KEYS)}, found {dict(t3)}"
        )
    bad = {k: v for k, v in t3.items() if isinstance(v, bool) or not isinstance(v, int) or v <= 0}
    if bad:
        raise ValueError(f"ModelConfig.t3: values must be positive integers, found {bad}")


def model_config_names() -> list[str]:
    """Names of the model presets in ``configs/models/``."""
    return preset_names(config_dir("models"))


def get_model_config(name: str) -> ModelConfig:
    """Load the named preset ``configs/models/<name>.toml`` (which may set ``base = "<other preset>"``; the base chain
    is merged by ``shared.presets.load_preset``, the loader of every preset)."""
    return ModelConfig.from_dict(load_preset(config_dir("models"), name, "model config"))
