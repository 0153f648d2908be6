"""LoRA adapters: which weights get them, the initial model equals the base model, merging equals the adapted model,
and bad configurations are clear errors."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx

from ftp1_jax.models import lora
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import model_from_params
from ftp1_jax.models.loading import random_params
from ftp1_jax.models.observation import observation_from_batch
from ftp1_jax.shared import params_io
from ftp1_jax.testing.fakes import fake_batch

BASE = get_model_config("ftp1_debug")
LORA = BASE.replace(lora=lora.LoRAConfig(rank=4, alpha=8.0, experts=("vlm", "tactile", "action")))


@nnx.jit
def _velocity(model, batch):
    """The joint forward pass at t = 0.5 with the batch's actions as x_t: [B, AH, AD]."""
    obs, actions, _ = observation_from_batch(batch, model.cfg)
    return model.velocity_full(obs, actions, 0.5 * np.ones(actions.shape[0], np.float32))


@pytest.fixture(scope="module")
def batch():
    return fake_batch(BASE, image_size=40)


@pytest.fixture(scope="module")
def fresh_factors():
    """The adapters of a freshly initialised LoRA model (the modules' own initialisers, in one jitted init rather
    than op by op: eager NNX init compiles every small op on its own), flat. The jitted init returns the adapters
    only, so XLA drops the base weights' initialisers (most of the compile time); the adapters' initialisers and
    keys are those of the whole model's init (``create_model(LORA, seed=3)``)."""
    state = jax.jit(lambda: nnx.state(LORA.create(nnx.Rngs(3)), lora.LoRAParam))()
    return {p: np.asarray(v) for p, v in params_io.flatten(nnx.to_pure_dict(state)).items()}


def test_adapters_sit_beside_the_selected_weights_only():
    shapes = {"/".join(p): tuple(s.shape) for p, s in params_io.flatten(_abstract(LORA)).items()}
    adapters = sorted(p for p in shapes if lora.is_adapter_path(p))
    assert len(adapters) == 3 * 5 * 2  # 3 experts x 5 targets x (A, B)
    e = "llm/layers/experts/vlm"
    # vlm: width 64, 4 heads of 16, 1 kv head, mlp 128; 2 layers; rank 4
    assert shapes[f"{e}/q_einsum/lora_a"] == (2, 64, 4) and shapes[f"{e}/q_einsum/lora_b"] == (2, 4, 4, 16)
    assert shapes[f"{e}/kv_einsum/lora_a"] == (2, 2, 64, 4) and shapes[f"{e}/kv_einsum/lora_b"] == (
        2,
        2,
        4,
        1,
        16,
    )
    assert shapes[f"{e}/attn_vec_einsum/lora_a"] == (2, 4, 16, 4) and shapes[
        f"{e}/attn_vec_einsum/lora_b"
    ] == (
        2,
        4,
        64,
    )
    assert shapes[f"{e}/mlp/gating_einsum_lora_a"] == (2, 2, 64, 4)
    assert shapes[f"{e}/mlp/gating_einsum_lora_b"] == (2, 2, 4, 128)
    assert shapes[f"{e}/mlp/linear_lora_a"] == (2, 128, 4) and shapes[f"{e}/mlp/linear_lora_b"] == (2, 4, 64)
    # base weights unchanged; only adapters were added
    base = {"/".join(p): tuple(s.shape) for p, s in params_io.flatten(_abstract(BASE)).items()}
    assert {p: s for p, s in shapes.items() if p not in adapters} == base
    # fewer experts and targets
    few = BASE.replace(lora=lora.LoRAConfig(rank=2, experts=("action",), targets=("q_einsum", "linear")))
    names = sorted(p for p in params_io.flatten(_abstract(few)) if lora.is_adapter_path(p))
    assert [("/".join(p)) for p in names] == [
        "llm/layers/experts/action/mlp/linear_lora_a",
        "llm/layers/experts/action/mlp/linear_lora_b",
        "llm/layers/experts/action/q_einsum/lora_a",
        "llm/layers/experts/action/q_einsum/lora_b",
    ]


def _abstract(cfg):
    return nnx.to_pure_dict(nnx.state(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))), nnx.Param))


def test_fresh_adapters_are_a_random_and_b_zero(fresh_factors):
    a = {p: v for p, v in fresh_factors.items() if p[-1].endswith("lora_a")}
    b = {p: v for p, v in fresh_factors.items() if p[-1].endswith("lora_b")}
    assert len(a) == len(b) == 15
    assert all(np.all(v == 0) for v in b.values())
    q = fresh_factors[("llm", "layers", "experts", "vlm", "q_einsum", "lora_a")]
    assert abs(float(np.std(q)) - 64**-0.5) < 0.3 * 64**-0.5  # N(0, 1/fan_in), fan_in = width 64
    lin = fresh_factors[("llm", "layers", "experts", "vlm", "mlp", "linear_lora_a")]
    assert abs(float(np.std(lin)) - 128**-0.5) < 0.3 * 128**-0.5  # fan_in = mlp width 128


