"""FTP-1's released PyTorch checkpoint (safetensors, no torch needed) -> our Orbax checkpoint.

Layout and key scheme: ../shared/reference/FTP1_CHECKPOINT_FORMAT.md. HF-style per-layer keys
(``...layers.{i}.self_attn.q_proj.weight`` (N·H, D), ...) are stacked over layers and reshaped into our einsum
weights; the tactile bank and the proprioception state encoder are converted by ``ftp1_tactile``. Every target leaf
is filled once; every key of ``model.safetensors`` is used or reported as skipped (the two dead expert ``lm_head``
rows and FTP-1 variant-only modules).
"""

from __future__ import annotations

import json
import pathlib
import re
import shutil
from collections import defaultdict

import numpy as np

from ftp1_jax.conversion import ftp1_tactile
from ftp1_jax.conversion.safetensors_io import load_safetensors
from ftp1_jax.conversion.tree_map import ConversionError
from ftp1_jax.conversion.tree_map import ConversionReport
from ftp1_jax.conversion.tree_map import Skip
from ftp1_jax.conversion.tree_map import Target
from ftp1_jax.conversion.tree_map import convert_tree
from ftp1_jax.conversion.tree_map import regex_decide
from ftp1_jax.embodiment.schema import parse_tactile_input_config
from ftp1_jax.embodiment.schema import unique_sensors
from ftp1_jax.models import gemma
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.shared import params_io

PWE = "paligemma_with_expert."
EXPERT_PREFIX = {
    "vlm": PWE + "paligemma.model.language_model.",
    "action": PWE + "gemma_expert.model.",
    "tactile": PWE + "gemma_tactile_expert.model.",
}
VISION = PWE + "paligemma.model.vision_tower.vision_model."
DEFAULT_IMAGE_KEYS = ("camera_ego_rgb_0", "right_wrist_camera_rgb_0")
_LAYER = re.compile(r"(.*\.layers)\.(\d+)\.(.*)")


