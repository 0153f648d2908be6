"""Initial weights: load the checkpoints named in the `init` section and merge them into fresh params.

Sources, applied in this order (later ones win): `init.pi05_checkpoint`, `init.t3_checkpoint` (through the
converters named in `WEIGHT_LOADERS`, each `load_params(path: str) -> nested dict of numpy arrays` keyed like
this project's model), then `init.ftp1_checkpoint` (a params export written by this trainer, or a released FTP-1
checkpoint converted by `scripts/convert_weights.py ftp1`).
Rules: a loaded key the model lacks is reported; a model parameter no source provides is an error unless it
matches `init.allow_missing` or is a LoRA factor (those always start fresh); `init.reinit` parameters keep their
fresh init; shapes must agree exactly.
"""

from __future__ import annotations

import importlib
import inspect
import logging
import pathlib
from collections.abc import Callable
from typing import Any

import numpy as np

from ftp1_jax.models import lora as _lora
from ftp1_jax.shared import params_io
from ftp1_jax.training import checkpoints as _checkpoints
from ftp1_jax.training import paths as _paths
from ftp1_jax.training.config import InitConfig

log = logging.getLogger("ftp1_jax.training")

# init field -> "module:function" of the converter that reads that checkpoint format.
WEIGHT_LOADERS: dict[str, str] = {
    "pi05_checkpoint": "ftp1_jax.conversion.ftp1_init:load_pi05_params",
    "t3_checkpoint": "ftp1_jax.conversion.t3:load_params",
}


def load_ftp1_params(path: str) -> dict[str, Any]:
    """`init.ftp1_checkpoint`: a params export of this trainer (`<run>/export`, with export.json) or a converted
    release (`scripts/convert_weights.py ftp1 SRC DST` writes DST/params and DST/assets/model_config.json)."""
    root = pathlib.Path(path)
    if (root / "export.json").is_file():
        return _checkpoints.load_exported_params(root)[0]
    if (root / "params").is_dir() and (root / "assets" / "model_config.json").is_file():
        return params_io.load_params(root / "params")
    raise FileNotFoundError(
        f"init.ftp1_checkpoint={path}: expected a params export (<run_dir>/export with export.json) or a "
        "converted checkpoint (params/ and assets/model_config.json, from scripts/convert_weights.py ftp1)"
    )


def _loader(field: str) -> Callable[[str], dict[str, Any]]:
    if field == "ftp1_checkpoint":
        return load_ftp1_params
    spec = WEIGHT_LOADERS[field]
    module_name, _, attr = spec.partition(":")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as err:
        raise ImportError(f"init.{field} needs the converter {spec} ({err}); see docs/training.md") from err


def merge_pretrained(
    fresh: dict[str, Any], loaded: dict[str, dict[str, Any]], cfg: InitConfig
) -> tuple[dict[str, Any], list[str]]:
    """fresh: nested ShapeDtypeStruct/arrays of the model; loaded: {source: nested numpy params}.
    Returns ({path: numpy array} for the parameters taken from a checkpoint, [paths kept fresh])."""
    flat_fresh = params_io.flatten(fresh, sep="/")
    reinit = _paths.compile_patterns(cfg.reinit, "init.reinit")
    allow = _paths.compile_patterns(cfg.allow_missing, "init.allow_missing")
    taken: dict[str, Any] = {}
    for source, tree in loaded.items():
        flat = params_io.flatten(tree, sep="/")
        extra = sorted(set(flat) - set(flat_fresh))
        if extra:
            log.warning(
                "init.%s: %d checkpoint params are not in the model and are skipped: %s",
                source,
                len(extra),
                extra[:8],
            )
        for path, value in flat.items():
            if path not in flat_fresh or _paths.matches_any(path, reinit):
                continue
            want = tuple(flat_fresh[path].shape)
            if tuple(np.shape(value)) != want:
                raise ValueError(
                    f"init.{source}: parameter {path!r} has shape {np.shape(value)} in the checkpoint, the model expects {want}"
                )
            taken[path] = np.asarray(value, dtype=flat_fresh[path].dtype)
    fresh_paths = [p for p in flat_fresh if p not in taken]
    if loaded:
        # LoRA factors start fresh (B = 0, so the adapted model is the loaded one); every other fresh
        # parameter must be allowed.
        missing = [
            p
            for p in fresh_paths
            if not _paths.matches_any(p, reinit)
            and not _paths.matches_any(p, allow)
            and not _lora.is_adapter_path(p)
        ]
        if missing:
            raise ValueError(
                f"{len(missing)} model parameters are in none of the init checkpoints ({', '.join(loaded)}): "
                f"{missing[:8]}{' ...' if len(missing) > 8 else ''}; add a regex to init.allow_missing to keep them fresh"
            )
    return taken, fresh_paths


def load_sources(cfg: InitConfig, model_config: Any = None) -> dict[str, dict[str, Any]]:
    """{init field: nested numpy params} for every non-empty checkpoint field of `cfg`.

    Loaders that take a second argument get the model config (e.g. to widen pi0.5's adaRMS layers for FTP-1)."""
    out = {}
    for field in ("pi05_checkpoint", "t3_checkpoint", "ftp1_checkpoint"):
        path = getattr(cfg, field)
        if path:
            loader = _loader(field)
            takes_model = len(inspect.signature(loader).parameters) >= 2
            out[field] = loader(path, model_config) if takes_model else loader(path)
    return out
