"""T3 parity: run our T3 encoder + trunk on a ``t3_fixtures/<name>`` folder and write our arrays.

    python -m ftp1_jax.tools.parity t3 --fixture DIR --out PRED.npz

Reads ``checkpoint/`` (``encoders/<sensor>.pth``, ``trunk.pth``), the heads from ``fixture_meta.json``
(``geometry.num_heads``) or ``t3_network.yaml``, the geometry from the state-dict shapes, and
``inputs.npz:pixel_values`` (B, 3, H, W); never ``outputs.npz``. Writes ``encoder_embed_tokens``,
``encoder_tokens``, ``trunk_tokens``, ``cls_feature``, ``trunk_global_pool``.
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.conversion import t3
from ftp1_jax.conversion.torch_pickle import load_state_dict
from ftp1_jax.models.loading import module_from_params


def _fixture_heads(fixture: pathlib.Path) -> tuple[int | None, int | None]:
    meta_path = fixture / "fixture_meta.json"
    if meta_path.exists():
        geo = json.loads(meta_path.read_text()).get("geometry", {})
        if "num_heads" in geo:
            return int(geo["num_heads"]), int(geo.get("trunk_num_heads", geo["num_heads"]))
    return t3.t3_heads_from_config(fixture / "checkpoint")


def build_from_fixture(
    fixture: pathlib.Path, sensor: str | None = None, img_size: tuple[int, int] | None = None
):
    """Return (encoder, trunk, sensor) built from the fixture's geometry and loaded with its weights.

    ``img_size`` (H, W) other than the checkpoint's grid interpolates ``pos_embed`` as T3's loader does."""
    ckpt = fixture / "checkpoint"
    enc_heads, trunk_heads = _fixture_heads(fixture)
    files = sorted((ckpt / "encoders").glob("*.pth"))
    if sensor is None:
        if len(files) != 1:
            raise ValueError(
                f"{ckpt / 'encoders'}: expected one encoder .pth (or pass sensor), found {files}"
            )
        sensor = files[0].stem
    enc_file = ckpt / "encoders" / f"{sensor}.pth"
    enc_sd = load_state_dict(enc_file)
    geo_e = t3.t3_encoder_geometry(enc_sd, num_heads=enc_heads, img_size=img_size, where=str(enc_file))
    encoder = module_from_params(
        lambda: geo_e.build_encoder(rngs=nnx.Rngs(0)),
        t3.convert_t3_encoder(enc_sd, num_heads=enc_heads, img_size=img_size, where=str(enc_file)),
    )
    trunk_sd = load_state_dict(ckpt / "trunk.pth")
    geo_t = t3.t3_trunk_geometry(trunk_sd, num_heads=trunk_heads, where=str(ckpt / "trunk.pth"))
    trunk = module_from_params(
        lambda: geo_t.build_trunk(rngs=nnx.Rngs(0)), t3.convert_t3_trunk(trunk_sd, num_heads=trunk_heads)
    )
    return encoder, trunk, sensor


@jax.jit
def _forward(encoder: nnx.Module, trunk: nnx.Module, images: jax.Array) -> dict[str, jax.Array]:
    embed = encoder.embed(images)
    x = embed
    for block in encoder.blocks:
        x = block(x)
    tokens = trunk(x, pooling="none")
    return {
        "encoder_embed_tokens": embed,
        "encoder_tokens": x,
        "trunk_tokens": tokens,
        "cls_feature": tokens[:, 0],
        "trunk_global_pool": trunk(x, pooling="global"),
    }


def run(fixture: pathlib.Path, out: pathlib.Path) -> dict[str, np.ndarray]:
    """Compute every ``outputs.npz`` array of a T3 fixture from its inputs; write them to ``out``."""
    fixture = pathlib.Path(fixture)
    with np.load(fixture / "inputs.npz") as inputs:
        if "pixel_values" not in inputs:
            raise KeyError(f"{fixture / 'inputs.npz'}: no 'pixel_values' (B, 3, H, W); has {sorted(inputs)}")
        pixels = np.asarray(inputs["pixel_values"], np.float32)
    if pixels.ndim != 4:
        raise ValueError(
            f"{fixture / 'inputs.npz'}: pixel_values expected (B, C, H, W), found {pixels.shape}"
        )
    encoder, trunk, _ = build_from_fixture(fixture, img_size=(pixels.shape[2], pixels.shape[3]))
    if pixels.shape[1] != encoder.in_chans:
        raise ValueError(
            f"{fixture / 'inputs.npz'}: pixel_values expected (B, {encoder.in_chans}, H, W), found {pixels.shape}"
        )
    images = jnp.asarray(pixels.transpose(0, 2, 3, 1))
    arrays = {k: np.asarray(v) for k, v in _forward(encoder, trunk, images).items()}
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, **arrays)
    return arrays
