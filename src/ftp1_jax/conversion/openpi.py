"""openpi (JAX) checkpoints -> our parameter tree.

openpi's tree (``params/`` of a released or training checkpoint; see OPENPI_CHECKPOINT_FORMAT.md) names expert i's
weights with a ``_i`` suffix (none for expert 0) under one shared ``attn`` module; ours keeps each expert's weights
under its own name (``llm/layers/experts/<name>/...``). openpi's experts are [PaliGemma, action expert], which are
our ``vlm`` and ``action`` experts in every variant.
"""

from __future__ import annotations

import pathlib
import re

import numpy as np

from ftp1_jax.conversion.tree_map import ConversionReport
from ftp1_jax.conversion.tree_map import PathTuple
from ftp1_jax.conversion.tree_map import Target
from ftp1_jax.conversion.tree_map import convert_tree
from ftp1_jax.conversion.tree_map import regex_decide
from ftp1_jax.shared import params_io

OPENPI_EXPERTS = ("vlm", "action")  # openpi expert index -> our expert name

_IMG_BLOCK = {
    "LayerNorm_0": ("norm1",),
    "LayerNorm_1": ("norm2",),
    "MultiHeadDotProductAttention_0/query": ("attn", "query"),
    "MultiHeadDotProductAttention_0/key": ("attn", "key"),
    "MultiHeadDotProductAttention_0/value": ("attn", "value"),
    "MultiHeadDotProductAttention_0/out": ("attn", "out"),
    "MlpBlock_0/Dense_0": ("fc1",),
    "MlpBlock_0/Dense_1": ("fc2",),
}
_TOP_LINEARS = (
    "action_in_proj",
    "action_out_proj",
    "time_mlp_in",
    "time_mlp_out",
    "state_proj",
    "action_time_mlp_in",
    "action_time_mlp_out",
)


def _expert(suffix: str | None) -> str:
    index = int(suffix[1:]) if suffix else 0
    if index >= len(OPENPI_EXPERTS):
        raise ValueError(
            f"openpi expert suffix {suffix!r}: only experts {OPENPI_EXPERTS} exist in openpi models"
        )
    return OPENPI_EXPERTS[index]


def _norm_leaf(leaf: str) -> tuple[str, ...]:
    return ("scale",) if leaf == "scale" else ("modulation", leaf.split("/")[-1])


RULES = regex_decide(
    [
        (r"PaliGemma/llm/embedder/input_embedding", lambda m: Target(("llm", "embedder", "input_embedding"))),
        (
            r"PaliGemma/llm/layers/attn/(q_einsum|kv_einsum|attn_vec_einsum)(_\d+)?/w",
            lambda m: Target(("llm", "layers", "experts", _expert(m[2]), m[1], "w")),
        ),
        (
            r"PaliGemma/llm/layers/(pre_attention_norm|pre_ffw_norm)(_\d+)?/(scale|Dense_0/kernel|Dense_0/bias)",
            lambda m: Target(("llm", "layers", "experts", _expert(m[2]), m[1], *_norm_leaf(m[3]))),
        ),
        (
            r"PaliGemma/llm/layers/mlp(_\d+)?/(gating_einsum|linear)",
            lambda m: Target(("llm", "layers", "experts", _expert(m[1]), "mlp", m[2])),
        ),
        (
            r"PaliGemma/llm/final_norm(_\d+)?/(scale|Dense_0/kernel|Dense_0/bias)",
            lambda m: Target(("llm", "final_norms", _expert(m[1]), *_norm_leaf(m[2]))),
        ),
        (r"PaliGemma/img/embedding/(kernel|bias)", lambda m: Target(("img", "patch_embed", m[1]))),
        (r"PaliGemma/img/pos_embedding", lambda m: Target(("img", "pos_embed"))),
        (
            r"PaliGemma/img/Transformer/encoderblock/(" + "|".join(_IMG_BLOCK) + r")/(kernel|bias|scale)",
            lambda m: Target(("img", "blocks", *_IMG_BLOCK[m[1]], m[2])),
        ),
        (
            r"PaliGemma/img/Transformer/encoder_norm/(scale|bias)",
            lambda m: Target(("img", "final_norm", m[1])),
        ),
        (r"PaliGemma/img/head/(kernel|bias)", lambda m: Target(("img", "head", m[1]))),
        (r"(" + "|".join(_TOP_LINEARS) + r")/(kernel|bias)", lambda m: Target((m[1], m[2]))),
    ]
)


def read_openpi_params(src: str | pathlib.Path) -> dict[str, np.ndarray]:
    """Read an openpi ``params/`` checkpoint (released or training style, any dtype) -> {"a/b/c": array}.

    ``src`` may be the checkpoint folder (holding ``params/``) or the ``params/`` folder itself.
    """
    src = pathlib.Path(src)
    if (src / "params").is_dir() and not (src / "_METADATA").exists():
        src = src / "params"
    pure = params_io.load_params(src)
    return {"/".join(p): v for p, v in params_io.flatten(pure).items()}


