"""docs/finetune.md end to end at toy size, with the commands a user runs (each script's entry point, in process):

1. convert a released-format FTP-1 checkpoint (the tiny_a fixture) with scripts/convert_weights.py;
2. a user config (a TOML file based on ftp1_finetune_unseen) pointing at zarr episodes of a sensor the checkpoint
   has never seen (SimTaxel12x32, written in the simulator's zarr format);
3. scripts/compute_norm_stats.py --config=FILE;
4. scripts/train.py --config=FILE: LoRA fine-tuning with progress, metrics.jsonl and TensorBoard;
5. the simulator's checkpoint hook (sim.api.load_checkpoint_policy) on the export;
6. the export: adapters merged, so the step checkpoint (unmerged) and the export act alike;
7. scripts/serve_policy.py's policy behind the websocket server;
8. the client (openpi-client's protocol) gets the same actions.
Then the three common mistakes and their errors: wrong action layout, missing norm stats, sensor shape mismatch.
"""

from __future__ import annotations

import importlib.util
import json
import pathlib

import numpy as np
import pytest

from ftp1_jax.data.errors import DataError
from ftp1_jax.data.zarr_io import ZarrEpisodeWriter
from ftp1_jax.models import lora
from ftp1_jax.models.config import ModelConfig
from ftp1_jax.serving.client import WebsocketClientPolicy
from ftp1_jax.serving.server import ServerThread
from ftp1_jax.serving.server import WebsocketPolicyServer
from ftp1_jax.shared import params_io
from ftp1_jax.sim import api as sim_api
from ftp1_jax.sim import rollout

# About 70 s with a warm compilation cache on 2 shared cores, about 3 min cold (most of it compiling the trainer's
# init and step for 8 simulated devices), so it is marked slow.
pytestmark = pytest.mark.slow

REPO = pathlib.Path(__file__).resolve().parents[2]
SENSOR = "SimTaxel12x32"
TASK = "lift_can"
DOMAIN = f"Sim_{TASK}"

# The user's config (docs/finetune.md step 2), with the tiny_a geometry in [model] (a real run keeps the
# release's geometry that ftp1_finetune_lora already has). {..} fields are filled in by the test.
USER_CONFIG = """\
base = "ftp1_finetune_unseen"
batch_size = 8  # the tests' 8 simulated CPU devices, one row each
num_train_steps = 4

[model]
vlm_variant = {{ width = 64, depth = 2, mlp_dim = 128, num_heads = 4, num_kv_heads = 1, head_dim = 16 }}
action_expert_variant = {{ width = 48, depth = 2, mlp_dim = 96, num_heads = 4, num_kv_heads = 1, head_dim = 16 }}
tactile_expert_variant = {{ width = 32, depth = 2, mlp_dim = 64, num_heads = 4, num_kv_heads = 1, head_dim = 16 }}
siglip_variant = {{ width = 32, depth = 2, mlp_dim = 64, num_heads = 2, patch_size = 14 }}
t3 = {{ width = 32, num_heads = 2, encoder_depth = 1, trunk_depth = 2, mlp_dim = 64, patch = 16 }}
vocab_size = 300
max_token_len = 12
action_horizon = 8
tokenizer_path = ""  # a toy vocabulary: the byte tokenizer
dtype = "float32"
attention_impl = "einsum"  # cudnn is GPU-only
image_keys = ["camera_main_rgb_0", "right_wrist_camera_rgb_0"]
tactile_sensors = [{{ sensor = "{sensor}", type = "matrix", shape = [12, 32] }}]

[model.lora]
rank = 4

[data]
mixture = ""
root = ""
domains = [{{ name = "{domain}", path = "{data}" }}]
norm_stats_dir = "{stats}"
action_horizon = 8

[schedule]
warmup_steps = 1  # ftp1_finetune_lora warms up over 500 steps; this run has 4

[sharding]
compute_dtype = "float32"

[checkpoint]
save_interval = 4

[logging]
log_interval = 2

[init]
ftp1_checkpoint = "{converted}"
"""


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_walkthrough_{name}", REPO / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _write_sim_episodes(path: pathlib.Path, episodes: int = 3, length: int = 14) -> None:
    """Episodes in the simulator's zarr format (sim.api.episode_to_zarr), with smooth made-up motion."""
    rng = np.random.default_rng(0)
    writer = ZarrEpisodeWriter(path, image_codec="none")
    for _ in range(episodes):
        state = np.zeros((length, 120), np.float32)
        state[:, rollout.ARM_JOINT_DIMS] = np.cumsum(rng.normal(0, 0.01, (length, 3)), axis=0)
        state[:, rollout.GRIPPER_DIM] = np.linspace(0.08, 0.02, length)
        frames = {
            "state": state,
            "camera_main_rgb": rng.integers(0, 256, (length, 32, 32, 3), dtype=np.uint8),
            "right_wrist_camera_rgb": rng.integers(0, 256, (length, 32, 32, 3), dtype=np.uint8),
            SENSOR: rng.uniform(0, 2, (length, 2, 12, 32)).astype(np.float32),
        }
        writer.add_episode(sim_api.episode_to_zarr(frames, "lift the can", (SENSOR,)))
    writer.close()


