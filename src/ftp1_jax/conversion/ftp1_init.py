"""pi0.5 initialisation of FTP-1 (the paper's ``ftp1_pretrain`` / ``ftp_pi05`` starting point).

Loaded from the openpi pi0.5 checkpoint: SigLIP, the VLM (Gemma 2B), the action expert (gemma_300m) and the time
MLP. Freshly initialised (FTP-1 trains them from scratch): the tactile expert, the tactile encoder bank, the
proprioception state encoder, and the action projections (pi0.5's are 32-D, FTP-1's unified space is 120-D).

adaRMS: pi0.5's modulation Dense layers read a W-wide condition (time); FTP-1's read 2W ([LN(state) | LN(time)]).
The pi0.5 rows are placed on the time half and the state half starts at zero (``adarms_rows_for_wider_condition``),
so at step 0 the action expert is modulated by time only, with pi0.5's weights.
"""

from __future__ import annotations

import pathlib

from ftp1_jax.conversion import openpi as openpi_conv
from ftp1_jax.conversion.tree_map import ConversionError
from ftp1_jax.conversion.tree_map import ConversionReport
from ftp1_jax.conversion.tree_map import Skip
from ftp1_jax.conversion.tree_map import Target
from ftp1_jax.conversion.tree_map import convert_tree
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.shared import params_io

FRESH = (
    r"tactile/.*",
    r"state_encoder/.*",
    r"llm/layers/experts/tactile/.*",
    r"llm/final_norms/tactile/.*",
    r"action_in_proj/.*",
    r"action_out_proj/.*",
)


def _decide(cond_dim: int):
    def decide(key: str):
        if key.startswith(("action_in_proj/", "action_out_proj/")):
            return Skip("action projections are trained from scratch (pi0.5: 32-D actions, FTP-1: 120-D)")
        decision = openpi_conv.RULES(key)
        if isinstance(decision, Target) and openpi_conv.ADARMS_KERNEL.fullmatch(key):
            return Target(decision.path, lambda k: openpi_conv.adarms_rows_for_wider_condition(k, cond_dim))
        return decision

    return decide


def convert_openpi_to_ftp1_params(source: dict, cfg: ModelConfig, *, seed: int = 0):
    """Pure conversion: openpi pi0.5 flat params -> FTP-1 flat params for ``cfg`` (fresh init where FTP-1 is new)."""
    from ftp1_jax.models.loading import init_params
    from ftp1_jax.models.loading import param_shapes

    if cfg.variant not in ("ftp1", "tactile_vla"):
        raise ValueError(f"target model variant must be ftp1 or tactile_vla, got {cfg.variant!r}")
    flat, report = convert_tree(
        source,
        param_shapes(cfg),
        _decide(cfg.adarms_cond_dim),
        init=init_params(cfg, seed),
        allow_init=FRESH,
        where="openpi pi0.5",
    )
    report.notes.append(
        "adaRMS modulation kernels widened from the pi0.5 time condition (W rows) to FTP-1's [state | time] "
        "condition (2W rows): pi0.5 rows on the time half, zeros on the state half"
    )
    return flat, report


def convert_openpi_to_ftp1(
    src: str | pathlib.Path, dst: str | pathlib.Path, cfg: ModelConfig, *, seed: int = 0
) -> ConversionReport:
    """Read an openpi pi0.5 checkpoint, build the FTP-1 initialisation for ``cfg`` and write ``dst/params``."""
    flat, report = convert_openpi_to_ftp1_params(openpi_conv.read_openpi_params(src), cfg, seed=seed)
    params_io.save_params(pathlib.Path(dst) / "params", params_io.unflatten(flat))
    return report


def load_pi05_params(path: str | pathlib.Path, model_config: ModelConfig | None = None) -> dict:
    """The trainer's ``init.pi05_checkpoint`` loader: every openpi leaf as our nested dict (numpy).

    With ``model_config`` given, adaRMS kernels are widened to its condition width (FTP-1's [state | time]); which
    leaves are kept fresh (action projections, the tactile branch) is the trainer's ``init.reinit`` /
    ``init.allow_missing`` decision.
    """
    out = {}
    for key, value in openpi_conv.read_openpi_params(path).items():
        decision = openpi_conv.RULES(key)
        if decision is None:
            raise ConversionError(f"{path}: openpi key {key!r} has no counterpart in our model")
        if isinstance(decision, Skip):
            continue
        value = decision.transform(value) if decision.transform is not None else value
        widen = model_config is not None and openpi_conv.ADARMS_KERNEL.fullmatch(key)
        if widen and value.shape[-2] != model_config.adarms_cond_dim:
            value = openpi_conv.adarms_rows_for_wider_condition(value, model_config.adarms_cond_dim)
        out[decision.path] = value
    return params_io.unflatten(out)
