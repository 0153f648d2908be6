"""The trained Policy on FTP-1's tiny_a fixture: raw path parity, compile once, server round trip, layouts,
the training-export checkpoint layout and clear errors."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

from ftp1_jax.conversion.ftp1 import convert_ftp1_checkpoint
from ftp1_jax.policies import robots
from ftp1_jax.policies.base import InputValidationError
from ftp1_jax.policies.checkpoint import CheckpointError
from ftp1_jax.policies.checkpoint import load_checkpoint_config
from ftp1_jax.policies.policy import create_trained_policy
from ftp1_jax.serving.client import WebsocketClientPolicy
from ftp1_jax.serving.protocol import ServerError
from ftp1_jax.serving.server import ServerThread
from ftp1_jax.serving.server import WebsocketPolicyServer


@pytest.fixture(scope="module")
def fixture(shared_reference):
    root = shared_reference / "ftp1_fixtures" / "tiny_a"
    meta = json.loads((root / "fixture_meta.json").read_text())
    with np.load(root / "inputs.npz") as f:
        inputs = {k: f[k] for k in f}
    with np.load(root / "outputs.npz") as f:
        outputs = {k: f[k] for k in f}
    return root, meta["batches"][0], inputs, outputs


@pytest.fixture(scope="module")
def ckpt(fixture, tmp_path_factory) -> pathlib.Path:
    root, batch, _, _ = fixture
    out = tmp_path_factory.mktemp("policy_ckpt")
    convert_ftp1_checkpoint(
        root / "checkpoint",
        out,
        sizes=root / "tiny_overrides.json",
        image_keys=tuple(batch["cameras_in_token_order"]),
    )
    return out


@pytest.fixture(scope="module")
def policy(ckpt, fixture):
    _, batch, _, _ = fixture
    return create_trained_policy(load_checkpoint_config(ckpt), ckpt, domain=batch["domain"])


def raw_obs(fixture, i: int, *, with_noise: bool = False) -> dict:
    """Example i of the fixture batch as a raw observation (unified state, raw tactile, token ids)."""
    _, batch, inp, _ = fixture
    obs = {f"images/{c[:-2]}": inp[f"b0/images_uint8/{c}"][i] for c in batch["cameras_in_token_order"]}
    obs["state"] = inp["b0/state_raw"][i, 0]
    obs["tokenized_prompt"] = inp["b0/lang/tokens"][i]
    obs["tokenized_prompt_mask"] = inp["b0/lang/mask"][i]
    for key, t in batch["tactile"].items():
        obs[f"tactile/{key}"] = inp[f"b0/tactile_raw/{key}"][i, 0]
        obs[f"tactile_sensor/{key}"] = t["sensor"]
    if with_noise:
        obs["noise"] = inp["b0/sample_noise"][i]
    return obs


def tol(ref: np.ndarray) -> float:
    return 1e-4 * max(1.0, float(np.abs(ref).max()))


def test_raw_path_reproduces_ftp1_wrapper(policy, fixture):
    _, batch, inp, out = fixture
    ref = out["b0/wrapper/actions_denorm"]
    for i in range(batch["batch_size"]):
        got = policy.infer(raw_obs(fixture, i), noise=inp["b0/sample_noise"][i])
        assert got["actions"].shape == (8, 120) and got["actions"].dtype == np.float32
        err = float(np.abs(got["actions"] - ref[i]).max())
        assert err <= tol(ref[i]), (i, err)
        timing = got["policy_timing"]
        assert timing["infer_ms"] >= timing["model_ms"] > 0
    # one signature, traced and compiled once for both examples
    assert policy.trace_count == 1 and policy.num_compiled == 1
    meta = policy.metadata
    assert meta["action_dim"] == 120 and meta["action_horizon"] == 8 and meta["domain"] == "TinyGripper_Train"
    assert meta["tactile_sensors"] == ["GelSightMini", "TinyTaxel3D", "WristFT6"]
    assert meta["image_keys"] == ["camera_ego_rgb"] and meta["needs_images"] is True


def test_compiled_once_per_signature(policy, fixture):
    before_traces, before = policy.trace_count, policy.num_compiled
    obs = raw_obs(fixture, 0, with_noise=True)
    a = policy.infer(obs)["actions"]
    # another camera size is resized on the host to the training size: same signature
    big = dict(obs, **{"images/camera_ego_rgb": np.zeros((300, 200, 3), np.uint8)})
    policy.infer(big)
    assert policy.num_compiled == before and policy.trace_count == before_traces
    # a group fewer is a new signature: exactly one more trace and compile, then cached
    fewer = {k: v for k, v in obs.items() if not k.endswith("right_tactile_taxel")}
    b1 = policy.infer(fewer)["actions"]
    b2 = policy.infer(fewer)["actions"]
    assert policy.num_compiled == before + 1 and policy.trace_count == before_traces + 1
    np.testing.assert_array_equal(b1, b2)
    assert float(np.abs(a - b1).max()) > 1e-4  # the taxel group does change the chunk


def test_noise_from_seed_is_reproducible(ckpt, policy, fixture):
    import jax

    obs = raw_obs(fixture, 1)
    fresh = create_trained_policy(ckpt, seed=3)  # config from the assets; the only domain is picked
    first, second = fresh.infer(obs)["actions"], fresh.infer(obs)["actions"]
    assert float(np.abs(first - second).max()) > 1e-3  # a new key split per call
    key = jax.random.split(jax.random.key(3))[1]
    noise = np.asarray(jax.random.normal(key, (1, 8, 120)))
    np.testing.assert_allclose(first, policy.infer(obs, noise=noise[0])["actions"], rtol=0, atol=1e-6)


def test_loopback_server_equals_in_process(policy, fixture):
    obs = raw_obs(fixture, 1, with_noise=True)
    want = policy.infer(obs)["actions"]
    with (
        ServerThread(WebsocketPolicyServer(policy, "127.0.0.1", 0)) as running,
        WebsocketClientPolicy("127.0.0.1", running.port, connect_timeout=10.0, validate=True) as client,
    ):
        assert client.metadata["action_dim"] == 120
        assert client.metadata["tactile_sensors"] == policy.metadata["tactile_sensors"]
        reply = client.infer(obs)
        np.testing.assert_array_equal(reply["actions"], want)
        assert "infer_ms" in reply["policy_timing"] and "server_timing" in reply
        bad = dict(obs, **{"tactile_sensor/right_tactile_gripper": "DIGIT"})
        with pytest.raises(InputValidationError, match="unknown sensor 'DIGIT'"):  # spec sent in the metadata
            client.infer(bad)
        with WebsocketClientPolicy("127.0.0.1", running.port, connect_timeout=10.0) as raw:
            with pytest.raises(ServerError, match="unknown sensor 'DIGIT'") as err:
                raw.infer(bad)
            assert (
                err.value.type == "ValidationError"
                and err.value.key == "tactile_sensor/right_tactile_gripper"
            )
            bad_areas = dict(obs, **{"tactile_area/right_tactile_gripper": np.array([0, 99])})
            with pytest.raises(ServerError, match=r"slots must be in 0..47") as err:
                raw.infer(bad_areas)
            assert err.value.type == "InferenceError"
            np.testing.assert_array_equal(raw.infer(obs)["actions"], want)  # the connection stays usable


def test_robot_layout_round_trip(ckpt, policy, fixture):
    layout = robots.get_robot_layout("arm7_gripper")
    assert layout.state_dims == (9, 10, 11, 12, 13, 14, 15, 44) and layout.relative_dims == tuple(
        range(9, 16)
    )
    rng = np.random.default_rng(0)
    robot_state = rng.normal(size=8)
    uni = robots.state_to_unified(robot_state, layout)
    assert uni.shape == (120,) and np.count_nonzero(uni) == 8 and uni[44] == robot_state[7]
    # robot targets -> unified (joints relative to the state, gripper absolute) -> robot targets
    targets = rng.normal(size=(8, 8))
    u_act = robots.actions_to_unified(targets, uni, layout)
    np.testing.assert_allclose(u_act[:, 9:16], targets[:, :7] - robot_state[:7])
    np.testing.assert_allclose(u_act[:, 44], targets[:, 7])
    np.testing.assert_allclose(robots.unified_to_actions(u_act, uni, layout), targets, atol=1e-12)
    # "hold still" in unified terms (zero relative motion, gripper at its width) is the robot state
    hold = np.zeros((4, 120))
    hold[:, 44] = robot_state[7]
    np.testing.assert_allclose(robots.unified_to_actions(hold, uni, layout), np.tile(robot_state, (4, 1)))

    # the policy in this layout equals the identity policy on the hand-made unified state, mapped back
    arm = create_trained_policy(ckpt, domain="TinyGripper_Train", robot="arm7_gripper")
    obs = raw_obs(fixture, 0, with_noise=True)
    robot_state = obs["state"][list(layout.state_dims)]
    robot_obs = dict(obs, state=robot_state)
    got = arm.infer(robot_obs)["actions"]
    assert got.shape == (8, 8) and arm.metadata["action_dim"] == 8 and arm.metadata["state_dim"] == 8
    unified_obs = dict(obs, state=robots.state_to_unified(robot_state, layout).astype(np.float32))
    uni_actions = policy.infer(unified_obs)["actions"].astype(np.float64)
    want = uni_actions[:, list(layout.action_dims)]
    want[:, :7] += robot_state[:7]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


def test_training_export_layout(ckpt, policy, fixture, tmp_path):
    from ftp1_jax.data import normalize as norm_lib
    from ftp1_jax.shared import params_io
    from ftp1_jax.training.checkpoints import export_params

    cfg = load_checkpoint_config(ckpt)
    stats = norm_lib.load_domain_stats(ckpt / "assets" / "normalization", "TinyGripper_Train")
    assets = {
        "config": {"name": "x", "model": cfg.to_dict(), "data": {"image_size": [224, 224]}},
        "norm_stats": {"TinyGripper_Train": [s.to_json() for s in stats]},
    }
    run = tmp_path / "run"
    export_params(run / "export", params_io.load_params(ckpt / "params"), assets, step=7)
    exported = create_trained_policy(run, domain="TinyGripper_Train")  # the run dir finds its export
    assert exported.metadata["checkpoint_kind"] == "export"
    _, batch, inp, _ = fixture
    obs = raw_obs(fixture, 0, with_noise=True)
    # no tactile input config in an export: groups are resolved per call, so their slots must be sent
    with pytest.raises(ValueError, match=r"'tactile_area/right_tactile_ft' \(function-area slots"):
        exported.infer(obs)
    obs |= {f"tactile_area/{k}": inp[f"b0/tactile_areas/{k}"][0] for k in batch["tactile"]}
    np.testing.assert_allclose(exported.infer(obs)["actions"], policy.infer(obs)["actions"], atol=1e-6)


def test_bad_inputs_give_clear_errors(ckpt, policy, fixture):
    with pytest.raises(CheckpointError, match=r"unknown domain 'Nope'.*\['TinyGripper_Train'\]"):
        create_trained_policy(ckpt, domain="Nope")
    with pytest.raises(CheckpointError, match="is not a checkpoint"):
        create_trained_policy(ckpt / "assets", domain="TinyGripper_Train")
    with pytest.raises(ValueError, match=r"no robot layout named 'arm7_grip'.*Did you mean 'arm7_gripper'"):
        create_trained_policy(ckpt, robot="arm7_grip")
    obs = raw_obs(fixture, 0)
    with pytest.raises(InputValidationError, match=r"key 'state': expected shape \(120,\), found \(7,\)"):
        policy.infer(dict(obs, state=np.zeros(7, np.float32)))
    with pytest.raises(InputValidationError, match="key 'images/camera_ego_rgb': missing"):
        policy.infer({k: v for k, v in obs.items() if not k.startswith("images/")})
    with pytest.raises(InputValidationError, match="expected dtype uint8, found float32"):
        policy.infer(dict(obs, **{"images/camera_ego_rgb": np.zeros((224, 224, 3), np.float32)}))
    with pytest.raises(InputValidationError, match=r"unknown sensor 'DIGIT'; known: \['GelSightMini'\]"):
        policy.infer(dict(obs, **{"tactile_sensor/right_tactile_gripper": "DIGIT"}))
    with pytest.raises(InputValidationError, match="unexpected key"):
        policy.infer(dict(obs, velocity=np.zeros(3)))
    # A toy vocabulary (300 ids) gets the byte tokenizer training used, so a text prompt works too.
    no_ids = {k: v for k, v in obs.items() if not k.startswith("tokenized_prompt")}
    from_text = policy.infer(dict(no_ids, prompt="pick up the red cube"))["actions"]
    assert np.all(np.isfinite(from_text))
    with pytest.raises(ValueError, match="must be given together"):
        policy.infer({k: v for k, v in obs.items() if k != "tokenized_prompt_mask"})
    with pytest.raises(ValueError, match=r"slots must be in 0..47, found \[0, 60\]"):
        policy.infer(dict(obs, **{"tactile_area/right_tactile_gripper": np.array([0, 60])}))
    with pytest.raises(ValueError, match=r"'state': non-finite values at \[3\]"):
        s = obs["state"].copy()
        s[3] = np.nan
        policy.infer(dict(obs, state=s))
    with pytest.raises(ValueError, match=r"noise must have shape \(8, 120\)"):
        policy.infer(obs, noise=np.zeros((8, 32)))


def test_bfloat16_policy_stays_close_to_the_reference(ckpt, fixture):
    _, batch, inp, out = fixture
    bf16 = create_trained_policy(ckpt, domain=batch["domain"], dtype="bfloat16")
    assert bf16.cfg.dtype == "bfloat16"
    ref = out["b0/wrapper/actions_denorm"][0]
    got = bf16.infer(raw_obs(fixture, 0), noise=inp["b0/sample_noise"][0])["actions"]
    # measured 0.024 / 0.036 max |error| on the two examples (references up to 5.0): bf16 rounding, not a bug
    assert float(np.abs(got - ref).max()) <= 0.02 * max(1.0, float(np.abs(ref).max()))


def test_serve_policy_script_builds_this_policy(ckpt):
    import importlib.util

    path = pathlib.Path(__file__).resolve().parents[2] / "scripts" / "serve_policy.py"
    spec = importlib.util.spec_from_file_location("serve_policy_under_test", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    served = script.load_trained_policy(ckpt, "TinyGripper_Train")
    assert served.metadata["domain"] == "TinyGripper_Train" and served.metadata["checkpoint_kind"] == "policy"
    assert "images/camera_ego_rgb" in served.input_spec.fields


def test_training_step_layout_reads_params_ema_and_assets(ckpt, tmp_path):
    import orbax.checkpoint as ocp

    from ftp1_jax.data import normalize as norm_lib
    from ftp1_jax.policies.checkpoint import resolve_checkpoint
    from ftp1_jax.shared import params_io

    cfg = load_checkpoint_config(ckpt)
    params = params_io.load_params(ckpt / "params")
    stats = norm_lib.load_domain_stats(ckpt / "assets" / "normalization", "TinyGripper_Train")
    ema = {"action_out_proj": {"bias": np.full_like(params["action_out_proj"]["bias"], 0.5)}}
    assets = {"config": {"model": cfg.to_dict()}, "norm_stats": {"D": [s.to_json() for s in stats]}}
    # the items training.checkpoints.Checkpointer.save writes
    manager = ocp.CheckpointManager((tmp_path / "run" / "checkpoints").absolute())
    for step in (3, 12):
        items = {
            "params": ocp.args.StandardSave(params),
            "ema": ocp.args.StandardSave(ema),
            "assets": ocp.args.JsonSave(assets),
        }
        manager.save(step, args=ocp.args.Composite(**items))
    manager.wait_until_finished()
    found = resolve_checkpoint(tmp_path / "run")  # no export: the newest step
    assert found.kind == "train_step" and found.root.name == "12" and found.domains == ["D"]
    assert found.config == cfg
    loaded = params_io.flatten(found.load_params())
    want = params_io.flatten(params)
    assert set(loaded) == set(want)
    np.testing.assert_array_equal(loaded[("action_out_proj", "bias")], 0.5)  # EMA replaces trained values
    np.testing.assert_array_equal(loaded[("action_out_proj", "kernel")], want[("action_out_proj", "kernel")])


def test_rtc_previous_chunk_is_frozen_and_no_previous_chunk_is_the_plain_sampler(policy, fixture):
    """Real-time chunking through the Policy: without a previous chunk infer is the plain sampler (the parity
    tests above hold it to FTP-1's numbers); with one, the rows of the delay are the previous chunk's."""
    obs = raw_obs(fixture, 0)
    h, a = policy.action_horizon, policy.action_dim
    noise = np.random.default_rng(3).standard_normal((h, a)).astype(np.float32)
    plain = policy.infer(obs, noise=noise)["actions"]
    np.testing.assert_array_equal(policy.infer(obs, noise=noise, prev_actions=None)["actions"], plain)
    prev = policy.infer(obs, noise=noise[::-1].copy())["actions"]  # another chunk to continue
    d = 1 if h <= 4 else 2
    frozen = d + 1  # the present row and d control steps
    out = policy.infer(obs, noise=noise, prev_actions=prev, delay=d)["actions"]
    np.testing.assert_allclose(out[:frozen], prev[:frozen], rtol=1e-5, atol=1e-5)
    assert np.abs(out[:frozen] - plain[:frozen]).max() > 1e-3  # the frozen rows were not the plain ones
    # a batch row without a previous chunk is the plain sample (to rounding), one with it is frozen
    both = policy.infer_batch(
        [obs, obs], noise=np.stack([noise, noise]), prev_actions=[None, prev], delays=[0, d]
    )
    np.testing.assert_allclose(both[0]["actions"], plain, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(both[1]["actions"][:frozen], prev[:frozen], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"prev_actions must have shape \(n <= "):
        policy.infer(obs, prev_actions=prev[:, :3], delay=0)
    with pytest.raises(ValueError, match="freezes"):
        policy.infer(obs, prev_actions=prev[:1], delay=1)
    with pytest.raises(ValueError, match="delay must be an int >= 0"):
        policy.infer(obs, prev_actions=prev, delay=-1)
