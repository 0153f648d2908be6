"""T3 importer: numerical parity with T3's own outputs, the completeness rule and the Orbax writer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from flax import nnx
from flax.traverse_util import flatten_dict

from ftp1_jax.conversion import pos_embed
from ftp1_jax.conversion import t3
from ftp1_jax.conversion import tree_map
from ftp1_jax.conversion.torch_pickle import load_state_dict
from ftp1_jax.models.loading import abstract_params
from ftp1_jax.models.loading import module_from_params
from ftp1_jax.models.vit import ViTGeometry
from ftp1_jax.tools import parity_t3

OUTPUTS = ("encoder_embed_tokens", "encoder_tokens", "trunk_tokens", "cls_feature", "trunk_global_pool")


@pytest.fixture(scope="module")
def fixture_dir(shared_reference):
    return shared_reference / "t3_fixtures" / "tiny_a"


@pytest.fixture(scope="module")
def state_dicts(fixture_dir):
    ckpt = fixture_dir / "checkpoint"
    return load_state_dict(ckpt / "encoders" / "mini.pth"), load_state_dict(ckpt / "trunk.pth")


def test_t3_parity_all_outputs(fixture_dir, tmp_path):
    out = tmp_path / "pred.npz"
    ours = parity_t3.run(fixture_dir, out)
    with np.load(fixture_dir / "outputs.npz") as ref, np.load(out) as written:
        assert set(ours) == set(OUTPUTS) == set(ref.files) == set(written.files)
        errors = {}
        for name in OUTPUTS:
            assert ours[name].shape == ref[name].shape, name
            np.testing.assert_array_equal(written[name], ours[name])
            err = float(np.abs(ours[name] - ref[name]).max())
            errors[name] = err
            assert err <= 1e-4 * max(1.0, float(np.abs(ref[name]).max())), (name, err)
    print("T3 tiny_a max abs errors:", errors)
    # the fixture's own eps sensitivity is ~1e-3: our errors must be far below it
    assert errors["trunk_tokens"] < 1e-5


def test_t3_geometry_and_heads(fixture_dir, state_dicts):
    enc_sd, trunk_sd = state_dicts
    assert t3.t3_heads_from_config(fixture_dir / "checkpoint") == (4, 4)
    geo = t3.t3_encoder_geometry(enc_sd, num_heads=4)
    assert (geo.width, geo.depth, geo.mlp_dim, geo.patch_size, geo.in_chans, geo.img_size) == (
        64,
        2,
        256,
        16,
        3,
        (224, 224),
    )
    geo_t = t3.t3_trunk_geometry(trunk_sd, num_heads=4)
    assert geo_t == ViTGeometry(64, 3, 4, 256)  # a trunk has no image input
    with pytest.raises(ValueError, match=r"build_encoder: \['patch_size', 'in_chans', 'img_size'\] unset"):
        geo_t.build_encoder(rngs=nnx.Rngs(0))
    # width 64 has no standard head count: refusing beats guessing
    with pytest.raises(t3.ConversionError, match="pass num_heads"):
        t3.t3_encoder_geometry(enc_sd)


def test_t3_qkv_layout(state_dicts):
    enc_sd, _ = state_dicts
    params = t3.convert_t3_encoder(enc_sd, num_heads=4)
    w = enc_sd["blocks.1.attn.qkv.weight"]  # (3D, D) rows [q | k | v], head-major inside each
    kern = params["blocks"][1]["attn"]["qkv"]["kernel"]  # (D, 3, N, H)
    assert kern.shape == (64, 3, 4, 16)
    np.testing.assert_array_equal(kern[:, 1, 2, 5], w[64 + 2 * 16 + 5])  # k, head 2, dim 5
    np.testing.assert_array_equal(
        params["patch_embed"]["kernel"][3, 7, 1], enc_sd["patch_embed.proj.weight"][:, 1, 3, 7]
    )


def test_t3_mismatched_shape_is_named(state_dicts):
    enc_sd, _ = state_dicts
    bad = dict(enc_sd)
    bad["blocks.1.mlp.fc2.weight"] = np.zeros((64, 255), np.float32)
    with pytest.raises(
        t3.ConversionError,
        match=r"'blocks\.1\.mlp\.fc2\.weight': expected shape \(64, 256\), found \(64, 255\)",
    ):
        t3.convert_t3_encoder(bad, num_heads=4, where="mini.pth")


def test_t3_extra_key_is_named(state_dicts):
    _, trunk_sd = state_dicts
    bad = dict(trunk_sd)
    bad["head.weight"] = np.zeros((10, 64), np.float32)
    with pytest.raises(t3.ConversionError, match=r"trunk\.pth: unexpected keys .*'head\.weight'"):
        t3.convert_t3_trunk(bad, num_heads=4, where="trunk.pth")


def test_t3_missing_key_is_named(state_dicts):
    enc_sd, trunk_sd = state_dicts
    bad = {k: v for k, v in trunk_sd.items() if k != "blocks.2.norm2.bias"}
    with pytest.raises(t3.ConversionError, match=r"missing key 'blocks\.2\.norm2\.bias'"):
        t3.convert_t3_trunk(bad, num_heads=4)
    bad = {k: v for k, v in enc_sd.items() if k != "cls_token"}
    with pytest.raises(t3.ConversionError, match=r"missing key 'cls_token'"):
        t3.convert_t3_encoder(bad, num_heads=4)


def test_t3_main_convert_writes_orbax(fixture_dir, state_dicts, tmp_path):
    from ftp1_jax.shared.params_io import load_params

    dst = tmp_path / "t3_jax"
    report = t3.main_convert(fixture_dir / "checkpoint", dst)
    assert set(report["files"]) == {"encoders/mini.pth", "trunk.pth"}
    assert report["files"]["trunk.pth"]["skipped"] == []
    assert len(report["files"]["encoders/mini.pth"]["used"]) == 28
    assert (
        json.loads((dst / "t3_conversion.json").read_text())["files"]["trunk.pth"]["geometry"]["num_heads"]
        == 4
    )
    back = load_params(dst / "params")
    enc_sd, trunk_sd = state_dicts
    expected = {
        "encoders": {"mini": t3.convert_t3_encoder(enc_sd, num_heads=4)},
        "trunk": t3.convert_t3_trunk(trunk_sd, num_heads=4),
    }
    flat_back = flatten_dict(back)
    flat_exp = {tuple(str(k) for k in p): v for p, v in flatten_dict(expected).items()}
    assert set(flat_back) == set(flat_exp)
    for p, v in flat_exp.items():
        np.testing.assert_array_equal(np.asarray(flat_back[p]), v)
    # loadable into a fresh module straight from the file's (string-keyed) tree
    enc = module_from_params(
        lambda: t3.t3_encoder_geometry(enc_sd, num_heads=4).build_encoder(rngs=nnx.Rngs(0)),
        back["encoders"]["mini"],
    )
    np.testing.assert_array_equal(np.asarray(enc.pos_embed[...]), enc_sd["pos_embed"])
    with pytest.raises(FileExistsError):
        t3.main_convert(fixture_dir / "checkpoint", dst)


def test_pos_embed_bicubic_matches_torch_rule():
    # torch cubic convolution, A = -0.75: taps at t = 0.5 weigh [-3/32, 19/32, 19/32, -3/32]
    np.testing.assert_allclose(
        pos_embed.cubic_weights(np.array([0.5]))[0], [-0.09375, 0.59375, 0.59375, -0.09375]
    )
    rng = np.random.default_rng(0)
    pe = rng.normal(size=(1, 1 + 16, 3)).astype(np.float32)
    np.testing.assert_array_equal(pos_embed.interpolate_pos_embed(pe, (4, 4)), pe)
    out = pos_embed.interpolate_pos_embed(pe, (8, 8))
    assert out.shape == (1, 65, 3)
    np.testing.assert_array_equal(out[:, 0], pe[:, 0])  # CLS row untouched
    grid = pe[0, 1:].reshape(4, 4, 3).astype(np.float64)
    # output (5, 6) -> source (2.25, 2.75): rows 1..4 (clamped to 3) x cols 1..4 (clamped to 3)
    wy, wx = pos_embed.cubic_weights(np.array([0.25, 0.75]))
    rows, cols = np.clip(np.arange(1, 5), 0, 3), np.clip(np.arange(1, 5), 0, 3)
    expected = np.einsum("i,j,ijd->d", wy, wx, grid[rows][:, cols])
    np.testing.assert_allclose(out[0, 1 + 5 * 8 + 6], expected, rtol=1e-6)
    const = pos_embed.interpolate_pos_embed(np.ones((1, 17, 2), np.float32), (6, 6))
    np.testing.assert_allclose(const, 1.0, rtol=1e-6)


def test_t3_encoder_at_other_image_size(state_dicts):
    enc_sd, _ = state_dicts
    params = t3.convert_t3_encoder(enc_sd, num_heads=4, img_size=(112, 112))
    assert params["pos_embed"].shape == (1, 1 + 49, 64)
    enc = module_from_params(
        lambda: t3.t3_encoder_geometry(enc_sd, num_heads=4, img_size=(112, 112)).build_encoder(
            rngs=nnx.Rngs(0)
        ),
        params,
    )
    assert enc(np.zeros((1, 112, 112, 3), np.float32)).shape == (1, 50, 64)


def test_full_size_t3_medium_key_set_is_exactly_covered(shared_reference):
    """Rules + abstract full-size modules (no allocation) reproduce t3_medium's key list and shapes."""
    listing = json.loads((shared_reference / "t3_fixtures" / "t3_medium_state_dict_keys.json").read_text())
    cfg = listing["config"]
    enc_geo = ViTGeometry(cfg["embed_dim"], cfg["encoder_depth"], cfg["num_heads"], 3072).with_image(
        (224, 224), 3, 16
    )
    trunk_geo = ViTGeometry(cfg["embed_dim"], cfg["trunk_depth"], cfg["num_heads"], 3072)
    for part, build, rules in (
        ("encoder", enc_geo.build_encoder, t3.t3_encoder_rules("", (), enc_geo.depth)),
        ("trunk", trunk_geo.build_trunk, t3.t3_trunk_rules("", (), trunk_geo.depth)),
    ):
        target = flatten_dict(abstract_params(lambda build=build: build(rngs=nnx.Rngs(0))))
        by_str = {tree_map.path_str(p): v for p, v in target.items()}
        ours = {
            r.src: tree_map.source_shape(r.kind, tuple(by_str[tree_map.path_str(r.dst)].shape)) for r in rules
        }
        theirs = {e["key"]: tuple(e["shape"]) for e in listing[part]["keys"]}
        assert ours == theirs, part
        assert len(rules) == len(target) == listing[part]["num_keys"]
        assert sum(math.prod(v.shape) for v in target.values()) == listing[part]["num_params"]


def test_load_params_keyed_like_ftp1_model(fixture_dir, tmp_path):
    raw = t3.load_params(fixture_dir / "checkpoint")
    assert set(raw) == {"tactile"} and set(raw["tactile"]) == {"shared_image_trunk", "encoders"}
    assert set(raw["tactile"]["encoders"]) == {"mini_image_224_224_3", "GelSightMini_image_224_224_3"}
    assert set(raw["tactile"]["shared_image_trunk"]) == {"blocks", "norm"}
    t3.main_convert(fixture_dir / "checkpoint", tmp_path / "conv")
    conv = t3.load_params(tmp_path / "conv")
    fa = {tuple(map(str, p)): v for p, v in flatten_dict(raw).items()}
    fb = {tuple(map(str, p)): v for p, v in flatten_dict(conv).items()}
    assert set(fa) == set(fb)
    for p in fa:
        np.testing.assert_array_equal(np.asarray(fb[p]), fa[p])
    with pytest.raises(t3.ConversionError, match="do not fit image shape"):
        t3.load_params(fixture_dir / "checkpoint", image_shape=(32, 32, 3))