# --- reading -----------------------------------------------------------------------------------------------------
def stack_layers(tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Group ``<prefix>.layers.<i>.<rest>`` keys into ``<prefix>.layers.*.<rest>`` arrays stacked on axis 0.

    Layer indices must be contiguous from 0; other keys pass through unchanged.
    """
    groups: dict[tuple[str, str], dict[int, np.ndarray]] = defaultdict(dict)
    out: dict[str, np.ndarray] = {}
    for key, value in tensors.items():
        m = _LAYER.fullmatch(key)
        if m:
            groups[(m[1], m[3])][int(m[2])] = value
        else:
            out[key] = value
    for (prefix, rest), layers in groups.items():
        if sorted(layers) != list(range(len(layers))):
            raise ConversionError(
                f"{prefix}.*.{rest}: layer indices {sorted(layers)} are not contiguous from 0"
            )
        out[f"{prefix}.*.{rest}"] = np.stack([layers[i] for i in range(len(layers))])
    return out


# --- transforms (leading axis L kept) ------------------------------------------------------------------------------
def _linear(w: np.ndarray) -> np.ndarray:
    """torch Linear weight [..., out, in] -> kernel [..., in, out]."""
    return np.swapaxes(w, -1, -2)


def _q(num_heads: int):
    def f(w):  # [L, N*H, D] -> [L, N, D, H]
        lead, nh, d = w.shape[:-2], w.shape[-2], w.shape[-1]
        return np.swapaxes(w.reshape(*lead, num_heads, nh // num_heads, d), -1, -2)

    return f


def _out(num_heads: int):
    def f(w):  # [L, D, N*H] -> [L, N, H, D]
        lead, d, nh = w.shape[:-2], w.shape[-2], w.shape[-1]
        return np.swapaxes(w, -1, -2).reshape(*lead, num_heads, nh // num_heads, d)

    return f


def _vision_qkv(num_heads: int):
    def f(w):  # [L, E, E] (out, in) -> [L, E_in, N, H]
        t = _linear(w)
        return t.reshape(*t.shape[:-1], num_heads, t.shape[-1] // num_heads)

    return f


def _vision_qkv_bias(num_heads: int):
    return lambda b: b.reshape(*b.shape[:-1], num_heads, b.shape[-1] // num_heads)


def _vision_out(num_heads: int):
    def f(w):  # [L, E_out, E_in] -> [L, N, H, E_out]
        t = _linear(w)
        return t.reshape(*t.shape[:-2], num_heads, t.shape[-2] // num_heads, t.shape[-1])

    return f


def _conv(w: np.ndarray) -> np.ndarray:
    """torch Conv2d [out, in, kh, kw] -> [kh, kw, in, out]."""
    return np.transpose(w, (2, 3, 1, 0))


# --- rules ---------------------------------------------------------------------------------------------------------
def make_rules(cfg: ModelConfig):
    """The key rule table for ``cfg`` (an ftp1 ModelConfig); k/v and gate/up are fused by ``fused_gemma_weights``."""
    heads = cfg.vlm.num_heads
    vheads = cfg.siglip.num_heads
    table = []
    for name, prefix in EXPERT_PREFIX.items():
        p = re.escape(prefix)
        layer = ("llm", "layers", "experts", name)
        table += [
            (
                p + r"layers\.\*\.self_attn\.q_proj\.weight",
                lambda m, n=layer: Target((*n, "q_einsum", "w"), _q(heads)),
            ),
            (
                p + r"layers\.\*\.self_attn\.o_proj\.weight",
                lambda m, n=layer: Target((*n, "attn_vec_einsum", "w"), _out(heads)),
            ),
            (
                p + r"layers\.\*\.mlp\.down_proj\.weight",
                lambda m, n=layer: Target((*n, "mlp", "linear"), _linear),
            ),
            (
                p + r"layers\.\*\.(input_layernorm|post_attention_layernorm)\.weight",
                lambda m, n=layer: Target((*n, _norm_name(m[1]), "scale")),
            ),
            (
                p + r"layers\.\*\.(input_layernorm|post_attention_layernorm)\.dense\.(weight|bias)",
                lambda m, n=layer: Target(
                    (*n, _norm_name(m[1]), "modulation", _kb(m[2])), _linear if m[2] == "weight" else None
                ),
            ),
            (p + r"norm\.weight", lambda m, n=name: Target(("llm", "final_norms", n, "scale"))),
            (
                p + r"norm\.dense\.(weight|bias)",
                lambda m, n=name: Target(
                    ("llm", "final_norms", n, "modulation", _kb(m[1])), _linear if m[1] == "weight" else None
                ),
            ),
        ]
    v = re.escape(VISION)
    table += [
        (
            re.escape(PWE) + r"paligemma\.(lm_head|model\.language_model\.embed_tokens)\.weight",
            lambda m: Target(("llm", "embedder", "input_embedding")),
        ),
        (
            re.escape(PWE) + r"(gemma_expert|gemma_tactile_expert)\.lm_head\.weight",
            lambda m: Skip("dead lm_head, unused by FTP-1"),
        ),
        (
            v + r"embeddings\.patch_embedding\.weight",
            lambda m: Target(("img", "patch_embed", "kernel"), _conv),
        ),
        (v + r"embeddings\.patch_embedding\.bias", lambda m: Target(("img", "patch_embed", "bias"))),
        (
            v + r"embeddings\.position_embedding\.weight",
            lambda m: Target(("img", "pos_embed"), lambda w: w[None]),
        ),
        (
            v + r"encoder\.layers\.\*\.layer_norm(1|2)\.(weight|bias)",
            lambda m: Target(("img", "blocks", f"norm{m[1]}", "scale" if m[2] == "weight" else "bias")),
        ),
        (
            v + r"encoder\.layers\.\*\.self_attn\.(q|k|v)_proj\.weight",
            lambda m: Target(("img", "blocks", "attn", _qkv_name(m[1]), "kernel"), _vision_qkv(vheads)),
        ),
        (
            v + r"encoder\.layers\.\*\.self_attn\.(q|k|v)_proj\.bias",
            lambda m: Target(("img", "blocks", "attn", _qkv_name(m[1]), "bias"), _vision_qkv_bias(vheads)),
        ),
        (
            v + r"encoder\.layers\.\*\.self_attn\.out_proj\.weight",
            lambda m: Target(("img", "blocks", "attn", "out", "kernel"), _vision_out(vheads)),
        ),
        (
            v + r"encoder\.layers\.\*\.self_attn\.out_proj\.bias",
            lambda m: Target(("img", "blocks", "attn", "out", "bias")),
        ),
        (
            v + r"encoder\.layers\.\*\.mlp\.(fc1|fc2)\.(weight|bias)",
            lambda m: Target(("img", "blocks", m[1], _kb(m[2])), _linear if m[2] == "weight" else None),
        ),
        (
            v + r"post_layernorm\.(weight|bias)",
            lambda m: Target(("img", "final_norm", "scale" if m[1] == "weight" else "bias")),
        ),
        (
            re.escape(PWE) + r"paligemma\.model\.multi_modal_projector\.linear\.(weight|bias)",
            lambda m: Target(("img", "head", _kb(m[1])), _linear if m[1] == "weight" else None),
        ),
        (
            r"(action_in_proj|action_out_proj|time_mlp_in|time_mlp_out)\.(weight|bias)",
            lambda m: Target((m[1], _kb(m[2])), _linear if m[2] == "weight" else None),
        ),
        (
            r"ema_hpt_tactile_encoder\..*",
            lambda m: Skip("EMA copy of the tactile encoder (FTP-1 variant), not used"),
        ),
        (
            re.escape(PWE) + r"gemma_tactile_pred_expert\..*",
            lambda m: Skip("future-tactile prediction expert (FTP-1 variant)"),
        ),
    ]
    return regex_decide(table)


def _norm_name(torch_name: str) -> str:
    return "pre_attention_norm" if torch_name == "input_layernorm" else "pre_ffw_norm"


def _kb(torch_leaf: str) -> str:
    return "kernel" if torch_leaf == "weight" else "bias"


def _qkv_name(letter: str) -> str:
    return {"q": "query", "k": "key", "v": "value"}[letter]


def fused_gemma_weights(
    tensors: dict[str, np.ndarray], cfg: ModelConfig
) -> tuple[dict[tuple[str, ...], np.ndarray], dict[str, str]]:
    """k/v projections -> kv_einsum [L, 2, K, D, H]; gate/up -> gating_einsum [L, 2, D, F], per expert present.

    Returns (our leaves, {source key: target path} of the keys consumed).
    """
    out, used = {}, {}
    for name, prefix in EXPERT_PREFIX.items():
        k_key, v_key = (
            f"{prefix}layers.*.self_attn.k_proj.weight",
            f"{prefix}layers.*.self_attn.v_proj.weight",
        )
        g_key, u_key = f"{prefix}layers.*.mlp.gate_proj.weight", f"{prefix}layers.*.mlp.up_proj.weight"
        present = [k in tensors for k in (k_key, v_key, g_key, u_key)]
        if not any(present):
            continue
        if not all(present):
            raise ConversionError(
                f"expert {name}: k/v/gate/up projections are incomplete in model.safetensors"
            )
        kv_heads = cfg.vlm.num_kv_heads
        to_kdh = _q(kv_heads)  # [L, K*H, D] -> [L, K, D, H], the same reshape as the query heads
        k, v = tensors[k_key], tensors[v_key]
        kv_path = ("llm", "layers", "experts", name, "kv_einsum", "w")
        mlp_path = ("llm", "layers", "experts", name, "mlp", "gating_einsum")
        out[kv_path] = np.stack([to_kdh(k), to_kdh(v)], axis=1)
        out[mlp_path] = np.stack([_linear(tensors[g_key]), _linear(tensors[u_key])], axis=1)
        used |= {
            k_key: "/".join(kv_path),
            v_key: "/".join(kv_path),
            g_key: "/".join(mlp_path),
            u_key: "/".join(mlp_path),
        }
    return out, used


# --- config --------------------------------------------------------------------------------------------------------
def _gemma_geometry(name: str, sizes: dict) -> gemma.GemmaConfig | str:
    variants = sizes.get("gemma_variants", {})
    if name in variants:
        return gemma.GemmaConfig(**variants[name])
    if name in gemma.GEMMA_VARIANTS:
        return name
    raise ConversionError(
        f"Gemma variant {name!r} is neither built in {sorted(gemma.GEMMA_VARIANTS)} nor in the sizes file"
    )


T3_SIZE_FIELDS = (
    "patch_size",
    "encoder_embed_dim",
    "encoder_heads",
    "encoder_depth",
    "encoder_mlp_ratio",
    "trunk_embed_dim",
    "trunk_heads",
    "trunk_depth",
    "trunk_mlp_ratio",
)


def t3_config_from_ftp1(t3: dict) -> dict:
    """FTP-1's ``tactile_tokenizer_config.t3`` sizes (``T3_SIZE_FIELDS``) -> our ``ModelConfig.t3`` dict.

    Encoder and trunk may differ in heads and MLP ratio (MLP width = ``int(embed_dim * mlp_ratio)``, as timm's
    ``Block`` computes it); they must share the width, since FTP-1 feeds the encoder tokens to the trunk unprojected.
    """
    missing = [k for k in T3_SIZE_FIELDS if k not in t3]
    if missing:
        raise ConversionError(
            f"T3 sizes: missing fields {missing}; expected {list(T3_SIZE_FIELDS)}, found {t3}"
        )
    if t3["encoder_embed_dim"] != t3["trunk_embed_dim"]:
        raise ConversionError(
            f"T3 sizes: encoder_embed_dim {t3['encoder_embed_dim']} != trunk_embed_dim {t3['trunk_embed_dim']}; "
            "FTP-1 feeds the per-sensor encoder's tokens to the shared trunk without a projection, so the widths "
            "must be equal"
        )
    width = int(t3["encoder_embed_dim"])
    return dict(
        width=width,
        num_heads=int(t3["encoder_heads"]),
        mlp_dim=int(width * t3["encoder_mlp_ratio"]),
        encoder_depth=int(t3["encoder_depth"]),
        trunk_depth=int(t3["trunk_depth"]),
        patch=int(t3["patch_size"]),
        trunk_num_heads=int(t3["trunk_heads"]),
        trunk_mlp_dim=int(width * t3["trunk_mlp_ratio"]),
    )


def model_config_from_ftp1(
    ckpt_dir: str | pathlib.Path,
    *,
    sizes: str | pathlib.Path | dict | None = None,
    image_keys: tuple[str, ...] | None = None,
    dtype: str | None = None,
) -> ModelConfig:
    """Our ftp1 ModelConfig for a released checkpoint folder (model_config.json + tactile_input_config_file.json).

    ``sizes`` (e.g. a fixture's tiny_overrides.json) maps custom variant names to sizes and overrides the SigLIP and
    T3 sizes FTP-1 hard-codes (T3: ``sizes["t3"]``, else ``tactile_tokenizer_config.t3`` of model_config.json, else
    T3 medium; fields in ``T3_SIZE_FIELDS``).
    """
    ckpt_dir = pathlib.Path(ckpt_dir)
    mc = json.loads((ckpt_dir / "model_config.json").read_text())
    if isinstance(sizes, (str, pathlib.Path)):
        sizes = json.loads(pathlib.Path(sizes).read_text())
    sizes = sizes or {}
    if mc.get("state_input_mode", "adarms") != "adarms":
        raise ConversionError(
            f"{ckpt_dir / 'model_config.json'}: state_input_mode {mc.get('state_input_mode')!r} is not supported; "
            "every released FTP-1 checkpoint uses 'adarms'"
        )
    tic_path = ckpt_dir / "tactile_input_config_file.json"
    groups = parse_tactile_input_config(json.loads(tic_path.read_text()), str(tic_path))
    sensors = unique_sensors(g.sensor for domain in groups.values() for g in domain.values())
    hf = sizes.get("paligemma_hf")
    fields = {}
    if hf:
        fields["siglip_variant_dict"] = dict(
            width=hf["vision_hidden_size"],
            depth=hf["vision_num_hidden_layers"],
            mlp_dim=hf["vision_intermediate_size"],
            num_heads=hf["vision_num_attention_heads"],
            patch_size=hf["vision_patch_size"],
        )
    t3 = sizes.get("t3") or mc.get("tactile_tokenizer_config", {}).get("t3")
    t3_cfg = t3_config_from_ftp1(t3) if t3 else None
    cfg = ModelConfig(
        variant="ftp1",
        vlm_variant=_gemma_geometry(mc["paligemma_variant"], sizes),
        action_expert_variant=_gemma_geometry(mc["action_expert_variant"], sizes),
        tactile_expert_variant=_gemma_geometry(mc.get("tactile_expert_variant", "gemma_small"), sizes),
        image_keys=tuple(image_keys or DEFAULT_IMAGE_KEYS),
        image_size=int(hf["vision_image_size"]) if hf else 224,
        action_dim=int(mc["action_dim"]),
        action_horizon=int(mc["action_horizon"]),
        max_token_len=int(mc["max_token_len"]),
        vocab_size=int(hf["vocab_size"]) if hf else gemma.PALIGEMMA_VOCAB_SIZE,
        dtype=dtype or mc.get("dtype", "bfloat16"),
        tactile_sensors=sensors,
        fourier_dim=int(mc.get("tactile_tokenizer_config", {}).get("fourier_dim", 8)),
        tactile_shared_trunk=any(s.type == "image" for s in sensors),
    )
    if "siglip_variant_dict" in fields:
        cfg = cfg.replace(siglip_variant=fields["siglip_variant_dict"])
    if t3_cfg:
        cfg = cfg.replace(t3=t3_cfg)
    return cfg


# --- conversion ----------------------------------------------------------------------------------------------------
def convert_ftp1(
    ckpt_dir: str | pathlib.Path, cfg: ModelConfig
) -> tuple[dict[tuple[str, ...], np.ndarray], ConversionReport]:
    """Pure-ish conversion (reads the files, writes nothing): FTP-1 checkpoint -> our flat params for ``cfg``."""
    from ftp1_jax.models import ftp1_parts
    from ftp1_jax.models.loading import param_shapes

    ckpt_dir = pathlib.Path(ckpt_dir)
    model_file = ckpt_dir / "model.safetensors"
    if not model_file.is_file():
        raise FileNotFoundError(
            f"{model_file} not found (an FTP-1 checkpoint step folder holds model.safetensors)"
        )
    tensors = load_safetensors(model_file)
    target = param_shapes(cfg)

    bank_pure, used_tactile, tac_report = ftp1_tactile.convert_ftp1_tactile(
        ckpt_dir, ftp1_parts.bank_config(cfg), model_tensors=tensors
    )
    state_pure, used_state = ftp1_tactile.convert_state_encoder(tensors, fourier_dim=cfg.fourier_dim)
    pre = {("tactile", *p): v for p, v in params_io.flatten(bank_pure).items()}
    pre |= {("state_encoder", *p): v for p, v in params_io.flatten(state_pure).items()}

    rest = {k: v for k, v in tensors.items() if k not in used_tactile and k not in used_state}
    leftovers = sorted(k for k in rest if k.startswith(("hpt_tactile_encoder.", "state_encoder.")))
    if leftovers:
        raise ConversionError(
            f"{model_file}: tactile/state keys not consumed by their converters: {leftovers[:8]}"
        )
    stacked = stack_layers(rest)
    fused, fused_used = fused_gemma_weights(stacked, cfg)
    stacked = {k: v for k, v in stacked.items() if k not in fused_used}
    gemma_target = {p: s for p, s in target.items() if p not in pre and p not in fused}
    flat, report = convert_tree(stacked, gemma_target, make_rules(cfg), where=str(model_file))
    for path, value in {**pre, **fused}.items():
        if path not in target:
            raise ConversionError(f"converted leaf {'/'.join(path)} is not a parameter of the target model")
        if tuple(value.shape) != tuple(target[path].shape):
            raise ConversionError(
                f"{'/'.join(path)}: expected shape {tuple(target[path].shape)}, found {tuple(value.shape)}"
            )
        flat[path] = np.asarray(value, np.dtype(target[path].dtype))
        report.loaded["/".join(path)] = "tactile/state-encoder converter"
    for key, path in fused_used.items():
        report.loaded[path] = key
    missing = sorted("/".join(p) for p in target if p not in flat)
    if missing:
        raise ConversionError(f"target leaves not filled from {ckpt_dir}: {missing[:10]}")
    report.notes += tac_report.notes
    report.notes.append(
        f"tactile bank: {len(used_tactile)} model.safetensors keys + hpt_tokenizer files; state encoder: {len(used_state)}"
    )
    return flat, report


def convert_ftp1_checkpoint(
    src: str | pathlib.Path,
    dst: str | pathlib.Path,
    *,
    sizes: str | pathlib.Path | dict | None = None,
    image_keys: tuple[str, ...] | None = None,
) -> ConversionReport:
    """Convert an FTP-1 step folder into ``dst/params`` plus ``dst/assets/`` (model config, normalization/)."""
    src, dst = pathlib.Path(src), pathlib.Path(dst)
    cfg = model_config_from_ftp1(src, sizes=sizes, image_keys=image_keys)
    flat, report = convert_ftp1(src, cfg)
    params_io.save_params(dst / "params", params_io.unflatten(flat))
    assets = dst / "assets"
    assets.mkdir(parents=True, exist_ok=True)
    (assets / "model_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    for name in ("tactile_input_config_file.json", "train_config.json"):
        if (src / name).exists():
            shutil.copy2(src / name, assets / name)
    if (src / "normalization").is_dir():
        shutil.copytree(src / "normalization", assets / "normalization", dirs_exist_ok=True)
    return report
