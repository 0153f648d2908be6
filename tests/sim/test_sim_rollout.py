"""Closed-loop tests on the sim scene (the CPU's backend, C MuJoCo; MJX in test_backends.py): one env (all five sensors, 4 envs, toy image sizes) shared by
expert/random rollouts on every task, data generation into the FTP-1 zarr contract, blow-up handling and the
CLI's error paths."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MESA_SHADER_CACHE_DIR", "/tmp/ftp1_sim_mesa_cache")

import jax
import numpy as np
import pytest

from ftp1_jax.sim import api
from ftp1_jax.sim import env as env_mod
from ftp1_jax.sim import rollout
from ftp1_jax.sim import tactile
from ftp1_jax.sim import tasks

B = 4
SENSORS = tactile.SENSOR_NAMES


@pytest.fixture(scope="module")
def sim():
    return api.make_env(SENSORS, tactile_size=16, camera_size=32)


@pytest.fixture(scope="module")
def expert_results(sim):
    return {
        t: rollout.run_batch(sim, rollout.ExpertPolicy(t), tasks.get_task(t), list(range(B)))
        for t in tasks.TASK_NAMES
    }


@pytest.mark.parametrize("task", tasks.TASK_NAMES)
def test_expert_solves_task(expert_results, task):
    res = expert_results[task]
    ok = sum(r.success for r in res)
    assert ok >= B - 1, [(r.seed, r.reason, r.length) for r in res]
    for r in res:
        if r.success:
            assert 10 < r.length < tasks.get_task(task).horizon and r.reason == ""


def test_random_policy_fails(sim):
    out = api.evaluate(
        api.random_policy(seed=0),
        "lift_can",
        SENSORS,
        episodes=B,
        sim=sim,
        batch_size=B,
        horizon=60,
        policy_name="random",
    )
    assert out["success_rate"] <= 0.25 and out["episodes"] == B
    assert sum(out["failure_reasons"].values()) == B - out["successes"]


def test_evaluate_summary_keys(sim):
    out = api.evaluate("expert", "pull_out_key", SENSORS, episodes=3, sim=sim, batch_size=B)
    assert {"task", "sensor", "episodes", "success_rate", "ci95", "mean_length", "failure_reasons"} <= set(
        out
    )
    assert out["episodes"] == 3 and out["success_rate"] >= 2 / 3 and out["sensor"] == ",".join(SENSORS)
    json.dumps(out)


def test_sensors_respond_to_grasp(sim):
    """Pad sensors read nothing before contact and a signal while the expert holds the can."""
    frames = {}

    def hook(t, cams, sens):
        if t in (0, 45):
            frames[t] = (cams, sens)

    rollout.run_batch(
        sim,
        rollout.ExpertPolicy("lift_can"),
        tasks.get_task("lift_can"),
        [0, 1, 2, 3],
        horizon=46,
        frame_hook=hook,
    )
    (cam0, s0), (cam1, s1) = frames[0], frames[45]
    assert cam0["camera_main_rgb"].shape == (B, 32, 32, 3) and cam0["camera_main_rgb"].dtype == np.uint8
    assert (
        np.abs(cam0["right_wrist_camera_rgb"].astype(int) - cam1["right_wrist_camera_rgb"].astype(int)).mean()
        > 2
    )
    t0, t1 = s0["SimTaxel4x4x3"][..., 0].sum(axis=(2, 3)), s1["SimTaxel4x4x3"][..., 0].sum(axis=(2, 3))
    assert np.all(np.abs(t0) < 0.5) and np.all(t1 > 2.0)  # N of normal force per pad
    g0, g1 = s0["SimGelSight"].astype(float), s1["SimGelSight"].astype(float)
    assert np.abs(g1 - g0).mean() > 2.0
    assert s1["SimTaxel12x32"].shape == (B, 2, 12, 32) and s1["SimWristFT"].shape == (B, 1, 6)
    assert s1["SimOptical2"].shape == (B, 2, 16, 16, 3)


def test_nan_state_is_a_failure_not_a_crash(sim):
    ep = tasks.sample_episode(
        tasks.get_task("lift_can"), 0, env_mod.default_overrides(sim.mj_model), sim.ids, sim.mj_model.nq
    )
    qpos = np.stack([ep.qpos] * B)
    qpos[1, sim.ids.obj_qpos] = np.nan
    ov, data = sim.reset({k: np.stack([ep.overrides[k]] * B) for k in env_mod.OVERRIDE_FIELDS}, qpos)
    ctrl = np.tile(np.r_[ep.qpos[list(sim.ids.wrist_qpos)], 0.045, 0.045], (B, 1)).astype(np.float32)
    _, _, priv = sim.step(ov, data, ctrl, np.zeros((B, 6), np.float32), jax.random.PRNGKey(0))
    priv = jax.tree_util.tree_map(np.asarray, priv)
    assert priv["finite"].tolist() == [True, False, True, True]
    p1 = {k: v[1] for k, v in priv.items()}
    assert tasks.get_task("lift_can").check(ep.info, p1, {}) == ("fail", "physics_nan")


def test_generate_writes_ftp1_contract(sim, tmp_path):
    from ftp1_jax.data.zarr_io import ZarrEpisodeReader

    out = api.generate("lift_can", SENSORS, episodes=2, out_dir=tmp_path, seed=0, batch_size=B, sim=sim)
    assert out["episodes"] == 2
    r = ZarrEpisodeReader(tmp_path / "lift_can.zarr")
    assert r.num_episodes == 2
    t = r.episode_length(0)
    assert out["frames"] == t + r.episode_length(1)
    cam = r.read("camera_main_rgb", 0, slice(0, t))
    assert cam.shape == (t, 32, 32, 3) and cam.dtype == np.uint8
    assert r.read("right_hand_joints_idx", 0, 0).tolist() == [28]
    opening = r.read("right_hand_joints", 0, slice(0, t))[:, 0]
    assert (
        opening[0] == pytest.approx(0.09, abs=2e-3) and opening.min() < 0.065
    )  # open, then closed on the can
    pose = r.read("right_wrist_pose", 0, slice(0, t))
    assert pose.shape == (t, 6) and np.all(pose[:, 3:] == 0) and pose[-1, 2] > pose[:, 2].min() + 0.03
    np.testing.assert_array_equal(r.read("right_arm_joints", 0, slice(0, t)), pose[:, :3])
    assert str(r.read("sub_task_instruction", 0, 0)).strip() == "lift the can."
    for name in SENSORS:
        g = rollout.GROUP_NAMES[name]
        n, shape = tactile.sensor_shape(name, 16)
        assert r.shape(f"right_tactile_data_{g}")[1:] == (n, *shape)
        assert r.read(f"right_tactile_area_{g}", 1, 0).tolist() == list(tactile.sensor_areas(name))
        assert str(r.read(f"right_tactile_sensor_{g}", 1, 0)) == name
        assert str(r.read(f"right_tactile_type_{g}", 1, 0)) == tactile.sensor_type(name)


def test_cli_list_and_bad_input(capsys):
    from importlib import util as iu

    spec = iu.spec_from_file_location(
        "eval_sim", os.path.join(os.path.dirname(__file__), "../../scripts/eval_sim.py")
    )
    mod = iu.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--list"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    listed = json.loads(last)
    assert listed["tasks"] == list(tasks.TASK_NAMES) and listed["sensors"] == list(tactile.SENSOR_NAMES)
    assert mod.main(["--task", "stack_cups"]) == 2
    assert "unknown sim task 'stack_cups'" in capsys.readouterr().err
    assert mod.main(["--task", "lift_can", "--sensor", "SimGelSight,Nope"]) == 2
    assert "unknown sim sensor(s) ['Nope']" in capsys.readouterr().err
    assert mod.main(["--task", "lift_can", "--checkpoint", "/nonexistent/ckpt"]) == 2
    assert "load_checkpoint_policy" in capsys.readouterr().err
    assert mod.main(["--task", "lift_can", "--calibration", "/no/such/calib.json"]) == 2
    assert "--calibration: the --calibration argument is not JSON" in capsys.readouterr().err
    assert mod.main(["--task", "lift_can", "--calibration", "[1, 2]"]) == 2
    assert "holds a list; expected a JSON object" in capsys.readouterr().err


def test_cli_calibration_reads_a_file_or_inline_json(tmp_path):
    from importlib import util as iu

    spec = iu.spec_from_file_location(
        "eval_sim", os.path.join(os.path.dirname(__file__), "../../scripts/eval_sim.py")
    )
    mod = iu.module_from_spec(spec)
    spec.loader.exec_module(mod)
    blank = {"SimGelSight": {"gain": 0.0, "offset": 115.0}}
    path = tmp_path / "blank.json"
    path.write_text(json.dumps(blank))
    assert mod.read_calibration(str(path)) == blank
    assert mod.read_calibration(json.dumps(blank)) == blank
    path.write_text("{gain: 0}")
    with pytest.raises(ValueError, match=f"--calibration: {path} is not JSON"):
        mod.read_calibration(str(path))


def test_incompatible_policy_is_rejected():
    class Wrong:
        action_dim = 32

    class NoTouch:
        action_dim = 120
        tactile_sensors = ("GelSightMini",)

    with pytest.raises(ValueError, match="action dim is 32, the sim needs 120"):
        api.check_policy_compatible(Wrong(), ("SimWristFT",), "ckpt")
    with pytest.raises(ValueError, match=r"not trained with sim sensor\(s\) \['SimWristFT'\]"):
        api.check_policy_compatible(NoTouch(), ("SimWristFT",), "ckpt")


def test_generated_episode_reads_through_the_data_pipeline(sim, tmp_path):
    """The sample the data pipeline builds from a sim episode has the state the harness feeds the policy and
    actions that the harness executes back into the same wrist motion."""
    from ftp1_jax.data.sample import SampleSpec
    from ftp1_jax.data.sample import read_example
    from ftp1_jax.data.sample import sample_transforms
    from ftp1_jax.data.transforms import apply
    from ftp1_jax.data.zarr_io import ZarrEpisodeReader

    api.generate(
        "pull_out_key",
        ("SimGelSight", "SimWristFT"),
        episodes=1,
        out_dir=tmp_path,
        seed=0,
        batch_size=B,
        sim=sim,
    )
    r = ZarrEpisodeReader(tmp_path / "pull_out_key.zarr")
    step = 20
    spec = SampleSpec(action_horizon=8, image_size=(32, 32))
    s = apply(sample_transforms(spec, "sim").inputs, read_example(r, 0, step, spec))
    wrist = r.read("right_arm_joints", 0, slice(step, step + 8)).astype(np.float64)
    opening = float(r.read("right_hand_joints", 0, step)[0])
    expected = rollout.unified_state(wrist[0], opening)
    np.testing.assert_allclose(np.asarray(s["state"]).reshape(-1, 120)[-1], expected, atol=1e-6)
    np.testing.assert_allclose(s["actions"][:, 0:3], wrist - wrist[0], atol=1e-6)
    assert s["actions"][3, rollout.GRIPPER_DIM] == pytest.approx(
        float(r.read("right_hand_joints", 0, step + 3)[0]), abs=1e-6
    )
    mask = s["action_mask"][0]
    assert set(np.flatnonzero(mask).tolist()) == {*range(0, 12), 44}
    assert {k: v for k, v in s.items() if k.startswith("tactile_sensor/")} == {
        "tactile_sensor/right_tactile_gelsight": "SimGelSight",
        "tactile_sensor/right_tactile_wristft": "SimWristFT",
    }
    assert s["tactile/right_tactile_gelsight"].shape[-3:] == (224, 224, 3)
    np.testing.assert_array_equal(s["tactile_area/right_tactile_wristft"], [15])
    assert s["prompt"] == "pull the key out of the slot."


def test_the_projects_own_sim_data_loads_without_a_sensor_warning(sim, tmp_path, caplog):
    """The quickstart's form: gel pads rendered at 16 px and delivered at 16 px (data.tactile_image_size), and
    at FTP-1's 224; the registry (configs/sensors/Sim*.json) agrees with both, so the loader warns about nothing.
    A wrong channel count still warns."""
    import logging

    from ftp1_jax.data.sample import SampleSpec
    from ftp1_jax.data.sample import read_example
    from ftp1_jax.data.sample import reset_sensor_warnings
    from ftp1_jax.data.sample import sample_transforms
    from ftp1_jax.data.transforms import apply
    from ftp1_jax.data.zarr_io import ZarrEpisodeReader

    api.generate("lift_can", SENSORS, episodes=1, out_dir=tmp_path, seed=0, batch_size=B, sim=sim)
    r = ZarrEpisodeReader(tmp_path / "lift_can.zarr")
    reset_sensor_warnings()
    with caplog.at_level(logging.WARNING, logger="ftp1_jax.data"):
        for size in ((16, 16), (224, 224)):
            spec = SampleSpec(action_horizon=8, image_size=(32, 32), tactile_image_size=size)
            s = apply(sample_transforms(spec, "Sim_lift_can").inputs, read_example(r, 0, 5, spec))
            assert s["tactile/right_tactile_gelsight"].shape[-3:] == (*size, 3)
            assert s["tactile/right_tactile_taxel12x32"].shape[-2:] == (12, 32)
    assert [m.getMessage() for m in caplog.records if m.name.startswith("ftp1_jax")] == []


def test_cameras_retrace_for_a_new_batch_size(sim):
    """The camera ray tables are plain constants: rendering a second batch size retraces cleanly."""
    ep = tasks.sample_episode(
        tasks.get_task("put_bottle"), 1, env_mod.default_overrides(sim.mj_model), sim.ids, sim.mj_model.nq
    )
    ov4, data4 = sim.reset(
        {k: np.stack([ep.overrides[k]] * B) for k in env_mod.OVERRIDE_FIELDS}, np.stack([ep.qpos] * B)
    )
    ctrl = np.tile(np.r_[ep.qpos[list(sim.ids.wrist_qpos)], 0.045, 0.045], (B, 1)).astype(np.float32)
    data4, _, _ = sim.step(ov4, data4, ctrl, np.zeros((B, 6), np.float32), jax.random.PRNGKey(1))
    if isinstance(data4, env_mod.MujocoBatch):  # the C backend's stacked kinematics (what cameras read)
        data4 = data4.kin
    for b in (B, 2):
        ov, data = jax.tree_util.tree_map(lambda x, b=b: x[:b], (ov4, data4))
        cams = sim.render_cameras(ov, data)
        img = np.asarray(cams["camera_main_rgb"])
        assert img.shape == (b, 32, 32, 3)
        np.testing.assert_array_equal(img[0], img[-1])  # identical envs render identically
        assert len(np.unique(img[0].reshape(-1, 3), axis=0)) > 5  # table, objects, shading: not a blank frame
