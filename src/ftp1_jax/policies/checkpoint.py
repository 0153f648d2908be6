"""Checkpoint layouts the policy reads: find the layout of a directory, read its model config, norm stats, tactile
input config, data settings and tokenizer, and load its parameters.

Layouts (``resolve_checkpoint``):

- policy format (``convert_ftp1_checkpoint``): ``DIR/params/`` + ``DIR/assets/{model_config.json,
  normalization/<domain>/independent_norm_stats_*.json, normalization/share_norm_stats_*.json,
  train_config.json, tactile_input_config_file.json}``;
- a training params export ``<run>/export/{params, assets/config.json, assets/norm_stats.json, export.json}``;
- a training step ``<run>/checkpoints/<step>/{params, ema, assets}`` (EMA values replace the trained params);
- a run directory ``<run>/`` (its export, else its newest step).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
from flax import nnx

from ftp1_jax.data import normalize as norm_lib
from ftp1_jax.data.errors import DataError
from ftp1_jax.embodiment.schema import TactileGroupSpec
from ftp1_jax.embodiment.schema import parse_tactile_input_config
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.models.loading import model_from_params
from ftp1_jax.models.lora import merge_lora_params
from ftp1_jax.shared import params_io

TOKENIZER_FILES = ("tokenizer.model", "paligemma_tokenizer.model")
TACTILE_CONFIG_FILES = ("tactile_input_config_file.json", "tactile_input_config.json")


class CheckpointError(ValueError):
    """A checkpoint directory is missing something the policy needs; the message names the path."""


@dataclasses.dataclass(frozen=True)
class CheckpointAssets:
    """What the policy reads from a checkpoint (see the module docstring for the layouts).

    Attributes:
      root: the resolved directory holding ``params/``.
      kind: ``policy`` | ``export`` | ``train_step``.
      config: the model config saved with the checkpoint.
      norm_stats: {domain: [per-domain NormStats, shared NormStats]}.
      tactile_groups: {domain: {group name: TactileGroupSpec}} from the tactile input config (may be empty).
      data: data settings the transforms are built from (``_data_settings``): ``image_size`` (h, w),
        ``use_domain_condition``, and ``tactile_image_size``, ``tactile_images_on_device`` when saved.
      tokenizer_path: a sentencepiece model found in the assets, or None.
    """

    root: pathlib.Path
    kind: str
    config: ModelConfig
    norm_stats: dict[str, list[norm_lib.NormStats]]
    tactile_groups: dict[str, dict[str, TactileGroupSpec]]
    data: dict[str, Any]
    tokenizer_path: pathlib.Path | None

    @property
    def domains(self) -> list[str]:
        """The normalisation domains the checkpoint has stats for, sorted."""
        return sorted(self.norm_stats)

    def stats_for(self, domain: str | None) -> tuple[str, list[norm_lib.NormStats]]:
        """(domain, its stats); ``None`` picks the only domain. Unknown domains list the known ones."""
        if domain is None:
            if len(self.norm_stats) != 1:
                raise CheckpointError(
                    f"{self.root}: pass domain=...; the checkpoint has norm stats for {self.domains}"
                )
            domain = self.domains[0]
        if domain not in self.norm_stats:
            where = self.root / "assets" / ("normalization" if self.kind == "policy" else "norm_stats.json")
            raise CheckpointError(
                f"unknown domain {domain!r}: {where} has norm stats for the domains {self.domains}"
            )
        return domain, self.norm_stats[domain]

    def load_params(self) -> dict:
        """The parameter tree (nested dict of numpy arrays); EMA values replace trained ones in a step."""
        params = _read_params(self.root / "params")
        if self.kind == "train_step" and (self.root / "ema").is_dir():
            flat = params_io.flatten(params)
            flat.update(params_io.flatten(_read_params(self.root / "ema")))
            params = params_io.unflatten(flat)
        return params

    def load_model(self, cfg: ModelConfig, dtype: str | None = None) -> nnx.Module:
        """``cfg``'s model filled with ``load_params``: a LoRA step's adapters merged into the base weights (the
        served ``model.cfg`` has none); ``dtype`` (e.g. ``"bfloat16"``) sets the compute dtype and casts the
        parameters."""
        if dtype is not None:
            cfg = cfg.replace(dtype=str(jnp.dtype(dtype)))
        params = self.load_params()
        if cfg.lora.active:  # a LoRA training step: serve the merged weights (exports are merged already)
            params = merge_lora_params(params, cfg.lora)
            cfg = cfg.without_lora()
        return model_from_params(cfg, params, dtype=None if dtype is None else jnp.dtype(dtype))


def _read_params(path: pathlib.Path) -> dict:
    if not path.is_dir():
        raise CheckpointError(f"no parameter checkpoint at {path}")
    tree = params_io.read_orbax_tree(path)
    if set(tree) == {"params"}:  # the policy layout wraps the tree in one item
        tree = tree["params"]
    return params_io.unflatten(params_io.strip_value_level(params_io.flatten(tree)))


def _read_json(path: pathlib.Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CheckpointError(f"cannot read {path}: {err}") from err


def _policy_norm_stats(
    assets: pathlib.Path, train_cfg: Mapping[str, Any]
) -> dict[str, list[norm_lib.NormStats]]:
    """Stats of every domain folder in ``assets/normalization`` (file names from train_config.json, else the
    single ``independent_norm_stats_*.json`` of each folder)."""
    norm_dir = assets / "normalization"
    if not norm_dir.is_dir():
        if (assets / "norm_stats.json").is_file():
            return _export_norm_stats(assets / "norm_stats.json")
        raise CheckpointError(f"no normalisation stats: {norm_dir} is missing")
    out: dict[str, list[norm_lib.NormStats]] = {}
    for sub in sorted(p for p in norm_dir.iterdir() if p.is_dir()):
        if "norm_type" in train_cfg:
            ind, share = norm_lib.stats_file_names(
                train_cfg.get("independent_norm_mode", "all"),
                bool(train_cfg.get("norm_time_dim", False)),
                train_cfg["norm_type"],
            )
        else:
            found = sorted(sub.glob("independent_norm_stats_*.json"))
            if len(found) != 1:
                if not found:
                    continue
                raise CheckpointError(
                    f"{sub}: several stats files {[p.name for p in found]} and no train_config.json naming one"
                )
            ind = found[0].name
            share = ind.replace("independent_norm_stats_", "share_norm_stats_")
        if not (sub / ind).is_file():
            continue
        shared = norm_dir / share
        try:
            first = norm_lib.NormStats.load(sub / ind)
            second = (
                norm_lib.NormStats.load(shared)
                if shared.is_file()
                else norm_lib.NormStats.empty(first.norm_type, first.norm_time_dim)
            )
        except DataError as err:
            raise CheckpointError(str(err)) from err
        out[sub.name] = [first, second]
    if not out:
        raise CheckpointError(f"{norm_dir} holds no <domain>/independent_norm_stats_*.json")
    return out


def _export_norm_stats(path: pathlib.Path) -> dict[str, list[norm_lib.NormStats]]:
    """The training export's ``assets/norm_stats.json``: ``{domain: [per-domain JSON, shared JSON]}``."""
    return _export_norm_stats_from(_read_json(path), path)