def test_lora_model_at_init_equals_the_base_model(batch, fresh_factors):
    base = random_params(BASE, seed=1)  # every path alive (adaRMS gates included)
    with_lora = model_from_params(LORA, {**base, **fresh_factors})
    plain = model_from_params(BASE, base)
    v_lora, v_base = np.asarray(_velocity(with_lora, batch)), np.asarray(_velocity(plain, batch))
    assert float(np.std(v_base)) > 0.1
    np.testing.assert_allclose(v_lora, v_base, rtol=0, atol=1e-6)


def test_merged_model_equals_the_lora_model(batch):
    params = random_params(LORA, seed=2)  # random A and B: the adapters change the output
    adapted = model_from_params(LORA, params)
    merged_params = lora.merge_lora_params(params_io.unflatten(params), LORA.lora)
    assert not any(lora.is_adapter_path(p) for p in params_io.flatten(merged_params))
    merged = model_from_params(LORA.without_lora(), merged_params)
    base = model_from_params(BASE, {p: v for p, v in params.items() if not lora.is_adapter_path(p)})
    v_lora, v_merged, v_base = (np.asarray(_velocity(m, batch)) for m in (adapted, merged, base))
    assert float(np.max(np.abs(v_lora - v_base))) > 0.05  # the adapters matter
    np.testing.assert_allclose(v_merged, v_lora, rtol=1e-5, atol=2e-5)


def test_merge_formula_for_each_target():
    rng = np.random.default_rng(0)
    cfg = lora.LoRAConfig(rank=3, alpha=6.0, experts=("vlm",))
    w_shapes = {
        "q_einsum": (4, 8, 5),
        "kv_einsum": (2, 1, 8, 5),
        "attn_vec_einsum": (4, 5, 8),
        "gating_einsum": (2, 8, 6),
        "linear": (6, 8),
    }
    x_shapes = {
        "q_einsum": (2, 3, 8),
        "kv_einsum": (2, 3, 8),
        "attn_vec_einsum": (2, 3, 4, 5),
        "gating_einsum": (2, 3, 8),
        "linear": (2, 3, 6),
    }
    for target, w_shape in w_shapes.items():
        sa, sb = lora.factor_shapes(target, w_shape, cfg.rank)
        a, b = rng.standard_normal(sa).astype(np.float32), rng.standard_normal(sb).astype(np.float32)
        x = rng.standard_normal(x_shapes[target]).astype(np.float32)
        delta = np.asarray(lora.delta_weight(target, a, b, cfg.scaling))
        assert delta.shape == w_shape
        via_weight = np.einsum(lora.FACTORISATIONS[target].eqn, x, delta)
        via_factors = np.asarray(lora.adapter_output(target, x, a, b, cfg.scaling))
        np.testing.assert_allclose(via_factors, via_weight, rtol=1e-5, atol=1e-5, err_msg=target)
    # the matrix picture for one target: q's delta is 2 * A @ B over D -> (N, H)
    sa, sb = lora.factor_shapes("q_einsum", (4, 8, 5), 3)
    a, b = rng.standard_normal(sa), rng.standard_normal(sb)
    delta = np.asarray(lora.delta_weight("q_einsum", a, b, 2.0))
    np.testing.assert_allclose(delta, 2.0 * np.einsum("dr,rnh->ndh", a, b), rtol=1e-5, atol=1e-6)


def test_bad_lora_configs_name_the_problem():
    with pytest.raises(
        ValueError, match=r"lora.experts \['tactile'\].*pi05 model has the experts \['vlm', 'action'\]"
    ):
        get_model_config("pi05_debug").replace(lora=lora.LoRAConfig(experts=("tactile",)))
    with pytest.raises(
        ValueError, match=r"lora.targets: expected a non-empty subset of .*found \['q_proj'\]"
    ):
        lora.LoRAConfig(targets=("q_proj",), experts=("vlm",))
    with pytest.raises(ValueError, match=r"lora\.rank must be a positive integer, found 0"):
        lora.LoRAConfig(rank=0)
    with pytest.raises(ValueError, match=r"unknown lora field\(s\) \['ranks'\]"):
        ModelConfig.from_dict({"lora": {"ranks": 4}})
    # a partial table keeps the other values
    cfg = ModelConfig.from_dict({"lora": {"rank": 4, "experts": ["vlm"]}})
    assert cfg.lora == lora.LoRAConfig(rank=4, experts=("vlm",)) and cfg.lora.scaling == 4.0
    params = params_io.unflatten(
        {("x", "q_einsum", "w"): np.zeros((2, 3, 4)), ("x", "q_einsum", "lora_a"): np.zeros((3, 1))}
    )
    with pytest.raises(ValueError, match=r"LoRA adapter of x/q_einsum/w: \['lora_b'\] missing"):
        lora.merge_lora_params(params, lora.LoRAConfig(experts=("vlm",)))