def _sim_obs(seed: int = 0) -> dict:
    """What the simulator's rollout hands a policy for one environment."""
    rng = np.random.default_rng(seed)
    g = f"right_tactile_{rollout.GROUP_NAMES[SENSOR]}"
    return {
        "state": rollout.unified_state(rng.uniform(-0.02, 0.02, 3), 0.05),
        "prompt": "lift the can",
        "env_index": 0,
        "privileged": {"opening": np.float32(0.05)},
        "episode_info": {"task": TASK},
        "images/camera_main_rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "images/right_wrist_camera_rgb": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        f"tactile/{g}": rng.uniform(0, 2, (2, 12, 32)).astype(np.float32),
        f"tactile_area/{g}": np.array([0, 1], np.int32),
        f"tactile_sensor/{g}": SENSOR,
        f"tactile_type/{g}": "matrix",
    }


@pytest.fixture(scope="module")
def walkthrough(shared_reference, tmp_path_factory):
    fixture = shared_reference / "ftp1_fixtures" / "tiny_a"
    tmp = tmp_path_factory.mktemp("walkthrough")
    # 1. convert the release
    converted = tmp / "ftp1_tiny_a"
    rc = _script("convert_weights").main(
        ["ftp1", str(fixture / "checkpoint"), str(converted), "--sizes", str(fixture / "tiny_overrides.json")]
    )
    assert rc == 0 and (converted / "params").is_dir()
    # 2. the data and the user's config
    data = tmp / "data" / DOMAIN
    _write_sim_episodes(data / f"{TASK}.zarr")
    config = tmp / "my_robot.toml"
    config.write_text(
        USER_CONFIG.format(
            sensor=SENSOR, domain=DOMAIN, data=data, stats=tmp / "norm_stats", converted=converted
        )
    )
    # 3. norm stats
    assert _script("compute_norm_stats").main([f"--config={config}"]) == 0
    # 4. fine-tune
    run = tmp / "run"
    train = _script("train")
    assert train.run([f"--config={config}", f"--checkpoint_dir={run}"]) == 0
    # 5. the simulator's hook (what scripts/eval_sim.py --checkpoint uses) builds the policy from the export
    policy = sim_api.load_checkpoint_policy(run / "export", TASK, SENSOR)
    return {"config": config, "converted": converted, "run": run, "train": train, "policy": policy}


def test_the_config_is_the_release_geometry_with_lora(walkthrough):
    from ftp1_jax.training.config import get_config

    cfg = get_config(str(walkthrough["config"]))
    saved = ModelConfig.from_dict(
        json.loads((walkthrough["converted"] / "assets" / "model_config.json").read_text())
    )
    assert (cfg.model.vlm, cfg.model.action_expert, cfg.model.tactile_expert) == (
        saved.vlm,
        saved.action_expert,
        saved.tactile_expert,
    )

    def t3(t: dict) -> dict:  # the trunk keys default to the encoder's values
        return {"trunk_num_heads": t["num_heads"], "trunk_mlp_dim": t["mlp_dim"], **t}

    assert cfg.model.siglip == saved.siglip and t3(cfg.model.t3) == t3(saved.t3)
    assert (cfg.model.vocab_size, cfg.model.image_size, cfg.model.action_horizon) == (
        saved.vocab_size,
        saved.image_size,
        saved.action_horizon,
    )
    assert cfg.model.lora.experts == ("vlm", "tactile", "action") and cfg.model.lora.rank == 4
    assert cfg.init.allow_missing == ("^tactile/encoders/",)


def test_training_logged_progress_and_tensorboard(walkthrough):
    run = walkthrough["run"]
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [2, 4]
    assert all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in records)
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    assert (run / "checkpoints" / "4").is_dir()


