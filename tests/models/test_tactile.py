"""Tactile encoders and the 48-slot assembly: layout, masking, cond-gating, errors (toy sizes)."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ftp1_jax.embodiment.schema import unique_sensors
from ftp1_jax.models import tactile as T
from ftp1_jax.models import tactile_encoders as E
from ftp1_jax.models.vit import T3SensorEncoder

D_T = 8
IMG, TAX, FT, BIN = "Gel_image_32_32_3", "Tax_matrix_4_4_3", "FT_state_6", "Bin_binary_1"


@pytest.fixture(scope="module")
def bank() -> T.TactileEncoderBank:
    config = T.TactileBankConfig(
        token_dim=D_T,
        specs=unique_sensors(
            [
                ("Gel", "image", (32, 32, 3)),
                ("Tax", "matrix", (4, 4, 3)),
                ("FT", "state", (6,)),
                ("Bin", "binary", (1,)),
            ]
        ),
        image_encoder=T.ViTGeometry(16, 1, 2, 32),
        trunk=T.ViTGeometry(16, 1, 2, 32),
    )
    # abstract build + numpy random params: no eager init ops to compile (keeps the test fast)
    abstract = nnx.eval_shape(lambda: T.TactileEncoderBank(config, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    rng = np.random.default_rng(0)
    pure = jax.tree_util.tree_map(
        lambda s: jnp.asarray(rng.normal(size=s.shape) / math.sqrt(max(s.shape[0], 1)), jnp.float32),
        nnx.to_pure_dict(state),
    )
    nnx.replace_by_pure_dict(state, pure)
    return nnx.merge(graphdef, state)


def _groups(b=2, *, tax_present=(True, True), tax_values=None, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.normal(size=(b, 2, 32, 32, 3))
    ft = rng.normal(size=(b, 1, 6))
    tax = rng.normal(size=(b, 2, 4, 4, 3)).astype(np.float32) if tax_values is None else tax_values
    return {
        "right_tactile_gripper": T.TactileGroup(
            IMG, jnp.asarray(img, jnp.float32), jnp.array([[0, 1]] * b), jnp.ones(b, bool)
        ),
        "left_tactile_taxel": T.TactileGroup(
            TAX, jnp.asarray(tax), jnp.array([[26, 27]] * b), jnp.array(tax_present)
        ),
        "right_tactile_ft": T.TactileGroup(
            FT, jnp.asarray(ft, jnp.float32), jnp.array([[15]] * b), jnp.ones(b, bool)
        ),
    }


_call = nnx.jit(lambda m, g: m(g))


@nnx.jit
def _pieces(m, groups):
    encoded = {name: m.encode(g.key, g.values) for name, g in groups.items()}
    return encoded, m.assemble(*m.scatter(groups))


_unified = nnx.jit(lambda m, x: m.unified_proj(x))


def test_fourier_scaling_factors_within_one_ulp_of_ftp1(shared_reference):
    ref = np.load(shared_reference / "ftp1_fixtures" / "tiny_a" / "outputs.npz")[
        "constants/fourier_scaling_factor_f32"
    ]
    ours = E.fourier_scaling_factors(8, 1e-3, 1.0)
    assert ours.dtype == np.float32
    # float32 pow: bitwise FTP-1's where numpy's pow is libm's; numpy's AVX-512 SIMD pow may round the last
    # bit differently, so one float32 ulp is allowed (and the ulps printed).
    print("ulps from FTP-1's factors:", np.abs(ours.view(np.int32) - ref.view(np.int32)).tolist())
    np.testing.assert_array_max_ulp(ours, ref, maxulp=1)


def test_fourier_feature_channel_order():
    x = np.array([[0.1, -0.3], [0.7, 0.0]], np.float32)
    s = E.fourier_scaling_factors(8)
    got = np.asarray(E.fourier_embed(jnp.asarray(x)))
    assert got.shape == (2, 2 + 16)
    np.testing.assert_array_equal(got[:, :2], x)
    for d in range(2):
        for j in range(4):
            np.testing.assert_allclose(got[:, 2 + d * 8 + j], np.sin(x[:, d] * s[j]), atol=2e-6)
            np.testing.assert_allclose(got[:, 2 + d * 8 + 4 + j], np.cos(x[:, d] * s[j]), atol=2e-6)


@pytest.mark.parametrize(
    ("shape", "pools", "out_hw"),
    [
        ((4, 4, 3), (False, False, False), (4, 4)),
        ((16, 16), (True, True, False), (4, 4)),
        ((5, 9, 2), (True, False, False), (2, 4)),
    ],
)
def test_array_encoder_pooling_rule(shape, pools, out_hw):
    enc = nnx.eval_shape(lambda: E.ArrayEncoder(shape, D_T, rngs=nnx.Rngs(0)))
    assert enc.pools == pools and enc.out_hw == out_hw
    c = 1 if len(shape) == 2 else shape[2]
    assert enc.convs[0].kernel.shape == (3, 3, 9 * c, 2 * D_T)
    assert enc.fc1.kernel.shape == (2 * D_T * math.prod(out_hw), 2 * D_T)


def test_bank_param_tree_layout(bank):
    pd = nnx.to_pure_dict(nnx.state(bank, nnx.Param))
    assert set(pd) == {"encoders", "area_embedding", "unified_proj", "shared_image_trunk"}
    assert set(pd["encoders"]) == {IMG, TAX, FT, BIN}
    assert pd["area_embedding"]["embedding"].shape == (48, D_T)
    assert pd["encoders"][IMG]["pos_embed"].shape == (1, 5, 16)
    assert pd["encoders"][IMG]["blocks"][0]["attn"]["qkv"]["kernel"].shape == (16, 3, 2, 8)
    assert pd["encoders"][BIN]["embedding"]["embedding"].shape == (2, D_T)
    assert pd["encoders"][FT]["fc1"]["kernel"].shape == (54, 2 * D_T)
    assert pd["shared_image_trunk"]["image_proj"]["kernel"].shape == (16, D_T)
    assert set(pd["unified_proj"]) == {"norm", "fc1", "fc2"}
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(pd))


def test_scatter_area_embedding_and_rezero(bank):
    groups = _groups()
    tokens, valid = _call(bank, groups)
    expected_slots = {0, 1, 26, 27, 15}
    assert tokens.shape == (2, 48, D_T) and valid.dtype == jnp.bool_
    assert {int(s) for s in np.nonzero(np.asarray(valid[0]))[0]} == expected_slots
    assert bool(jnp.all(tokens[~valid] == 0.0))
    # reference assembly in numpy from the per-key encoder outputs
    scattered = np.zeros((2, 48, D_T), np.float32)
    encoded, pre_ours = _pieces(bank, groups)
    for name, g in groups.items():
        enc = np.asarray(encoded[name])
        for n, slot in enumerate(np.asarray(g.areas[0])):
            scattered[:, slot] = enc[:, n]
    mask = np.asarray(valid)[..., None]
    emb = np.asarray(bank.area_embedding.embedding[...])
    pre = scattered + emb[None] * mask
    np.testing.assert_allclose(np.asarray(pre_ours), pre, atol=1e-6)
    ref = np.asarray(_unified(bank, jnp.asarray(pre))) * mask
    np.testing.assert_allclose(np.asarray(tokens), ref, atol=1e-5)
    assert float(np.abs(np.asarray(tokens)[:, 26]).max()) > 1e-3  # left-hand slot really written


def test_absent_group_garbage_never_reaches_output(bank):
    nan_tax = np.full((2, 2, 4, 4, 3), np.nan, np.float32)
    with_absent = _groups(tax_present=(False, False), tax_values=nan_tax)
    without = {k: v for k, v in _groups().items() if k != "left_tactile_taxel"}
    tok_a, valid_a = _call(bank, with_absent)
    tok_b, valid_b = _call(bank, without)
    assert bool(jnp.all(jnp.isfinite(tok_a)))
    np.testing.assert_array_equal(np.asarray(valid_a), np.asarray(valid_b))
    np.testing.assert_allclose(np.asarray(tok_a), np.asarray(tok_b), atol=1e-6)
    assert not bool(valid_a[:, 26:28].any())


def test_partially_present_group_masks_per_example(bank):
    tax = np.random.default_rng(1).normal(size=(2, 2, 4, 4, 3)).astype(np.float32)
    tax[1] = np.nan  # example 1 lacks the sensor (garbage there)
    tok, valid = _call(bank, _groups(tax_present=(True, False), tax_values=tax))
    assert bool(jnp.all(jnp.isfinite(tok)))
    assert bool(valid[0, 26]) and not bool(valid[1, 26])
    assert bool(jnp.all(tok[1, 26:28] == 0))
    tax_ok = tax.copy()
    tax_ok[1] = 0.5
    tok_all, _ = _call(bank, _groups(tax_values=tax_ok))
    np.testing.assert_allclose(np.asarray(tok[0]), np.asarray(tok_all[0]), atol=1e-6)


def _top_level_primitives(jaxpr) -> list[str]:
    names = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("pjit", "jit", "closed_call"):
            names += _top_level_primitives(eqn.params["jaxpr"].jaxpr)
        else:
            names.append(eqn.primitive.name)
    return names


def test_encoders_run_under_cond(bank):
    groups = _groups()
    closed = jax.make_jaxpr(lambda g: bank(g))(groups)
    top = _top_level_primitives(closed.jaxpr)
    assert top.count("cond") == len(groups)
    # every encoder op (patch conv, 3x3 convs) sits inside a cond branch, none at top level
    assert "conv_general_dilated" not in top
    conds = [e for e in closed.jaxpr.eqns if e.primitive.name == "cond"]
    branch_text = " ".join(str(br) for e in conds for br in e.params["branches"])
    assert "conv_general_dilated" in branch_text


def test_unknown_key_and_bad_shapes_raise(bank):
    groups = _groups()
    groups["x"] = T.TactileGroup(
        "Nope_state_3", jnp.zeros((2, 1, 3)), jnp.zeros((2, 1), jnp.int32), jnp.ones(2, bool)
    )
    with pytest.raises(
        KeyError, match=r"group 'x'.*unknown tactile tokenizer key 'Nope_state_3'.*FT_state_6"
    ):
        bank(groups)
    groups = _groups()
    groups["right_tactile_ft"] = T.TactileGroup(
        FT, jnp.zeros((2, 1, 7)), jnp.array([[15]] * 2), jnp.ones(2, bool)
    )
    with pytest.raises(
        ValueError,
        match=r"group 'right_tactile_ft' \(key FT_state_6\): expected values \(B, N, 6\), found \(2, 1, 7\)",
    ):
        bank(groups)
    with pytest.raises(ValueError, match="groups is empty"):
        bank({})


def test_binary_encoder_and_dtype(bank):
    enc = bank.encoders[BIN]
    out = enc(jnp.array([[0.0], [1.0], [0.6]]))
    table = np.asarray(enc.embedding.embedding[...])
    np.testing.assert_array_equal(np.asarray(out), table[[0, 1, 0]])  # 0.6 truncates to 0 like torch .long()
    bf = nnx.eval_shape(lambda: T.TactileEncoderBank(bank.config, dtype=jnp.bfloat16, rngs=nnx.Rngs(0)))
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(nnx.state(bf, nnx.Param)))
    bf16_bank = nnx.merge(nnx.graphdef(bf), nnx.state(bank))
    tok16, _ = _call(bf16_bank, _groups())
    tok32, _ = _call(bank, _groups())
    assert tok16.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(tok16, np.float32), np.asarray(tok32), atol=0.15)


def test_config_from_tactile_input_config_and_groups(shared_reference):
    cfg_json = json.loads(
        (
            shared_reference / "ftp1_fixtures" / "tiny_a" / "checkpoint" / "tactile_input_config_file.json"
        ).read_text()
    )
    config = T.bank_config_from_tactile_input_config(cfg_json, token_dim=D_T)
    assert [s.key for s in config.specs] == [
        "GelSightMini_image_32_32_3",
        "TinyTaxel3D_matrix_4_4_3",
        "WristFT6_state_6",
    ]
    entry = config.resolve("TinyGripper_Train", "right_tactile_taxel")
    assert entry.areas == (2, 3) and entry.frames == 1
    with pytest.raises(KeyError, match="has no tactile key 'left_tactile_palm'"):
        config.resolve("TinyGripper_Train", "left_tactile_palm")
    groups = T.groups_from_batch(
        config,
        "TinyGripper_Train",
        {"right_tactile_ft": np.zeros((3, 1, 1, 6), np.float32)},
        {"right_tactile_ft": np.full((3, 1), 15)},
    )
    g = groups["right_tactile_ft"]
    assert g.key == "WristFT6_state_6" and g.values.shape == (3, 1, 6) and g.present.tolist() == [True] * 3
    with pytest.raises(NotImplementedError, match="history T=2"):
        T.groups_from_batch(
            config,
            "TinyGripper_Train",
            {"right_tactile_ft": np.zeros((3, 2, 1, 6))},
            {"right_tactile_ft": np.full((3, 1), 15)},
        )


def test_t3_sensor_encoder_rejects_bad_sizes():
    with pytest.raises(ValueError, match="20x32 is not divisible by the patch size 16"):
        T3SensorEncoder(img_size=(20, 32), width=8, depth=1, num_heads=2, mlp_dim=16, rngs=nnx.Rngs(0))
    enc = nnx.eval_shape(
        lambda: T3SensorEncoder(
            img_size=(32, 48), width=8, depth=1, num_heads=2, mlp_dim=16, rngs=nnx.Rngs(0)
        )
    )
    assert enc.pos_embed.shape == (1, 1 + 2 * 3, 8)


def test_absent_encoder_gets_exactly_zero_grads(bank):
    """The FTP-1/DDP semantics: tokenizers of sensors absent from the batch receive zero gradients."""

    @nnx.jit
    def grads(m, groups):
        return nnx.grad(lambda m: jnp.sum(m(groups)[0] ** 2))(m)

    def small(**kw):  # no image group: keeps this compile cheap
        return {k: v for k, v in _groups(**kw).items() if k != "right_tactile_gripper"}

    def leaves(g, key):
        return jax.tree_util.tree_leaves(nnx.to_pure_dict(g["encoders"][key]))

    g = grads(bank, small(tax_present=(False, False)))
    assert all(bool(jnp.all(x == 0)) for x in leaves(g, TAX))
    assert any(float(jnp.abs(x).max()) > 0 for x in leaves(g, FT))
    g2 = grads(bank, small(tax_present=(True, False)))
    assert any(float(jnp.abs(x).max()) > 0 for x in leaves(g2, TAX))
