"""Training configuration: a frozen-dataclass schema, named TOML configs with `base` inheritance, and
`--a.b=value` command-line overrides parsed by the schema's field types (the engine: `ftp1_jax.shared.cli`).

Named configs live in `configs/train/<name>.toml`. Each file states only what differs from its `base`.
The `model` and `data` sections are typed by their owners (`ftp1_jax.models.config.ModelConfig` and
`ftp1_jax.data.config.DataConfig`); they are resolved lazily through `SECTION_TYPES`, and a caller (a test,
say) may pass other section types to `get_config`.
"""

from __future__ import annotations

import dataclasses
import importlib
import pathlib
import typing
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

from ftp1_jax.shared import cli as _cli
from ftp1_jax.shared.cli import ConfigError
from ftp1_jax.shared.cli import parse_overrides
from ftp1_jax.shared.configs import config_dir as _locate_config_dir
from ftp1_jax.shared.presets import PresetError
from ftp1_jax.shared.presets import is_preset_path
from ftp1_jax.shared.presets import load_preset
from ftp1_jax.shared.presets import preset_name
from ftp1_jax.shared.presets import preset_names

# Where the owner-typed sections come from ("module:attribute"); one line each to re-point.
SECTION_TYPES: dict[str, str] = {
    "model": "ftp1_jax.models.config:ModelConfig",
    "data": "ftp1_jax.data.config:DataConfig",
}


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """AdamW with PyTorch semantics (per-parameter step counts; untouched parameters are skipped)."""

    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 1e-10
    clip_global_norm: float = 1.0
    # Regexes (re.search on the slash path) of parameters that get no weight decay. FTP-1 decays all.
    no_weight_decay: tuple[str, ...] = ()
    # None disables the EMA copy of the trainable parameters.
    ema_decay: float | None = None
    # Storage dtype of Adam's first moment (as optax's mu_dtype): "bfloat16" saves 2 bytes a parameter
    # (7.3 GB for the full FTP-1); the update itself is computed in float32. The second moment stays float32.
    mu_dtype: str = "float32"


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
    """Linear warmup from 0 to `peak_lr`, then cosine decay to `decay_lr` at `decay_steps`."""

    warmup_steps: int = 1000
    peak_lr: float = 1e-4
    decay_lr: float = 5e-5
    decay_steps: int | None = None  # None: the run's num_train_steps


@dataclasses.dataclass(frozen=True)
class CheckpointConfig:
    save_interval: int = 1000
    max_to_keep: int = 1  # the last K
    keep_period: int | None = 5000  # also keep every step divisible by this
    async_save: bool = True
    export_params: bool = True  # write a params-only export at the end of the run


@dataclasses.dataclass(frozen=True)
class ShardingConfig:
    """A (data, fsdp) mesh and the logical-axis rules that place parameters on it.

    `param_rules`: ordered (regex, axes) pairs matched with re.search against each parameter's slash path;
    the first match wins. `axes` is a comma-separated list of logical axis names, one per array dim ("" or
    "_" for a dim that is never sharded), or "auto" (shard the largest dim divisible by the fsdp size when
    the array has at least `min_shard_bytes`), or "replicated".
    `logical_rules`: (logical axis, mesh axis) pairs; a mesh axis of "" means replicated.
    """

    data: int = -1  # -1: all devices not used by fsdp
    fsdp: int = 1
    compute_dtype: str = "float32"  # dtype of the gathered compute copy of the weights
    # Storage dtype of the parameters that do not train (frozen by init.freeze, or outside LoRA's trainable set).
    # The step casts them to compute_dtype anyway, so "bfloat16" with a bfloat16 compute_dtype loses nothing the
    # step sees and halves their memory; exports are written in float32 either way.
    frozen_dtype: str = "float32"
    distributed: bool = False  # call jax.distributed.initialize() (multi-host)
    min_shard_bytes: int = 4 * 2**20
    param_rules: tuple[tuple[str, str], ...] = ((".*", "auto"),)
    logical_rules: tuple[tuple[str, str], ...] = (
        ("embed", "fsdp"),
        ("mlp", "fsdp"),
        ("heads", ""),
        ("kv_heads", ""),
        ("head_dim", ""),
        ("vocab", "fsdp"),
        ("layers", ""),
        ("tactile_slot", ""),
    )