def test_export_is_merged_and_acts_like_the_lora_step(walkthrough):
    from ftp1_jax.policies.policy import create_trained_policy

    export = walkthrough["run"] / "export"
    flat = params_io.flatten(params_io.read_orbax_tree(export / "params"))
    assert flat and not any(lora.is_adapter_path(p) for p in flat)
    assert all(v.dtype == np.float32 for v in flat.values())
    assets = export / "assets"
    assert json.loads((assets / "config.json").read_text())["model"]["lora"]["experts"] == []
    assert json.loads((assets / "lora_merged.json").read_text())["experts"] == ["vlm", "tactile", "action"]
    # the step checkpoint keeps the adapters (and bfloat16 frozen weights); the policy merges them on load
    step = walkthrough["run"] / "checkpoints" / "4"
    step_flat = params_io.flatten(params_io.read_orbax_tree(step / "params"))
    adapters = [p for p in step_flat if lora.is_adapter_path(p)]
    assert len(adapters) == 3 * 5 * 2
    b = step_flat[("llm", "layers", "experts", "vlm", "q_einsum", "lora_b")]
    assert float(np.abs(b).max()) > 0  # the adapters trained
    noise = np.random.default_rng(1).normal(size=(8, 120)).astype(np.float32)
    obs = _sim_obs()
    from_export = walkthrough["policy"].infer(obs, noise=noise)["actions"]
    from_step = create_trained_policy(step, domain=DOMAIN, robot="sim").infer(obs, noise=noise)["actions"]
    np.testing.assert_allclose(from_step, from_export, rtol=1e-5, atol=1e-5)


def test_sim_hook_serve_and_client(walkthrough):
    export = walkthrough["run"] / "export"
    policy = walkthrough["policy"]  # 5. from sim.api.load_checkpoint_policy
    assert policy.metadata["robot"] == "sim" and policy.metadata["domain"] == DOMAIN
    assert policy.tactile_sensors == [SENSOR] and policy.action_dim == 120
    obs = _sim_obs(seed=2)
    noise = np.random.default_rng(3).normal(size=(8, 120)).astype(np.float32)
    local = policy.infer(obs, noise=noise)["actions"]
    assert local.shape == (8, 120) and np.all(np.isfinite(local))
    # 7. scripts/serve_policy.py's checkpoint policy behind the server; 8. the client
    serve = _script("serve_policy")
    served = serve.build_policy(serve.parse_args(["--checkpoint", str(export), "--domain", DOMAIN]))
    wire = {k: v for k, v in obs.items() if k not in ("env_index", "privileged", "episode_info")}
    with (
        ServerThread(WebsocketPolicyServer(served, "127.0.0.1", 0)) as running,
        WebsocketClientPolicy("127.0.0.1", running.port, connect_timeout=10.0) as client,
    ):
        assert client.metadata["action_dim"] == 120 and client.metadata["tactile_sensors"] == [SENSOR]
        remote = client.infer(wire | {"noise": noise})["actions"]
    np.testing.assert_allclose(remote, local, rtol=0, atol=1e-6)


def test_common_mistakes_give_clear_errors(walkthrough, tmp_path):
    train, config = walkthrough["train"], walkthrough["config"]
    args = [f"--config={config}", "--overwrite=true"]
    with pytest.raises(
        ValueError, match=r"wrong action layout: the data's actions are 120-D .* model.action_dim is 32"
    ):
        train.run([*args, f"--checkpoint_dir={tmp_path / 'a'}", "--model.action_dim=32"])
    empty = tmp_path / "no_stats"
    empty.mkdir()
    with pytest.raises(
        DataError, match=rf"missing norm stats for domain '{DOMAIN}'.*compute_norm_stats.py --config="
    ):
        train.run([*args, f"--checkpoint_dir={tmp_path / 'b'}", f"--data.norm_stats_dir={empty}"])
    wrong = json.dumps([{"sensor": SENSOR, "type": "matrix", "shape": [12, 16]}])
    with pytest.raises(ValueError, match=rf"sensor shape mismatch for {SENSOR}: the data has type 'matrix' with "
                       r"per-area shape \[12, 32\].*use \{ sensor = \"SimTaxel12x32\", type = \"matrix\", "
                       r"shape = \[12, 32\] \}"):  # fmt: skip
        train.run([*args, f"--checkpoint_dir={tmp_path / 'c'}", f"--model.tactile_sensors={wrong}"])
