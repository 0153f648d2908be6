"""T3 (``alanzjl/t3``) checkpoint -> pure-dict params for :class:`T3SensorEncoder` / :class:`T3Trunk`.

A T3 checkpoint directory holds ``encoders/<sensor>.pth`` (``ViTEncoder.state_dict()``) and ``trunk.pth``
(``TransformerTrunk.state_dict()``), plus ``decoders/`` that we do not convert (reported as skipped).
Completeness rule (one engine for every importer, :func:`ftp1_jax.conversion.tree_map.convert_tree`):
every target leaf is filled exactly once, every source key is used or reported as skipped, and a missing
key, an unexpected key or a shape mismatch raises :class:`ConversionError` naming the file, the key, the
expected and the found shape.

The geometry (width, depth, MLP width, patch, channels, token grid) is read from the state-dict shapes;
the number of heads is not visible in shapes and comes from the caller, a T3 hydra ``network`` yaml next
to the checkpoint, or timm's width -> heads table (192: 3, 384: 6, 768: 12, 1024: 16).
"""

from __future__ import annotations

import json
import math
import pathlib
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
from flax import nnx

from ftp1_jax.conversion.pos_embed import interpolate_pos_embed
from ftp1_jax.conversion.torch_pickle import load_state_dict
from ftp1_jax.conversion.tree_map import ConversionError
from ftp1_jax.conversion.tree_map import ConversionResult
from ftp1_jax.conversion.tree_map import Rule
from ftp1_jax.conversion.tree_map import convert_by_rules
from ftp1_jax.models.loading import abstract_params
from ftp1_jax.models.vit import ViTGeometry
from ftp1_jax.shared import params_io
from ftp1_jax.shared.files import atomic_write_text

STANDARD_HEADS = {192: 3, 384: 6, 768: 12, 1024: 16}


# ---- rules for timm ViT blocks ------------------------------------------------------------------------


def vit_block_rules(src_prefix: str, dst_prefix: tuple, index: int) -> list[Rule]:
    """Rules for one timm ``Block`` at ``{src_prefix}blocks.{index}.`` -> ``(*dst_prefix, 'blocks', index)``."""
    s = f"{src_prefix}blocks.{index}."
    d = (*dst_prefix, "blocks", index)
    return [
        Rule(s + "norm1.weight", (*d, "norm1", "scale")),
        Rule(s + "norm1.bias", (*d, "norm1", "bias")),
        Rule(s + "attn.qkv.weight", (*d, "attn", "qkv", "kernel"), "qkv"),
        Rule(s + "attn.qkv.bias", (*d, "attn", "qkv", "bias"), "qkv_bias"),
        Rule(s + "attn.proj.weight", (*d, "attn", "proj", "kernel"), "attn_out"),
        Rule(s + "attn.proj.bias", (*d, "attn", "proj", "bias")),
        Rule(s + "norm2.weight", (*d, "norm2", "scale")),
        Rule(s + "norm2.bias", (*d, "norm2", "bias")),
        Rule(s + "mlp.fc1.weight", (*d, "mlp", "fc1", "kernel"), "linear"),
        Rule(s + "mlp.fc1.bias", (*d, "mlp", "fc1", "bias")),
        Rule(s + "mlp.fc2.weight", (*d, "mlp", "fc2", "kernel"), "linear"),
        Rule(s + "mlp.fc2.bias", (*d, "mlp", "fc2", "bias")),
    ]


def t3_encoder_rules(src_prefix: str, dst_prefix: tuple, depth: int) -> list[Rule]:
    """Rules for a T3 ``ViTEncoder`` state dict (keys under ``src_prefix``)."""
    rules = [
        Rule(src_prefix + "cls_token", (*dst_prefix, "cls_token")),
        Rule(src_prefix + "pos_embed", (*dst_prefix, "pos_embed")),
        Rule(src_prefix + "patch_embed.proj.weight", (*dst_prefix, "patch_embed", "kernel"), "conv"),
        Rule(src_prefix + "patch_embed.proj.bias", (*dst_prefix, "patch_embed", "bias")),
    ]
    for i in range(depth):
        rules += vit_block_rules(src_prefix, dst_prefix, i)
    return rules


def t3_trunk_rules(src_prefix: str, dst_prefix: tuple, depth: int) -> list[Rule]:
    """Rules for a T3 ``TransformerTrunk`` state dict (blocks + final norm)."""
    rules = [r for i in range(depth) for r in vit_block_rules(src_prefix, dst_prefix, i)]
    return [
        *rules,
        Rule(src_prefix + "norm.weight", (*dst_prefix, "norm", "scale")),
        Rule(src_prefix + "norm.bias", (*dst_prefix, "norm", "bias")),
    ]


