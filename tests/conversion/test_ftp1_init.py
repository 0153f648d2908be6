"""pi0.5 initialisation of FTP-1: what is loaded, what is widened, what starts fresh."""

from __future__ import annotations

import numpy as np
import pytest

from ftp1_jax.conversion import ftp1_init
from ftp1_jax.conversion import openpi as openpi_conv
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models.config import ModelConfig

DUMMY = dict(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16)


@pytest.fixture(scope="module")
def setup(shared_reference):
    fixture = shared_reference / "openpi_fixtures" / "pi05_tiny"
    cfg = ModelConfig(
        variant="ftp1",
        vlm_variant=DUMMY,
        action_expert_variant=DUMMY,
        tactile_expert_variant=dict(DUMMY, width=32, mlp_dim=64),
        siglip_variant=dict(width=32, depth=2, mlp_dim=128, num_heads=2, patch_size=14),
        image_size=56,
        action_dim=120,
        action_horizon=10,
        max_token_len=24,
        vocab_size=1024,
        dtype="float32",
        tactile_sensors=(TactileSensor("WristFT6", "state", (6,)),),
    )
    return fixture, cfg, openpi_conv.read_openpi_params(fixture / "checkpoint" / "params")


def test_loaded_widened_and_fresh_parts(setup):
    _, cfg, source = setup
    flat, report = ftp1_init.convert_openpi_to_ftp1_params(source, cfg, seed=0)
    np.testing.assert_array_equal(
        flat[("llm", "layers", "experts", "vlm", "q_einsum", "w")],
        source["PaliGemma/llm/layers/attn/q_einsum/w"],
    )
    np.testing.assert_array_equal(flat[("time_mlp_in", "kernel")], source["time_mlp_in/kernel"])
    kernel = flat[("llm", "layers", "experts", "action", "pre_attention_norm", "modulation", "kernel")]
    ref = source["PaliGemma/llm/layers/pre_attention_norm_1/Dense_0/kernel"]  # (depth, 64, 192)
    assert kernel.shape == (4, 128, 192)
    assert np.all(kernel[:, :64] == 0)  # the proprioception half starts at zero
    np.testing.assert_array_equal(kernel[:, 64:], ref)  # the time half is pi0.5's
    fresh = set(report.initialised)
    assert "action_in_proj/kernel" in fresh and "action_out_proj/bias" in fresh
    assert any(p.startswith("llm/layers/experts/tactile/") for p in fresh)
    assert any(p.startswith("tactile/encoders/WristFT6_state_6/") for p in fresh)
    assert any(p.startswith("state_encoder/") for p in fresh)
    assert "action_in_proj/kernel" in report.skipped
    assert not any(p.startswith("llm/layers/experts/vlm") for p in fresh)


def test_trainer_loader_matches_and_merges(setup):
    from ftp1_jax.models.loading import param_shapes
    from ftp1_jax.shared import params_io
    from ftp1_jax.training import weights
    from ftp1_jax.training.config import InitConfig

    fixture, cfg, _source = setup
    loaded = ftp1_init.load_pi05_params(fixture / "checkpoint" / "params", cfg)
    init = InitConfig(
        allow_missing=(
            "^tactile/",
            "^llm/layers/experts/tactile/",
            "^llm/final_norms/tactile/",
            "^state_encoder/",
        ),
        reinit=("^action_in_proj/", "^action_out_proj/"),
    )
    fresh_tree = params_io.unflatten(param_shapes(cfg))
    taken, kept_fresh = weights.merge_pretrained(fresh_tree, {"pi05_checkpoint": loaded}, init)
    assert "llm/layers/experts/action/pre_ffw_norm/modulation/kernel" in taken
    assert taken["llm/layers/experts/action/pre_ffw_norm/modulation/kernel"].shape == (4, 128, 192)
    assert "action_in_proj/kernel" in kept_fresh


def test_every_config_from_pi05_alone_lets_the_new_parts_start_fresh(setup):
    """A training config that starts from the pi0.5 checkpoint alone names (init.allow_missing / init.reinit) every
    parameter pi0.5 lacks, or the trainer refuses to start: checked on the tiny fixture at each config's variant."""
    from ftp1_jax.models.loading import param_shapes
    from ftp1_jax.shared import params_io
    from ftp1_jax.training import config as train_config
    from ftp1_jax.training import weights

    fixture, tiny, _source = setup
    names = []
    for name in train_config.available_configs():
        run = train_config.get_config(name)
        if not run.init.pi05_checkpoint or run.init.ftp1_checkpoint or run.init.t3_checkpoint:
            continue
        names.append(name)
        m = run.model
        cfg = tiny.replace(
            variant=m.variant,
            adarms_state_input=m.adarms_state_input,
            tactile_sensors=tiny.tactile_sensors if m.has_tactile else (),
            lora=m.lora,
        )
        loaded = ftp1_init.load_pi05_params(fixture / "checkpoint" / "params", cfg)
        fresh_tree = params_io.unflatten(param_shapes(cfg))
        taken, kept_fresh = weights.merge_pretrained(fresh_tree, {"pi05_checkpoint": loaded}, run.init)
        assert "llm/layers/experts/vlm/q_einsum/w" in taken, name
        assert ("state_encoder/fc1/kernel" in kept_fresh) == m.proprio_in_adarms, name
    assert {"pi05", "pi05_finetune_lora", "tactile_vla", "ftp_pi05", "ftp1_pretrain", "ntp1_pretrain"} <= set(
        names
    )