def _tactile_groups(assets: pathlib.Path) -> dict[str, dict[str, TactileGroupSpec]]:
    """The groups of ``assets/tactile_input_config(_file).json`` per domain, or {} when there is none."""
    for name in TACTILE_CONFIG_FILES:
        if (assets / name).is_file():
            try:
                return parse_tactile_input_config(_read_json(assets / name), str(assets / name))
            except ValueError as err:
                raise CheckpointError(str(err)) from err
    return {}


def _tokenizer_in(assets: pathlib.Path) -> pathlib.Path | None:
    return next((assets / n for n in TOKENIZER_FILES if (assets / n).is_file()), None)


def _data_settings(data: Mapping[str, Any], cfg: ModelConfig) -> dict[str, Any]:
    """The training config's settings the transforms are built from (``policies.transforms.training_transforms``):
    ``image_size`` (h, w) (default: the model's), ``use_domain_condition``, and ``tactile_image_size`` /
    ``tactile_images_on_device`` where the config has them."""
    size = data.get("image_size") or (cfg.image_size, cfg.image_size)
    size = (int(size), int(size)) if isinstance(size, int) else (int(size[0]), int(size[1]))
    out = {"image_size": size, "use_domain_condition": bool(data.get("use_domain_condition", False))}
    if data.get("tactile_image_size") is not None:
        out["tactile_image_size"] = tuple(int(v) for v in data["tactile_image_size"])
    if "tactile_images_on_device" in data:
        out["tactile_images_on_device"] = bool(data["tactile_images_on_device"])
    return out