@dataclasses.dataclass(frozen=True)
class LoggingConfig:
    log_interval: int = 100
    tensorboard: bool = True
    progress_bar: bool = True
    wandb: bool = False
    wandb_project: str = "ftp1_jax"


@dataclasses.dataclass(frozen=True)
class InitConfig:
    """Where the initial weights come from and which parameters train.

    Patterns are regexes matched with re.search against slash paths such as `tactile/encoders/gelsight/...`.
    """

    pi05_checkpoint: str = ""  # pi0.5 weights for the VLM and action expert
    ftp1_checkpoint: str = ""  # an FTP-1 params export (scripts/train.py writes one per run)
    t3_checkpoint: str = ""  # T3 trunk + encoders, for the shared image trunk
    freeze: tuple[str, ...] = ()  # parameters that do not train
    # When non-empty, or when the model has LoRA adapters: only the adapters (models/lora.py) and the parameters
    # matching these patterns train; every other parameter is frozen. Empty without adapters: everything trains.
    trainable: tuple[str, ...] = ()
    reinit: tuple[str, ...] = ()  # parameters kept at their fresh init although a checkpoint has them
    allow_missing: tuple[str, ...] = ()  # parameters a checkpoint may lack (they keep their fresh init)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation in the simulator during training (``ftp1_jax.sim.train_eval``).

    Every ``every`` steps (0: never) and after the last step, the current weights (EMA when enabled) are
    exported to ``<run_dir>/eval/<step>`` and rolled out on ``episodes`` seeded episodes (seeds ``seed`` ..
    ``seed + episodes - 1``, the same at every evaluation) per task; success rates and 95 % intervals go to
    metrics.jsonl and TensorBoard (``eval/<task>/success_rate``). ``tasks`` empty: every training domain
    named ``Sim_<task>``; ``sensor`` empty: the model's sim sensors.
    """

    every: int = 0
    episodes: int = 20
    tasks: tuple[str, ...] = ()
    sensor: str = ""
    seed: int = 1_000_000
    image_size: int = 64
    tactile_size: int = 32
    batch_size: int = 50
    replan_every: int = 8
    keep_exports: bool = False  # keep <run_dir>/eval/<step> after evaluating it


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    name: str
    model: Any
    data: Any
    exp_name: str = "default"
    seed: int = 42
    batch_size: int = 32  # global: num_devices x per-device batch; each device's rows share one domain
    num_train_steps: int = 30_000
    checkpoint_dir: str = ""  # the run directory; "" -> runs/<name>/<exp_name>
    resume: bool = False
    overwrite: bool = False
    optimizer: OptimizerConfig = OptimizerConfig()
    schedule: ScheduleConfig = ScheduleConfig()
    checkpoint: CheckpointConfig = CheckpointConfig()
    sharding: ShardingConfig = ShardingConfig()
    logging: LoggingConfig = LoggingConfig()
    init: InitConfig = InitConfig()
    eval: EvalConfig = EvalConfig()

    def __post_init__(self) -> None:
        if self.resume and self.overwrite:
            raise ConfigError(f"config {self.name!r}: --resume and --overwrite exclude each other; pick one")
        if self.batch_size <= 0 or self.num_train_steps <= 0:
            raise ConfigError(
                f"config {self.name!r}: batch_size and num_train_steps must be positive, found "
                f"batch_size={self.batch_size}, num_train_steps={self.num_train_steps}"
            )

    @property
    def run_dir(self) -> pathlib.Path:
        """The run directory: checkpoints/, metrics.jsonl, tensorboard/, export/."""
        return pathlib.Path(self.checkpoint_dir or f"runs/{self.name}/{self.exp_name}")


# ----------------------------------------------------------------------------------------------------
# Section types


def _import_type(spec: str) -> type:
    module_name, _, attr = spec.partition(":")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"section type {spec!r} is not importable ({err})") from err


def resolve_section_types(section_types: Mapping[str, type] | None = None) -> dict[str, type]:
    """The classes of the owner-typed sections: `section_types` entries win over `SECTION_TYPES`."""
    given = dict(section_types or {})
    return {
        name: given[name] if name in given else _import_type(spec) for name, spec in SECTION_TYPES.items()
    }


def _schema_types(section_types: Mapping[str, type]) -> dict[str, Any]:
    hints = typing.get_type_hints(TrainConfig)
    hints.update(section_types)
    return hints


# ----------------------------------------------------------------------------------------------------
# TOML loading


def available_configs(config_dir: pathlib.Path | None = None) -> list[str]:
    """Names of the TOML configs in `config_dir` (default: the located `configs/train/`)."""
    return preset_names(_train_dir(config_dir))


def _train_dir(config_dir: pathlib.Path | None) -> pathlib.Path:
    return _locate_config_dir("train") if config_dir is None else pathlib.Path(config_dir)


def _load_toml_chain(name: str, config_dir: pathlib.Path) -> dict[str, Any]:
    """The merged tables of `name` and its `base` chain (`shared.presets.load_preset`: the one preset loader, deep
    merge). `name` is a config in `config_dir` or a path to a TOML file (a user's own config)."""
    try:
        return load_preset(config_dir, name, "training config")
    except PresetError as err:
        raise ConfigError(str(err)) from err


# ----------------------------------------------------------------------------------------------------
# Construction (the engine: shared/cli.py)


def field_type(dotted: str, *, section_types: Mapping[str, type] | None = None) -> Any:
    """The annotated type of the config field at `dotted` (e.g. `"checkpoint.save_interval"` -> int);
    an unknown field or a section is a ConfigError."""
    return _cli.field_type_at(dotted.split("."), _schema_types(resolve_section_types(section_types)))


def get_config(
    name: str,
    overrides: Mapping[str, str | None] | None = None,
    *,
    section_types: Mapping[str, type] | None = None,
    config_dir: pathlib.Path | None = None,
) -> TrainConfig:
    """Load `configs/train/<name>.toml`, or the TOML file `name` when it ends in `.toml` (following `base`),
    apply `{"a.b": "value"}` overrides (a None value sets a boolean field to true), validate.

    `config_dir` defaults to the located `configs/train/` (`ftp1_jax.shared.configs.config_dir`)."""
    config_dir = _train_dir(config_dir)
    raw = _load_toml_chain(name, config_dir)
    stem = preset_name(name)
    raw.setdefault("name", stem)
    if raw["name"] != stem:
        where = name if is_preset_path(name) else config_dir / (name + ".toml")
        raise ConfigError(f"{where}: sets name={raw['name']!r}; the name is the file stem")
    resolved = resolve_section_types(section_types)
    schema = _schema_types(resolved)
    raw = _cli.apply_overrides(raw, overrides or {}, schema)
    for section in resolved:
        raw.setdefault(section, {})
    unknown = [k for k in raw if k not in schema]
    if unknown:
        raise _cli.unknown_field("", unknown[0], list(schema))
    kwargs = {k: _cli.coerce(v, schema[k], k) for k, v in raw.items()}
    return TrainConfig(**kwargs)


def parse_cli(
    argv: Sequence[str],
    *,
    section_types: Mapping[str, type] | None = None,
    config_dir: pathlib.Path | None = None,
) -> TrainConfig:
    """`["--config=NAME", "--a.b=v", "--flag", ...]` -> TrainConfig; a bare `--flag` sets a boolean field to
    true (`--flag=true` / `--flag=false` work too), a bare flag on any other field is a ConfigError."""
    overrides = parse_overrides(argv)
    name = overrides.pop("config", None)
    if not name:
        raise ConfigError(f"--config=NAME is required; available: {', '.join(available_configs(config_dir))}")
    return get_config(name, overrides, section_types=section_types, config_dir=config_dir)


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """The resolved config as JSON-able nested dicts (saved beside every checkpoint)."""
    return _cli.to_jsonable(config)
