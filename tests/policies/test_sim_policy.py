"""The simulator's robot: a sim-sensor checkpoint loaded through ``sim.api.load_checkpoint_policy`` (the path
``eval_sim.py --checkpoint`` takes) gives the same actions as the server path and as the transforms done by hand."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
import sentencepiece as spm
from flax import nnx

from ftp1_jax.data import normalize as norm_lib
from ftp1_jax.data.resize import resize_linear
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import create_model
from ftp1_jax.models.loading import model_from_params
from ftp1_jax.models.observation import Observation
from ftp1_jax.models.observation import TactileGroup
from ftp1_jax.models.tokenizer import PaligemmaTokenizer
from ftp1_jax.serving.client import WebsocketClientPolicy
from ftp1_jax.serving.server import ServerThread
from ftp1_jax.serving.server import WebsocketPolicyServer
from ftp1_jax.shared import params_io

GEL, FT = "SimGelSight_image_16_16_3", "SimWristFT_state_6"
SIM_ONLY = ("env_index", "privileged", "episode_info")


def _stats(rng) -> dict:
    def ms(n, scale):
        return {"mean": rng.normal(0, scale, n).tolist(), "std": rng.uniform(0.5, 2.0, n).tolist()}

    return {
        "norm_time_dim": False,
        "norm_type": "zscore",
        "params": {
            "state": ms(120, 0.1),
            "actions": ms(120, 0.1),
            "tactile": {
                GEL: {**ms(3, 0.1), "input_preprocess": "div255_mul2_minus1"},
                FT: ms(6, 1.0),
            },
        },
        "norm_dim": {
            "state": list(range(120)),
            "actions": list(range(120)),
            "tactile": {GEL: [0, 1, 2], FT: list(range(6))},
        },
        "data_dim": {"state": 120, "actions": 120, "tactile": {GEL: 3, FT: 6}},
    }


@pytest.fixture(scope="module")
def sim_ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim_ckpt")
    corpus = d / "corpus.txt"
    words = ["lift", "the", "can", "insert", "peg", "into", "hole", "wipe", "board", "with", "n."]
    rng = np.random.default_rng(0)
    corpus.write_text("\n".join(" ".join(rng.choice(words, 6)) for _ in range(200)))
    spm.SentencePieceTrainer.train(
        input=str(corpus), model_prefix=str(d / "tok"), vocab_size=60, bos_id=2, eos_id=1, pad_id=0, unk_id=3,
        character_coverage=1.0, hard_vocab_limit=False, user_defined_symbols=["\n"],
    )  # fmt: skip
    cfg = get_model_config("ftp1_debug").replace(
        tactile_sensors=(
            TactileSensor("SimGelSight", "image", (16, 16, 3)),
            TactileSensor("SimWristFT", "state", (6,)),
        ),
        image_keys=("camera_main_rgb_0", "right_wrist_camera_rgb_0"),
        max_token_len=16,
    )
    # fresh constant leaves (norms, biases, adaRMS gates) get an offset so every path is alive (numpy: fast)
    flat = params_io.flatten(nnx.to_pure_dict(nnx.state(create_model(cfg, seed=1), nnx.Param)))
    flat = {k: np.asarray(v) for k, v in flat.items()}
    for k, v in flat.items():
        if float(np.std(v)) < 1e-6:
            flat[k] = (v + 0.1 * rng.normal(size=v.shape)).astype(v.dtype)
    params_io.save_params(d / "ckpt" / "params", params_io.unflatten(flat))
    model = model_from_params(cfg, flat)
    assets = d / "ckpt" / "assets"
    (assets / "normalization" / "Sim_lift_can").mkdir(parents=True)
    (assets / "model_config.json").write_text(json.dumps(cfg.to_dict()))
    stats = norm_lib.NormStats.from_json(_stats(rng))
    stats.save(assets / "normalization" / "Sim_lift_can" / "independent_norm_stats_all_t0_zscore.json")
    (assets / "tokenizer.model").write_bytes((d / "tok.model").read_bytes())
    return d / "ckpt", model, stats


def sim_obs(seed: int = 0) -> dict:
    """What sim.rollout.run_batch hands a policy for one environment (32 px cameras, 64 px gel images)."""
    from ftp1_jax.sim import rollout

    rng = np.random.default_rng(seed)
    wrist = rng.uniform(-0.2, 0.2, 3)
    return {
        "state": rollout.unified_state(wrist, 0.05),
        "prompt": "lift the can",
        "env_index": 0,
        "privileged": {"wrist_pos": wrist, "opening": np.float32(0.05)},
        "episode_info": {"task": "lift_can"},
        "images/camera_main_rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "images/right_wrist_camera_rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "tactile/right_tactile_gelsight": rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8),
        "tactile_area/right_tactile_gelsight": np.array([0, 1], np.int32),
        "tactile_sensor/right_tactile_gelsight": "SimGelSight",
        "tactile_type/right_tactile_gelsight": "image",
        "tactile/right_tactile_wristft": rng.normal(0, 2, (1, 6)).astype(np.float32),
        "tactile_area/right_tactile_wristft": np.array([15], np.int32),
        "tactile_sensor/right_tactile_wristft": "SimWristFT",
        "tactile_type/right_tactile_wristft": "state",
    }


def by_hand(model, stats, obs: dict, noise: np.ndarray, tok: PaligemmaTokenizer) -> np.ndarray:
    """The transforms written out with the formulas of docs/policy.md, then the model's sampler."""
    p = stats.params
    z = lambda x, q: np.clip((x - q["mean"]) / q["std"], -10, 10).astype(np.float32)  # noqa: E731
    gel = np.stack([resize_linear(a, 16, 16) for a in obs["tactile/right_tactile_gelsight"]])
    ids, mask = tok.tokenize("lift the can.")
    o = Observation(
        images={k: resize_linear(obs[f"images/{k[:-2]}"], 28, 28)[None] for k in model.cfg.image_keys},
        image_masks={k: np.ones(1, bool) for k in model.cfg.image_keys},
        state=z(obs["state"], p["state"])[None, None],
        tokenized_prompt=ids[None],
        tokenized_prompt_mask=mask[None],
        tactile={
            "right_tactile_gelsight": TactileGroup(GEL, z(gel / 255.0 * 2 - 1, p["tactile"][GEL])[None], np.array([[0, 1]], np.int32), np.ones(1, bool)),
            "right_tactile_wristft": TactileGroup(FT, z(obs["tactile/right_tactile_wristft"], p["tactile"][FT])[None], np.array([[15]], np.int32), np.ones(1, bool)),
        },
    )  # fmt: skip
    normed = np.asarray(
        jax.jit(lambda o, n: model.sample_actions(jax.random.key(0), o, noise=n))(o, noise[None])
    )[0]
    return normed * p["actions"]["std"] + p["actions"]["mean"]