# ---- geometry ------------------------------------------------------------------------------------------


def _need(sd: Mapping[str, np.ndarray], key: str, ndim: int, where: str) -> tuple[int, ...]:
    if key not in sd:
        raise ConversionError(f"{where}: missing key {key!r}")
    shape = tuple(int(s) for s in np.shape(sd[key]))
    if len(shape) != ndim:
        raise ConversionError(f"{where}: key {key!r}: expected a {ndim}-D tensor, found shape {shape}")
    return shape


def block_depth(sd: Mapping[str, Any], prefix: str = "") -> int:
    """Number of ``{prefix}blocks.<i>.`` blocks (max index + 1; gaps then fail as missing keys)."""
    pat = re.compile(re.escape(prefix) + r"blocks\.(\d+)\.")
    idx = [int(m.group(1)) for k in sd if (m := pat.match(k))]
    return max(idx) + 1 if idx else 0


def _heads(width: int, num_heads: int | None, where: str) -> int:
    if num_heads is None:
        if width not in STANDARD_HEADS:
            raise ConversionError(
                f"{where}: width {width} has no standard head count ({STANDARD_HEADS}); pass num_heads"
            )
        num_heads = STANDARD_HEADS[width]
    if width % num_heads:
        raise ConversionError(f"{where}: width {width} is not divisible by num_heads {num_heads}")
    return int(num_heads)


def t3_encoder_geometry(
    sd: Mapping[str, np.ndarray],
    *,
    num_heads: int | None = None,
    img_size: tuple[int, int] | None = None,
    prefix: str = "",
    where: str = "encoder",
) -> ViTGeometry:
    """Read the encoder geometry from state-dict shapes (square token grid unless ``img_size`` given)."""
    width = _need(sd, prefix + "cls_token", 3, where)[-1]
    e, c, p, p2 = _need(sd, prefix + "patch_embed.proj.weight", 4, where)
    if p != p2 or e != width:
        raise ConversionError(
            f"{where}: key {prefix}patch_embed.proj.weight: expected ({width}, C, p, p), found {(e, c, p, p2)}"
        )
    depth = block_depth(sd, prefix)
    if depth == 0:
        raise ConversionError(f"{where}: no '{prefix}blocks.<i>.' keys")
    mlp = _need(sd, f"{prefix}blocks.0.mlp.fc1.weight", 2, where)[0]
    n_tok = _need(sd, prefix + "pos_embed", 3, where)[1]
    if img_size is None:
        g = math.isqrt(n_tok - 1)
        if g * g != n_tok - 1:
            raise ConversionError(
                f"{where}: key {prefix}pos_embed has {n_tok - 1} patch rows, not a square grid; pass img_size"
            )
        img_size = (g * p, g * p)
    return ViTGeometry(width, depth, _heads(width, num_heads, where), mlp).with_image(img_size, c, p)


def t3_trunk_geometry(
    sd: Mapping[str, np.ndarray], *, num_heads: int | None = None, prefix: str = "", where: str = "trunk"
) -> ViTGeometry:
    """Read the trunk geometry from state-dict shapes."""
    width = _need(sd, prefix + "norm.weight", 1, where)[0]
    depth = block_depth(sd, prefix)
    if depth == 0:
        raise ConversionError(f"{where}: no '{prefix}blocks.<i>.' keys")
    mlp = _need(sd, f"{prefix}blocks.0.mlp.fc1.weight", 2, where)[0]
    return ViTGeometry(width, depth, _heads(width, num_heads, where), mlp)


# ---- public conversion ---------------------------------------------------------------------------------


def convert_t3_encoder(
    state_dict: Mapping[str, np.ndarray],
    *,
    num_heads: int | None = None,
    img_size: tuple[int, int] | None = None,
    where: str = "T3 encoder",
) -> dict:
    """T3 ``ViTEncoder`` state dict -> pure dict for :class:`T3SensorEncoder` (see models/vit.py).

    ``img_size`` (H, W) other than the checkpoint's grid resizes ``pos_embed`` bicubically like T3's
    ``ViTEncoder.load`` (:func:`interpolate_pos_embed`); by default the checkpoint's square grid is kept."""
    return _convert_t3_encoder(state_dict, num_heads=num_heads, img_size=img_size, where=where)[0].params