def convert_openpi(
    source: dict[str, np.ndarray],
    target: dict[PathTuple, object],
    *,
    init: dict[PathTuple, np.ndarray] | None = None,
    allow_init: tuple[str, ...] = (),
) -> tuple[dict[PathTuple, np.ndarray], ConversionReport]:
    """Pure conversion: openpi flat params -> our flat params for ``target`` (path -> shape/dtype)."""
    return convert_tree(source, target, RULES, init=init, allow_init=allow_init, where="openpi")


def adarms_rows_for_wider_condition(kernel: np.ndarray, cond_dim: int) -> np.ndarray:
    """Map a pi0.5 adaRMS kernel [W, 3W] (condition = time) onto FTP-1's [2W, 3W] (condition = [LN(state) | LN(t)]).

    The time half of FTP-1's condition comes second, so pi0.5's rows go there and the proprioception rows start at
    zero: at initialisation the modulation then depends on time exactly as in pi0.5 would for a time input of the
    same scale (FTP-1's time half is layer-normalised, which pi0.5's is not, so this is an initialisation, not an
    equivalence).
    """
    w = kernel.shape[-2]
    if cond_dim != 2 * w:
        raise ValueError(
            f"adaRMS kernel has {w} condition rows; cannot widen to {cond_dim} (expected {2 * w})"
        )
    pad = np.zeros((*kernel.shape[:-2], cond_dim - w, kernel.shape[-1]), kernel.dtype)
    return np.concatenate([pad, kernel], axis=-2)


ADARMS_KERNEL = re.compile(
    r"PaliGemma/llm/(layers/(pre_attention_norm|pre_ffw_norm)_1|final_norm_1)/Dense_0/kernel"
)


_IMG_BLOCK_INV = {v: k for k, v in _IMG_BLOCK.items()}


def to_openpi(flat: dict[PathTuple, np.ndarray]) -> dict[str, np.ndarray]:
    """Inverse of ``convert_openpi`` for pi0/pi0.5 trees: our flat params -> openpi's flat keys (for export/tests)."""
    out: dict[str, np.ndarray] = {}
    suffix = {name: ("" if i == 0 else f"_{i}") for i, name in enumerate(OPENPI_EXPERTS)}
    for path, value in flat.items():
        head = path[0]
        if head == "llm" and path[1] == "embedder":
            key = "PaliGemma/llm/embedder/input_embedding"
        elif head == "llm" and path[1] == "layers":
            name, module, *leaf = path[3:]
            sfx = suffix[name]
            if module in ("q_einsum", "kv_einsum", "attn_vec_einsum"):
                key = f"PaliGemma/llm/layers/attn/{module}{sfx}/w"
            elif module == "mlp":
                key = f"PaliGemma/llm/layers/mlp{sfx}/{leaf[0]}"
            else:
                norm_leaf = "scale" if leaf == ["scale"] else f"Dense_0/{leaf[-1]}"
                key = f"PaliGemma/llm/layers/{module}{sfx}/{norm_leaf}"
        elif head == "llm" and path[1] == "final_norms":
            name, *leaf = path[2:]
            norm_leaf = "scale" if leaf == ["scale"] else f"Dense_0/{leaf[-1]}"
            key = f"PaliGemma/llm/final_norm{suffix[name]}/{norm_leaf}"
        elif head == "img":
            sub = path[1]
            if sub == "patch_embed":
                key = f"PaliGemma/img/embedding/{path[2]}"
            elif sub == "pos_embed":
                key = "PaliGemma/img/pos_embedding"
            elif sub == "blocks":
                key = f"PaliGemma/img/Transformer/encoderblock/{_IMG_BLOCK_INV[tuple(path[2:-1])]}/{path[-1]}"
            elif sub == "final_norm":
                key = f"PaliGemma/img/Transformer/encoder_norm/{path[2]}"
            else:
                key = f"PaliGemma/img/head/{path[2]}"
        elif head in _TOP_LINEARS:
            key = f"{head}/{path[1]}"
        else:
            raise ValueError(f"parameter {'/'.join(path)} has no openpi counterpart")
        out[key] = np.asarray(value)
    return out


def convert_openpi_checkpoint(src: str | pathlib.Path, dst: str | pathlib.Path, cfg) -> ConversionReport:
    """Read an openpi checkpoint, convert it for the model ``cfg`` (pi0/pi05 variant) and write ``dst/params``."""
    from ftp1_jax.models.loading import param_shapes

    flat, report = convert_openpi(read_openpi_params(src), param_shapes(cfg))
    dst = pathlib.Path(dst)
    params_io.save_params(dst / "params", params_io.unflatten(flat))
    return report