def test_sim_checkpoint_path_equals_server_and_hand_transforms(sim_ckpt):
    from ftp1_jax.sim import api

    path, model, stats = sim_ckpt
    policy = api.load_checkpoint_policy(path, "lift_can", "SimGelSight,SimWristFT")
    assert policy.metadata["robot"] == "sim" and policy.metadata["domain"] == "Sim_lift_can"
    assert (
        policy.action_dim == 120
        and policy.needs_images
        and policy.tactile_sensors == ["SimGelSight", "SimWristFT"]
    )
    assert set(policy.metadata["tactile_groups"]) == {"right_tactile_gelsight", "right_tactile_wristft"}
    obs = sim_obs()
    noise = np.random.default_rng(5).normal(size=(4, 120)).astype(np.float32)
    got = policy.infer(obs, noise=noise)["actions"]
    assert got.shape == (4, 120) and np.all(np.isfinite(got))
    want = by_hand(model, stats, obs, noise, PaligemmaTokenizer(path / "assets" / "tokenizer.model", 16))
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-4 * max(1.0, float(np.abs(want).max())))

    # the server path: the sim client drops the sim-only keys and sends the rest unchanged
    wire = {k: v for k, v in obs.items() if k not in SIM_ONLY} | {"noise": noise}
    with (
        ServerThread(WebsocketPolicyServer(policy, "127.0.0.1", 0)) as running,
        WebsocketClientPolicy("127.0.0.1", running.port, connect_timeout=10.0) as client,
    ):
        assert client.metadata["needs_images"] is True and client.metadata["action_dim"] == 120
        np.testing.assert_array_equal(client.infer(wire)["actions"], got)
    assert policy.num_compiled == 1

    # a task whose domain the checkpoint lacks is refused with the known domains
    with pytest.raises(ValueError, match=r"unknown domain 'Sim_insert_hole'.*\['Sim_lift_can'\]"):
        api.load_checkpoint_policy(path, "insert_hole", "SimGelSight,SimWristFT")
    # a sim sensor the checkpoint has no encoder for is refused by the sim's compatibility check
    with pytest.raises(ValueError, match=r"not trained with sim sensor\(s\) \['SimOptical2'\]"):
        api.load_checkpoint_policy(path, "lift_can", "SimOptical2,SimWristFT")