def convert_t3_trunk(
    state_dict: Mapping[str, np.ndarray], *, num_heads: int | None = None, where: str = "T3 trunk"
) -> dict:
    """T3 ``TransformerTrunk`` state dict -> pure dict for :class:`T3Trunk` (blocks/<i>/..., norm/...)."""
    return _convert_t3_trunk(state_dict, num_heads=num_heads, where=where)[0].params


def _convert_t3_encoder(sd, *, num_heads, img_size, where) -> tuple[ConversionResult, ViTGeometry]:
    geo = t3_encoder_geometry(sd, num_heads=num_heads, img_size=img_size, where=where)
    grid = (geo.img_size[0] // geo.patch_size, geo.img_size[1] // geo.patch_size)
    if img_size is not None and np.shape(sd["pos_embed"])[1] != 1 + grid[0] * grid[1]:
        sd = dict(sd, pos_embed=interpolate_pos_embed(sd["pos_embed"], grid))
    target = abstract_params(lambda: geo.build_encoder(rngs=nnx.Rngs(0)))
    return convert_by_rules(sd, t3_encoder_rules("", (), geo.depth), target, where=where), geo


def _convert_t3_trunk(sd, *, num_heads, where) -> tuple[ConversionResult, ViTGeometry]:
    geo = t3_trunk_geometry(sd, num_heads=num_heads, where=where)
    target = abstract_params(lambda: geo.build_trunk(rngs=nnx.Rngs(0)))
    return convert_by_rules(sd, t3_trunk_rules("", (), geo.depth), target, where=where), geo


def _resolve_placeholder(value: Any, network: Mapping[str, Any]) -> Any:
    if isinstance(value, str) and (m := re.fullmatch(r"\$\{network\.(\w+)\}", value.strip())):
        return network.get(m.group(1))
    return value


def t3_heads_from_config(src_dir: pathlib.Path) -> tuple[int | None, int | None]:
    """(encoder heads, trunk heads) from a T3 hydra ``network`` yaml in ``src_dir`` or its parent."""
    try:
        import yaml
    except ImportError:
        return None, None
    for d in (src_dir, src_dir.parent):
        for path in sorted(d.glob("*.yaml")):
            try:
                cfg = yaml.safe_load(path.read_text())
            except yaml.YAMLError:
                continue
            net = cfg.get("network") if isinstance(cfg, dict) else None
            if not isinstance(net, dict):
                continue
            enc = [
                _resolve_placeholder(e.get("num_heads"), net)
                for e in (net.get("encoders") or {}).values()
                if isinstance(e, dict)
            ]
            trunk = _resolve_placeholder((net.get("shared_trunk") or {}).get("num_heads"), net)
            enc_heads = enc[0] if enc else net.get("encoder_heads")
            return (int(enc_heads) if enc_heads else None, int(trunk) if trunk else None)
    return None, None


def convert_t3_checkpoint(
    src_dir: str | pathlib.Path,
    *,
    num_heads: int | None = None,
    trunk_num_heads: int | None = None,
) -> tuple[dict[str, dict], dict, dict]:
    """T3 checkpoint dir -> (encoders {sensor: pure dict}, trunk pure dict, report).

    Heads: arguments, else a hydra ``network`` yaml beside the checkpoint, else the width table.
    The report lists, per file, the geometry, the keys used and skipped; ``decoders/`` are skipped.
    """
    src_dir = pathlib.Path(src_dir)
    enc_files = sorted((src_dir / "encoders").glob("*.pth"))
    trunk_file = src_dir / "trunk.pth"
    if not enc_files and not trunk_file.exists():
        raise FileNotFoundError(f"{src_dir}: no encoders/<sensor>.pth and no trunk.pth (not a T3 checkpoint)")
    cfg_enc, cfg_trunk = t3_heads_from_config(src_dir)
    num_heads = num_heads if num_heads is not None else cfg_enc
    trunk_num_heads = trunk_num_heads if trunk_num_heads is not None else (cfg_trunk or num_heads)
    report: dict[str, Any] = {"source": str(src_dir), "files": {}, "skipped_files": []}
    encoders: dict[str, dict] = {}
    for f in enc_files:
        res, geo = _convert_t3_encoder(load_state_dict(f), num_heads=num_heads, img_size=None, where=str(f))
        encoders[f.stem] = res.params
        report["files"][str(f.relative_to(src_dir))] = {
            "geometry": geo.to_dict(),
            "used": res.used,
            "skipped": res.skipped,
        }
    trunk: dict = {}
    if trunk_file.exists():
        res, geo = _convert_t3_trunk(
            load_state_dict(trunk_file), num_heads=trunk_num_heads, where=str(trunk_file)
        )
        trunk = res.params
        report["files"]["trunk.pth"] = {
            "geometry": geo.to_dict(),
            "used": res.used,
            "skipped": res.skipped,
        }
    report["skipped_files"] = sorted(
        str(p.relative_to(src_dir)) for p in (src_dir / "decoders").glob("*.pth")
    )
    return encoders, trunk, report


def save_t3_orbax(
    dst: str | pathlib.Path, encoders: Mapping[str, dict], trunk: dict, report: dict
) -> pathlib.Path:
    """Write ``{"encoders": {sensor: ...}, "trunk": ...}`` with the project's params layout
    (``shared/params_io.save_params``: ``dst/params`` holding ``{"params": tree}``, str keys) and the report (with
    each file's geometry) as ``dst/t3_conversion.json``."""
    dst = pathlib.Path(dst).absolute()
    if (dst / "params").exists():
        raise FileExistsError(f"{dst / 'params'} already exists; choose an empty destination")
    dst.mkdir(parents=True, exist_ok=True)
    params_io.save_params(dst / "params", {"encoders": dict(encoders), "trunk": trunk})
    atomic_write_text(dst / "t3_conversion.json", json.dumps(report, indent=1))
    return dst / "params"


def main_convert(src: pathlib.Path, dst: pathlib.Path) -> dict:
    """``scripts/convert_weights.py t3 SRC DST``: convert a T3 checkpoint dir and write it with Orbax."""
    encoders, trunk, report = convert_t3_checkpoint(pathlib.Path(src))
    save_t3_orbax(dst, encoders, trunk, report)
    return report


# FTP-1 sensor name -> T3 encoder file stem (FTP-1's T3_PRETRAINED_SENSOR_NAME_MAP; T3 names map to themselves)
FTP1_SENSOR_TO_T3 = {
    "GelSightMini": "mini",
    "GelSightWedge": "wedge",
    "GelSightSvelte": "svelte",
    "GelSightFinray": "finray",
    "DIGIT": "digit",
    "DenseTact2": "densetact",
}


def load_params(path: str | pathlib.Path, *, image_shape: tuple[int, int, int] = (224, 224, 3)) -> dict:
    """T3 weights keyed like the FTP-1 model, for ``init.t3_checkpoint`` (``training/weights.py``).

    ``path`` is a raw T3 checkpoint dir (``encoders/*.pth``, ``trunk.pth``) or the output of
    :func:`main_convert`. Returns ``{"tactile": {"shared_image_trunk": {blocks, norm}, "encoders":
    {"<sensor>_image_224_224_3": ...}}}``: the trunk without ``image_proj`` (T3 has none), and each T3
    encoder under the tokenizer key of every FTP-1 sensor name that maps to it (and its own T3 name), at
    ``image_shape`` (FTP-1's loader always delivers 224x224x3); keys the model lacks are the caller's to skip.
    """
    path = pathlib.Path(path)
    if (path / "params").exists() and (path / "t3_conversion.json").exists():
        tree = params_io.load_params(path / "params")
        encoders, trunk = tree.get("encoders", {}), tree.get("trunk", {})
    else:
        encoders, trunk, _ = convert_t3_checkpoint(path)
    h, w, c = image_shape
    out_enc: dict[str, dict] = {}
    for stem, params in encoders.items():
        grid = np.shape(params["pos_embed"])[1] - 1
        if grid != (h // 16) * (w // 16) or np.shape(params["patch_embed"]["kernel"])[2] != c:
            raise ConversionError(
                f"{path}: encoder {stem}: pos_embed {np.shape(params['pos_embed'])} / patch kernel "
                f"{np.shape(params['patch_embed']['kernel'])} do not fit image shape {image_shape}"
            )
        names = [stem, *(ftp1 for ftp1, t3_name in FTP1_SENSOR_TO_T3.items() if t3_name == stem)]
        for name in names:
            out_enc[f"{name}_image_{h}_{w}_{c}"] = params
    tactile: dict[str, Any] = {}
    if trunk:
        tactile["shared_image_trunk"] = trunk
    if out_enc:
        tactile["encoders"] = out_enc
    return {"tactile": tactile}
