"""FTP-1 checkpoint (tactile part) -> pure-dict params of :class:`TactileEncoderBank`.

Sources (see shared/reference/FTP1_CHECKPOINT_FORMAT.md sections 1, 3.6, 4):
- ``model.safetensors`` keys under ``hpt_tactile_encoder.``: ``func_area_idx_embedding.weight``,
  ``unified_proj.{0,1,3}.*`` and ``shared_image_chunk_encoder.{shared_chunk_encoder,image_proj}.*``;
- ``hpt_tokenizer/<tokenizer key>.safetensors`` (keys relative to the tokenizer; a legacy file that starts
  with ``<sensor>_`` and has exactly the expected keys and shapes is accepted too); when ``hpt_tokenizer/``
  is missing, ``hpt_tactile_encoder.tokenizers.<key>.*`` in ``model.safetensors`` is used instead;
- ``hpt_tokenizer/shared_image_chunk_encoder.safetensors``, which wins over the copy in
  ``model.safetensors`` (that copy is then reported as superseded, still counted as used).

Completeness: every bank leaf filled exactly once, every ``hpt_tactile_encoder.*`` key of
``model.safetensors`` and every key of the tokenizer files used or reported, shapes checked with the key
named. :func:`convert_ftp1_tactile` returns the set of ``model.safetensors`` keys it consumed so the full
FTP-1 importer can check the rest of the file.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import nnx
from flax import traverse_util

from ftp1_jax.conversion.safetensors_io import load_safetensors
from ftp1_jax.conversion.safetensors_io import read_safetensors_header
from ftp1_jax.conversion.t3 import block_depth
from ftp1_jax.conversion.t3 import t3_encoder_rules
from ftp1_jax.conversion.t3 import t3_trunk_rules
from ftp1_jax.conversion.tree_map import ConversionError
from ftp1_jax.conversion.tree_map import Rule
from ftp1_jax.conversion.tree_map import convert_by_rules
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models.loading import abstract_params
from ftp1_jax.models.loading import module_from_params
from ftp1_jax.models.tactile import TactileBankConfig
from ftp1_jax.models.tactile import TactileEncoderBank
from ftp1_jax.models.tactile import bank_config_from_tactile_input_config
from ftp1_jax.models.tactile import groups_from_batch
from ftp1_jax.models.tactile_encoders import StateEncoder
from ftp1_jax.models.vit import ViTGeometry

PREFIX = "hpt_tactile_encoder."
SHARED_PREFIX = PREFIX + "shared_image_chunk_encoder."
SHARED_FILE = "shared_image_chunk_encoder.safetensors"


def tokenizer_rules(bank_config: TactileBankConfig, spec: TactileSensor, src_prefix: str) -> list[Rule]:
    """Rules for one FTP-1 tokenizer (keys relative to the tokenizer module, under ``src_prefix``)."""
    dst = ("encoders", spec.key)
    if spec.type == "image":
        return t3_encoder_rules(src_prefix + "vit_encoder.", dst, bank_config.image_encoder.depth)
    if spec.type == "state":
        return state_encoder_rules(src_prefix + "fourier_encoder.", dst)
    if spec.type == "binary":
        return [Rule(src_prefix + "embedding.weight", (*dst, "embedding", "embedding"))]
    # matrix: Sequential index of conv i = running count of [conv, gelu, (pool)] modules before it
    rules, seq = [], 0
    h, w = spec.shape[0], spec.shape[1]
    for i in range(bank_config.cnn_num_layers):
        for part, t, kind in (("weight", "kernel", "conv"), ("bias", "bias", "copy")):
            rules.append(Rule(f"{src_prefix}cnn_encoder.cnn.{seq}.{part}", (*dst, "convs", i, t), kind))
        pool = h > 4 or w > 4
        seq += 3 if pool else 2
        if pool:
            h, w = h // 2, w // 2
    for idx, name in ((1, "fc1"), (3, "fc2")):
        rules.append(Rule(f"{src_prefix}cnn_encoder.proj.{idx}.weight", (*dst, name, "kernel"), "linear"))
        rules.append(Rule(f"{src_prefix}cnn_encoder.proj.{idx}.bias", (*dst, name, "bias")))
    return rules


def state_encoder_rules(src_prefix: str, dst_prefix: tuple = ()) -> list[Rule]:
    """Rules for an FTP-1 ``FourierStateEncoder`` (``{src_prefix}mlp.{0,2,4}``) -> :class:`StateEncoder`."""
    return [
        Rule(f"{src_prefix}mlp.{i}.{w}", (*dst_prefix, name, t), "linear" if w == "weight" else "copy")
        for i, name in ((0, "fc1"), (2, "fc2"), (4, "fc3"))
        for w, t in (("weight", "kernel"), ("bias", "bias"))
    ]


def convert_state_encoder(
    tensors: Mapping[str, np.ndarray], *, prefix: str = "state_encoder.", fourier_dim: int = 8
) -> tuple[dict, list[str]]:
    """FTP-1's proprioception ``state_encoder.mlp.*`` (in ``model.safetensors``) -> (pure dict for
    :class:`StateEncoder`, source keys used). In/out widths come from the tensor shapes."""
    src = {k: v for k, v in tensors.items() if k.startswith(prefix)}
    w0, w4 = f"{prefix}mlp.0.weight", f"{prefix}mlp.4.weight"
    for k in (w0, w4):
        if k not in src:
            raise ConversionError(f"state encoder: missing key {k!r}")
    d_in_total, d_out = src[w0].shape[1], src[w4].shape[0]
    if d_in_total % (1 + fourier_dim):
        raise ConversionError(
            f"state encoder: key {w0!r} has {d_in_total} inputs, not a multiple of 1 + fourier_dim = {1 + fourier_dim}"
        )
    d_in = d_in_total // (1 + fourier_dim)
    target = abstract_params(lambda: StateEncoder(d_in, d_out, fourier_dim=fourier_dim, rngs=nnx.Rngs(0)))
    res = convert_by_rules(src, state_encoder_rules(prefix), target, where=f"state encoder [{prefix}*]")
    return res.params, res.used


def assembly_rules(bank_config: TactileBankConfig) -> list[Rule]:
    """Rules for the area embedding and ``unified_proj`` in ``model.safetensors``."""
    return [
        Rule(PREFIX + "func_area_idx_embedding.weight", ("area_embedding", "embedding")),
        Rule(PREFIX + "unified_proj.0.weight", ("unified_proj", "norm", "scale")),
        Rule(PREFIX + "unified_proj.0.bias", ("unified_proj", "norm", "bias")),
        Rule(PREFIX + "unified_proj.1.weight", ("unified_proj", "fc1", "kernel"), "linear"),
        Rule(PREFIX + "unified_proj.1.bias", ("unified_proj", "fc1", "bias")),
        Rule(PREFIX + "unified_proj.3.weight", ("unified_proj", "fc2", "kernel"), "linear"),
        Rule(PREFIX + "unified_proj.3.bias", ("unified_proj", "fc2", "bias")),
    ]


def shared_trunk_rules(bank_config: TactileBankConfig, src_prefix: str) -> list[Rule]:
    """Rules for ``shared_chunk_encoder.*`` + ``image_proj.*`` (relative to ``src_prefix``)."""
    dst = ("shared_image_trunk",)
    return [
        *t3_trunk_rules(src_prefix + "shared_chunk_encoder.", dst, bank_config.trunk.depth),
        Rule(src_prefix + "image_proj.weight", (*dst, "image_proj", "kernel"), "linear"),
        Rule(src_prefix + "image_proj.bias", (*dst, "image_proj", "bias")),
    ]


def _select(target: Mapping, *prefixes: tuple) -> dict:
    """The part of a pure-dict ``target`` whose paths start with one of ``prefixes``."""
    return traverse_util.unflatten_dict(
        {
            p: v
            for p, v in traverse_util.flatten_dict(target).items()
            if any(p[: len(q)] == q for q in prefixes)
        }
    )


@dataclasses.dataclass
class TactileConversionReport:
    """Where each part came from; keys used / skipped per file."""

    files: dict[str, dict[str, list[str]]] = dataclasses.field(default_factory=dict)
    notes: list[str] = dataclasses.field(default_factory=list)


def _expected_keys_match(path: pathlib.Path, rules: list[Rule], target: Mapping, src_prefix: str) -> bool:
    header, _, _ = read_safetensors_header(path)
    want = {r.src[len(src_prefix) :] for r in rules}
    if set(header) != want:
        return False
    try:
        convert_by_rules(
            {k: np.zeros(tuple(v["shape"]), np.float32) for k, v in header.items()},
            [dataclasses.replace(r, src=r.src[len(src_prefix) :]) for r in rules],
            target,
            where=str(path),
        )
    except ConversionError:
        return False
    return True


def convert_ftp1_tactile(
    ckpt_dir: str | pathlib.Path,
    bank_config: TactileBankConfig,
    *,
    model_tensors: Mapping[str, np.ndarray] | None = None,
) -> tuple[dict, set[str], TactileConversionReport]:
    """FTP-1 checkpoint dir -> (bank pure dict, model.safetensors keys used, report).

    ``model_tensors`` may pass an already loaded ``model.safetensors`` (only ``hpt_tactile_encoder.*`` is read).
    """
    ckpt_dir = pathlib.Path(ckpt_dir)
    model_file = ckpt_dir / "model.safetensors"
    if model_tensors is None:
        header, _, _ = read_safetensors_header(model_file)
        model_tensors = load_safetensors(model_file, keys={k for k in header if k.startswith(PREFIX)})
    model_tac = {k: v for k, v in model_tensors.items() if k.startswith(PREFIX)}
    target = abstract_params(lambda: TactileEncoderBank(bank_config, rngs=nnx.Rngs(0)))
    report = TactileConversionReport()
    flat: dict[tuple, np.ndarray] = {}
    used_model: set[str] = set()

    def run(source, rules, sub_paths, where, skip=()):
        """Convert one source into the ``sub_path`` roots of the target, recording the report."""
        sub_target = _select(target, *sub_paths)
        res = convert_by_rules(source, rules, sub_target, where=where, skip=skip)
        flat.update(traverse_util.flatten_dict(res.params))
        report.files.setdefault(where, {"used": [], "skipped": []})
        report.files[where]["used"] += res.used
        report.files[where]["skipped"] += res.skipped
        return res

    # 1. area embedding + unified_proj from model.safetensors
    asm_src = {
        k: v
        for k, v in model_tac.items()
        if k.startswith((PREFIX + "func_area_idx_embedding.", PREFIX + "unified_proj."))
    }
    res = run(
        asm_src,
        assembly_rules(bank_config),
        [("area_embedding",), ("unified_proj",)],
        f"{model_file} [assembly]",
    )
    used_model |= set(res.used)

    # 2. tokenizers
    tok_dir = ckpt_dir / "hpt_tokenizer"
    for spec in bank_config.specs:
        sub = ("encoders", spec.key)
        if tok_dir.is_dir():
            path = tok_dir / f"{spec.key}.safetensors"
            rules = tokenizer_rules(bank_config, spec, "")
            if not path.exists():
                sub_target = _select(target, sub)
                cands = [
                    c
                    for c in sorted(tok_dir.glob(f"{spec.sensor}_*.safetensors"))
                    if _expected_keys_match(c, rules, sub_target, "")
                ]
                if not cands:
                    raise ConversionError(
                        f"{tok_dir}: no tokenizer file {spec.key}.safetensors (and no legacy "
                        f"{spec.sensor}_*.safetensors with the expected keys and shapes)"
                    )
                report.notes.append(f"tokenizer {spec.key}: loaded legacy file {cands[0].name}")
                path = cands[0]
            run(load_safetensors(path), rules, [sub], str(path))
        else:
            src_prefix = f"{PREFIX}tokenizers.{spec.key}."
            src = {k: v for k, v in model_tac.items() if k.startswith(src_prefix)}
            if not src:
                raise ConversionError(
                    f"{ckpt_dir}: no hpt_tokenizer/ directory and no '{src_prefix}*' keys in {model_file.name}"
                )
            res = run(
                src, tokenizer_rules(bank_config, spec, src_prefix), [sub], f"{model_file} [{src_prefix}*]"
            )
            used_model |= set(res.used)
            report.notes.append(f"tokenizer {spec.key}: no hpt_tokenizer/, loaded from {model_file.name}")

    if tok_dir.is_dir():
        known = {f"{s.key}.safetensors" for s in bank_config.specs} | {SHARED_FILE}
        loaded = {pathlib.Path(w).name for w in report.files}
        extra = sorted(p.name for p in tok_dir.glob("*.safetensors") if p.name not in known | loaded)
        if extra:
            report.notes.append(f"hpt_tokenizer/ files not in the tactile config, not loaded: {extra}")

    # 3. shared image trunk + image_proj
    model_shared = {k: v for k, v in model_tac.items() if k.startswith(SHARED_PREFIX)}
    if bank_config.has_shared_trunk:
        sub = ("shared_image_trunk",)
        shared_file = tok_dir / SHARED_FILE
        if shared_file.exists():
            run(load_safetensors(shared_file), shared_trunk_rules(bank_config, ""), [sub], str(shared_file))
            if model_shared:
                # the copy in model.safetensors is superseded; check it maps cleanly, count it as used
                sub_target = _select(target, sub)
                dup = convert_by_rules(
                    model_shared,
                    shared_trunk_rules(bank_config, SHARED_PREFIX),
                    sub_target,
                    where=f"{model_file} [{SHARED_PREFIX}*]",
                )
                used_model |= set(dup.used)
                same = all(
                    np.array_equal(v, flat[p]) for p, v in traverse_util.flatten_dict(dup.params).items()
                )
                report.notes.append(
                    f"{SHARED_PREFIX}* in {model_file.name} superseded by hpt_tokenizer/{SHARED_FILE} "
                    f"({'identical' if same else 'DIFFERENT values; the tokenizer file wins'})"
                )
        elif model_shared:
            res = run(
                model_shared,
                shared_trunk_rules(bank_config, SHARED_PREFIX),
                [sub],
                f"{model_file} [{SHARED_PREFIX}*]",
            )
            used_model |= set(res.used)
        else:
            raise ConversionError(
                f"{ckpt_dir}: the bank has a shared image trunk (image tokenizers or shared_trunk=True), but "
                f"there is no hpt_tokenizer/{SHARED_FILE} and no '{SHARED_PREFIX}*' keys in {model_file.name}"
            )
    elif model_shared:
        raise ConversionError(
            f"{model_file}: has '{SHARED_PREFIX}*' keys but the bank has no shared image trunk (no image "
            "tokenizer; pass TactileBankConfig(shared_trunk=True) to keep it)"
        )

    # 4. every hpt_tactile_encoder.* key must be accounted for
    unused = sorted(k for k in model_tac if k not in used_model)
    stale = [k for k in unused if k.startswith(PREFIX + "tokenizers.")]
    if stale and tok_dir.is_dir():
        report.notes.append(
            f"{len(stale)} '{PREFIX}tokenizers.*' keys in {model_file.name} ignored (hpt_tokenizer/ wins)"
        )
        used_model |= set(stale)
        unused = [k for k in unused if k not in set(stale)]
    if unused:
        raise ConversionError(
            f"{model_file}: unexpected '{PREFIX}*' keys not mapped to the tactile bank: {unused}"
        )
    missing = [p for p in traverse_util.flatten_dict(target) if p not in flat]
    if missing:
        raise ConversionError(
            f"{ckpt_dir}: tactile bank leaves not filled: {['/'.join(map(str, p)) for p in missing]}"
        )
    return traverse_util.unflatten_dict(flat), used_model, report


# ---- config from a checkpoint ------------------------------------------------------------------------


def bank_config_from_ftp1_checkpoint(
    ckpt_dir: str | pathlib.Path,
    *,
    encoder_heads: int = 12,
    trunk_heads: int = 12,
    token_dim: int | None = None,
) -> TactileBankConfig:
    """Build the bank config of an FTP-1 checkpoint.

    Tokenizers come from ``tactile_input_config_file.json``; Fourier / CNN settings from
    ``model_config.json`` ``tactile_tokenizer_config``; widths, depths and MLP sizes from tensor shapes
    (``func_area_idx_embedding`` gives D_t and the slot count). Head counts are not visible in shapes: pass
    them (FTP-1 releases use 12 and 12).
    """
    ckpt_dir = pathlib.Path(ckpt_dir)
    tic_path = ckpt_dir / "tactile_input_config_file.json"
    if not tic_path.exists():
        raise FileNotFoundError(f"{ckpt_dir}: no tactile_input_config_file.json")
    tic = json.loads(tic_path.read_text())
    mc_path = ckpt_dir / "model_config.json"
    tok_cfg = json.loads(mc_path.read_text()).get("tactile_tokenizer_config", {}) if mc_path.exists() else {}
    header, _, _ = read_safetensors_header(ckpt_dir / "model.safetensors")
    emb_key = PREFIX + "func_area_idx_embedding.weight"
    if emb_key not in header:
        raise ConversionError(f"{ckpt_dir / 'model.safetensors'}: missing key {emb_key!r}")
    num_slots, d_emb = (int(s) for s in header[emb_key]["shape"])
    if token_dim is not None and token_dim != d_emb:
        raise ConversionError(f"{emb_key}: expected token_dim {token_dim}, found shape {(num_slots, d_emb)}")
    areas = tok_cfg.get("single_hand_num_tactile_areas")
    if areas is not None and 2 * int(areas) != num_slots:
        raise ConversionError(f"{emb_key}: {num_slots} rows but model_config has 2 x {areas} tactile areas")
    base = bank_config_from_tactile_input_config(tic, token_dim=d_emb)
    kw: dict[str, Any] = dict(
        num_slots=num_slots,
        fourier_dim=int(tok_cfg.get("fourier_dim", 8)),
        fourier_min_period=float(tok_cfg.get("fourier_min_period", 1e-3)),
        fourier_max_period=float(tok_cfg.get("fourier_max_period", 1.0)),
        cnn_num_layers=int(tok_cfg.get("cnn_num_layers", 3)),
    )
    if base.has_image:
        img = next(s for s in base.specs if s.type == "image")
        tok_file = ckpt_dir / "hpt_tokenizer" / f"{img.key}.safetensors"
        if tok_file.exists():
            h, prefix = read_safetensors_header(tok_file)[0], "vit_encoder."
        else:
            h, prefix = header, f"{PREFIX}tokenizers.{img.key}.vit_encoder."
        e = _shape(h, prefix + "cls_token", tok_file)[-1]
        patch = _shape(h, prefix + "patch_embed.proj.weight", tok_file)[-1]
        kw["patch_size"] = patch
        kw["image_encoder"] = ViTGeometry(
            e,
            block_depth(h, prefix),
            encoder_heads,
            _shape(h, prefix + "blocks.0.mlp.fc1.weight", tok_file)[0],
        )
        shared_file = ckpt_dir / "hpt_tokenizer" / SHARED_FILE
        if shared_file.exists():
            h, prefix = read_safetensors_header(shared_file)[0], "shared_chunk_encoder."
        else:
            h, prefix = header, SHARED_PREFIX + "shared_chunk_encoder."
        kw["trunk"] = ViTGeometry(
            _shape(h, prefix + "norm.weight", shared_file)[0],
            block_depth(h, prefix),
            trunk_heads,
            _shape(h, prefix + "blocks.0.mlp.fc1.weight", shared_file)[0],
        )
    return dataclasses.replace(base, **kw)


def _shape(header: Mapping[str, Any], key: str, where: Any) -> tuple[int, ...]:
    if key not in header:
        raise ConversionError(f"{where}: missing key {key!r}")
    entry = header[key]
    return tuple(int(s) for s in (entry["shape"] if isinstance(entry, Mapping) else np.shape(entry)))


def load_ftp1_tactile_bank(
    ckpt_dir: str | pathlib.Path,
    *,
    encoder_heads: int = 12,
    trunk_heads: int = 12,
    dtype: jnp.dtype = jnp.float32,
) -> tuple[TactileEncoderBank, set[str], TactileConversionReport]:
    """Build the bank of an FTP-1 checkpoint and load its weights: (bank, model keys used, report)."""
    config = bank_config_from_ftp1_checkpoint(ckpt_dir, encoder_heads=encoder_heads, trunk_heads=trunk_heads)
    params, used, report = convert_ftp1_tactile(ckpt_dir, config)
    bank = module_from_params(lambda: TactileEncoderBank(config, dtype=dtype, rngs=nnx.Rngs(0)), params)
    return bank, used, report


# ---- fixture batches ------------------------------------------------------------------------------------


def fixture_batch_groups(
    bank: TactileEncoderBank, inputs: Mapping[str, np.ndarray], k: int | str, *, domain: str | None = None
):
    """``ftp1_fixtures`` batch ``bK`` -> (domain, bank groups).

    ``inputs[f"bK/tactile/<tactile key>"]`` (B, T=1, N, *shape) are the normalised model inputs and
    ``inputs[f"bK/tactile_areas/<tactile key>"]`` (B, N) the slots; every example is present. The domain is
    the one of ``bank.config.domains`` that has every tactile key of the batch with matching shapes (or
    ``domain`` if given).
    """
    name = k if isinstance(k, str) else f"b{k}"
    prefix = f"{name}/tactile/"
    keys = sorted(key[len(prefix) :] for key in inputs if key.startswith(prefix))
    if not keys:
        raise KeyError(f"fixture inputs have no '{prefix}*' arrays")
    tactiles = {key: np.asarray(inputs[prefix + key]) for key in keys}
    areas = {}
    for key in keys:
        akey = f"{name}/tactile_areas/{key}"
        if akey not in inputs:
            raise KeyError(f"fixture inputs: missing {akey!r} for {prefix + key!r}")
        areas[key] = np.asarray(inputs[akey])
    if domain is None:
        cands = [
            d
            for d, entries in bank.config.domains.items()
            if all(
                key in entries and tuple(tactiles[key].shape[3:]) == entries[key].sensor.shape for key in keys
            )
        ]
        if len(cands) != 1:
            raise ValueError(f"batch {name}: tactile keys {keys} match domains {cands}; pass domain=")
        domain = cands[0]
    return domain, groups_from_batch(bank.config, domain, tactiles, areas)


def tactile_arrays(bank: TactileEncoderBank, groups: Mapping[str, Any]) -> dict[str, Any]:
    """All intermediate tactile arrays for ``groups`` (one jitted program): ``tokens`` (B, 48, D_t),
    ``pad_mask`` (B, 48), ``pre_unified`` (B, 48, D_t) and ``per_key/<name>/encoder_tokens`` (B, N, D_t)
    (+ ``vit_tokens`` (B, N, 1+P, E) for image keys)."""
    return _tactile_arrays(bank, dict(groups))


def tactile_intermediates(bank: TactileEncoderBank, groups: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`tactile_arrays` without its own jit, for use inside a caller's jitted program."""
    out: dict[str, Any] = {}
    for name, g in groups.items():
        out[f"per_key/{name}/encoder_tokens"] = bank.encode(g.key, g.values)
        if bank.config.spec(g.key).type == "image":
            out[f"per_key/{name}/vit_tokens"] = bank.vit_tokens(g.key, g.values)
    scattered, valid = bank.scatter(groups)
    out["pre_unified"] = bank.assemble(scattered, valid)
    out["tokens"], out["pad_mask"] = bank(groups)
    return out


_tactile_arrays = nnx.jit(tactile_intermediates)


def tactile_tokens_for_fixture_batch(
    bank: TactileEncoderBank, inputs: Mapping[str, np.ndarray], k: int | str, *, domain: str | None = None
) -> dict[str, np.ndarray]:
    """Our arrays for batch ``bK`` under the fixture's ``outputs.npz`` names:
    ``bK/tactile/tokens`` (B, 48, D_t), ``bK/tactile/pad_mask`` (B, 48), ``bK/tactile/pre_unified``,
    ``bK/tactile/per_key/<tactile key>/encoder_tokens`` (B, N, D_t) and, for image keys, ``.../vit_tokens``
    (B, N, 1+P, E)."""
    name = k if isinstance(k, str) else f"b{k}"
    _, groups = fixture_batch_groups(bank, inputs, name, domain=domain)
    return {f"{name}/tactile/{key}": np.asarray(v) for key, v in tactile_arrays(bank, groups).items()}