def _latest_step(ckpt_dir: pathlib.Path) -> pathlib.Path | None:
    """The newest committed training step (an uncommitted or half-written step directory is skipped)."""
    from ftp1_jax.training.checkpoints import committed_steps  # the trainer's own notion of "complete"

    steps = committed_steps(ckpt_dir)
    return ckpt_dir / str(steps[-1]) if steps else None


def resolve_checkpoint(checkpoint_dir: str | os.PathLike) -> CheckpointAssets:
    """Find the layout of ``checkpoint_dir`` and read its config, norm stats and tactile config."""
    root = pathlib.Path(checkpoint_dir)
    if not root.is_dir():
        raise CheckpointError(f"checkpoint directory {root} does not exist")
    assets = root / "assets"
    if (assets / "model_config.json").is_file():
        cfg = _model_config(_read_json(assets / "model_config.json"), assets / "model_config.json")
        train_cfg = (
            _read_json(assets / "train_config.json") if (assets / "train_config.json").is_file() else {}
        )
        data = dict(train_cfg.get("data", train_cfg)) if isinstance(train_cfg, Mapping) else {}
        return CheckpointAssets(
            root,
            "policy",
            cfg,
            _policy_norm_stats(assets, train_cfg),
            _tactile_groups(assets),
            _data_settings(data, cfg),
            _tokenizer_in(assets),
        )
    if (root / "export.json").is_file() or (assets / "metadata").is_file():
        kind = "export" if (root / "export.json").is_file() else "train_step"
        if kind == "export":
            config = _read_json(assets / "config.json")
            stats = _export_norm_stats(assets / "norm_stats.json")
        else:
            meta = _read_json(assets / "metadata")
            config = meta.get("config", {})
            stats = _export_norm_stats_from(meta.get("norm_stats", {}), assets / "metadata")
        if "model" not in config:
            raise CheckpointError(f"{assets}: the saved training config has no 'model' section")
        cfg = _model_config(config["model"], assets)
        data = config.get("data", {}) if isinstance(config.get("data"), Mapping) else {}
        return CheckpointAssets(
            root, kind, cfg, stats, _tactile_groups(assets), _data_settings(data, cfg), _tokenizer_in(assets)
        )
    if (root / "export" / "export.json").is_file():
        return resolve_checkpoint(root / "export")
    step = _latest_step(root / "checkpoints")
    if step is not None:
        return resolve_checkpoint(step)
    raise CheckpointError(
        f"{root} is not a checkpoint: expected assets/model_config.json (policy format, e.g. "
        "convert_ftp1_checkpoint), export.json (training export), assets/metadata (training step), or a run "
        "directory with export/ or checkpoints/<step>/"
    )


def _export_norm_stats_from(raw: Any, where: pathlib.Path) -> dict[str, list[norm_lib.NormStats]]:
    if not isinstance(raw, Mapping):
        raise CheckpointError(
            f"{where}: expected {{domain: [stats, shared stats]}}, found {type(raw).__name__}"
        )
    out = {}
    for domain, files in raw.items():
        files = files if isinstance(files, list) else [files]
        try:
            out[str(domain)] = [norm_lib.NormStats.from_json(f, source=f"{where}[{domain}]") for f in files]
        except DataError as err:
            raise CheckpointError(str(err)) from err
    if not out:
        raise CheckpointError(f"{where} holds no norm stats (was the run trained with normalize=False?)")
    return out


def _model_config(d: Mapping[str, Any], where: pathlib.Path) -> ModelConfig:
    try:
        return ModelConfig.from_dict(dict(d))
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{where}: not a model config ({err})") from err


def load_checkpoint_config(checkpoint_dir: str | os.PathLike) -> ModelConfig:
    """The ModelConfig saved with a checkpoint (``assets/model_config.json`` or the training config's model)."""
    return resolve_checkpoint(checkpoint_dir).config
