"""Unit tests of the sim's pure pieces: SDF height maps, tactile sensors, camera ray caster, task sampling
and predicates, result statistics. No MJX compile here."""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftp1_jax.sim import api
from ftp1_jax.sim import camera
from ftp1_jax.sim import rollout
from ftp1_jax.sim import scene
from ftp1_jax.sim import tactile
from ftp1_jax.sim import tasks
from ftp1_jax.sim import video

EYE = jnp.eye(3)
# jitted once per static configuration: op-by-op eager dispatch of these small kernels is far slower on CPU
render_sensor = jax.jit(tactile.render_sensor, static_argnums=(0, 4, 5))
render_camera = jax.jit(camera.render, static_argnums=(10, 11))


def test_box_sdf_values():
    half = jnp.array([0.01, 0.02, 0.03])
    q = jnp.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.02, 0.03, 0.0], [0.005, 0.0, 0.0]])
    np.testing.assert_allclose(
        tactile.box_sdf(q, half), [-0.01, 0.01, np.hypot(0.01, 0.01), -0.005], atol=1e-7
    )


def _pressed_heights(depth: float, obj_x: float = 0.0):
    """Left pad at the origin (face towards +y at y = PAD_HALF[1]); a 2 cm cube pressed ``depth`` into it."""
    half = jnp.array([0.01, 0.01, 0.01])
    obj = jnp.array([obj_x, scene.PAD_HALF[1] + 0.01 - depth, 0.0])
    return tactile.pad_height_map(jnp.zeros(3), EYE, obj, EYE, half, -1.0)


def test_height_map_contact_patch_and_penetration():
    h_free, pen_free = _pressed_heights(-0.005)  # 5 mm away: nothing
    assert float(h_free.max()) == 0.0 and float(pen_free) == 0.0
    h, pen = _pressed_heights(0.001, obj_x=0.008)  # pressed 1 mm, cube shifted to +x
    assert h.shape == (tactile.GRID, tactile.GRID)
    assert 0.0015 < float(h.max()) <= tactile.H_MAX
    assert float(pen) == pytest.approx(0.001 + tactile.DOME, abs=2e-4)
    cols = np.asarray(h).mean(axis=0)  # columns run along pad x
    assert cols[-1] > 0 and cols[0] == 0.0  # patch only on the +x side where the cube is
    deeper, _ = _pressed_heights(0.002, obj_x=0.008)
    assert float(deeper.sum()) > float(h.sum())


def test_taxels_split_the_pad_force():
    h, _ = _pressed_heights(0.001, obj_x=0.005)
    f = jnp.array([0.5, -6.0, 1.0])
    t4 = tactile.taxel_4x4x3(h, f)
    np.testing.assert_allclose(np.asarray(t4).sum(axis=(0, 1)), [6.0, 0.5, 1.0], rtol=1e-4)
    t12 = tactile.taxel_12x32(h, f)
    assert t12.shape == (12, 32)
    assert float(t12.sum()) == pytest.approx(6.0, rel=1e-4)
    assert float(np.asarray(t12)[:3].sum()) < float(np.asarray(t12)[-3:].sum())  # rows run along +x


def test_sensor_outputs_shapes_dtypes_and_contact_signal():
    h_c, _ = _pressed_heights(0.001)
    h0 = jnp.zeros_like(h_c)
    heights = jnp.stack([h_c, h0])
    forces = jnp.array([[0.0, 5.0, 0.0], [0.0, 0.0, 0.0]])
    ft = jnp.arange(6.0)
    key = jnp.zeros(2, jnp.uint32)
    no_noise = tactile.SensorCalibration(noise_std=0.0)
    for name in tactile.SENSOR_NAMES:
        out = render_sensor(name, heights, forces, ft, 32, no_noise, key)
        n, shape = tactile.sensor_shape(name, 32)
        assert out.shape == (n, *shape), name
        assert out.dtype == (jnp.uint8 if tactile.sensor_type(name) == "image" else jnp.float32)
        if name != "SimWristFT":
            diff = np.abs(np.asarray(out[0], np.float32) - np.asarray(out[1], np.float32)).mean()
            assert diff > 1.0 if tactile.sensor_type(name) == "image" else diff > 0.01, name
    np.testing.assert_allclose(
        render_sensor("SimWristFT", heights, forces, ft, 32, no_noise, key)[0], np.arange(6.0)
    )
    cal = tactile.SensorCalibration(gain=2.0, offset=1.0, noise_std=0.0)
    np.testing.assert_allclose(
        render_sensor("SimWristFT", heights, forces, ft, 32, cal, key)[0], 2 * np.arange(6.0) + 1
    )
    noisy = render_sensor(
        "SimWristFT", heights, forces, ft, 32, tactile.SensorCalibration(noise_std=0.1), key
    )
    assert 0 < float(np.abs(noisy[0] - np.arange(6.0)).max()) < 0.6


def test_sensor_name_errors():
    with pytest.raises(ValueError, match=r"unknown sim sensor.*GelSightMax.*SimGelSight"):
        tactile.check_sensor_names(["GelSightMax"], "where")
    with pytest.raises(ValueError, match="repeat"):
        tactile.check_sensor_names(["SimWristFT", "SimWristFT"], "where")
    with pytest.raises(ValueError, match="unknown fields"):
        tactile.calibration_from_dict({"SimWristFT": {"bias": 1.0}})
    assert tactile.calibration_from_dict({"SimWristFT": {"noise_std": 0}})["SimWristFT"].noise_std == 0.0
    assert tactile.sensor_areas("SimWristFT") == (15,) and tactile.sensor_areas("SimGelSight") == (0, 1)


def test_camera_ray_caster_sees_box_table_and_sky():
    rays = camera.camera_rays(60.0, 16, 16)
    # camera 0.5 m above the table looking straight down (-z), a red 10 cm box below its centre
    img = render_camera(
        rays,
        jnp.array([0.0, 0.0, 0.5]),
        EYE,
        jnp.array([[0.0, 0.0, 0.05]]),
        EYE[None],
        jnp.array([[0.05, 0.05, 0.05]]),
        jnp.array([[1.0, 0.0, 0.0]]),
        jnp.array([True]),
        jnp.array([0.2, 0.2]),
        jnp.array([0.5, 0.5, 0.5]),
        16,
        16,
    )
    img = np.asarray(img)
    assert img.dtype == np.uint8 and img.shape == (16, 16, 3)
    c = img[8, 8].astype(int)
    assert c[0] > 150 and c[1] == 0 and c[2] == 0  # lit red top face
    edge = img[8, 3].astype(int)  # table (gray) beside the box
    assert abs(edge[0] - edge[1]) < 3 and edge[0] > 40
    hidden = render_camera(
        rays,
        jnp.array([0.0, 0.0, 0.5]),
        EYE,
        jnp.array([[0.0, 0.0, 0.05]]),
        EYE[None],
        jnp.array([[0.05, 0.05, 0.05]]),
        jnp.array([[1.0, 0.0, 0.0]]),
        jnp.array([False]),
        jnp.array([0.01, 0.01]),
        jnp.array([0.5, 0.5, 0.5]),
        16,
        16,
    )
    np.testing.assert_array_equal(
        np.asarray(hidden)[8, 8], np.round(np.asarray(camera.SKY) * 255).astype(np.uint8)
    )


@pytest.fixture(scope="module")
def model_bits():
    m = scene.build_model()
    from ftp1_jax.sim import env

    return m, scene.scene_ids(m), env.default_overrides(m)


def test_task_sampling_is_seeded_and_randomises(model_bits):
    m, ids, defaults = model_bits
    assert set(tasks.TASK_NAMES) == {
        "insert_hole",
        "insert_tube",
        "pull_out_key",
        "lift_can",
        "put_bottle",
        "wipe_board",
    }
    for name in tasks.TASK_NAMES:
        t = tasks.get_task(name)
        a = tasks.sample_episode(t, 3, defaults, ids, m.nq)
        b = tasks.sample_episode(t, 3, defaults, ids, m.nq)
        c = tasks.sample_episode(t, 4, defaults, ids, m.nq)
        np.testing.assert_array_equal(a.qpos, b.qpos)
        assert not np.array_equal(a.overrides["geom_size"], c.overrides["geom_size"]), name
        assert a.instruction.endswith(".") and a.horizon > 50
    hole = tasks.sample_episode(tasks.get_task("insert_hole"), 0, defaults, ids, m.nq).info
    assert 0 < np.abs(hole["hole_estimate"] - hole["hole"]).max() <= 0.003
    wipe = tasks.sample_episode(tasks.get_task("wipe_board"), 0, defaults, ids, m.nq)
    assert f"{wipe.info['force']:.1f} N" in wipe.instruction
    with pytest.raises(ValueError, match=r"unknown sim task 'stack_cups'.*insert_hole"):
        tasks.get_task("stack_cups")


def _priv(**kw):
    p = {
        "finite": True,
        "pad_penetration": np.zeros(2),
        "obj_pos": np.array([0.1, 0.0, 0.04]),
        "obj_zaxis": np.array([0.0, 0.0, 1.0]),
        "wrist_pos": np.array([0.1, 0.0, 0.12]),
        "pad_force": np.zeros((2, 3)),
        "contact_area": np.zeros(2),
        "opening": 0.05,
        "board_force": 0.0,
    }
    p.update(kw)
    return p


def test_grasp_load_randomisation_needs_touch(model_bits):
    """lift_can and pull_out_key draw loads the default 8 N grip cannot always hold (see docs/sim.md)."""
    m, ids, defaults = model_bits
    for name, (lo, hi), (mlo, mhi) in (
        ("lift_can", (0.2, 1.0), (0.3, 0.8)),
        ("pull_out_key", (0.15, 0.9), (0.35, 0.7)),
    ):
        eps = [tasks.sample_episode(tasks.get_task(name), s, defaults, ids, m.nq) for s in range(40)]
        mass = np.array([e.overrides["body_mass"][ids.obj_body] for e in eps])
        mu = np.array([e.overrides["pair_friction"][ids.pad_pairs[0], 0] for e in eps])
        assert lo <= mass.min() and mass.max() <= hi and mass.max() - mass.min() > 0.4 * (hi - lo), name
        assert mlo <= mu.min() + 1e-6 and mu.max() <= mhi + 1e-6, name
        # even statically, an 8 N grip on both pads cannot carry the weight of some episodes
        assert np.mean(2 * mu * 8.0 < mass * 9.81) > 0.05, name
    key = tasks.sample_episode(tasks.get_task("pull_out_key"), 0, defaults, ids, m.nq).info
    assert key["obj_half"][1] >= 0.0054  # thick enough for the fingers to squeeze past 10 N


def test_predicates_success_and_failure_reasons(model_bits):
    m, ids, defaults = model_bits
    t = tasks.get_task("insert_hole")
    info = tasks.sample_episode(t, 0, defaults, ids, m.nq).info
    hz = info["obj_half"][2]
    inside = _priv(obj_pos=np.array([*info["hole"], hz + 0.002]))
    assert t.check(info, inside, {}) == ("success", "")
    above = _priv(obj_pos=np.array([*info["hole"], hz + 0.03]))
    assert t.check(info, above, {}) == ("running", "timeout_not_inserted")
    tilted = _priv(obj_pos=np.array([*info["hole"], hz]), obj_zaxis=np.array([0.2, 0.0, 0.98]))
    assert t.check(info, tilted, {})[0] == "running"
    assert t.check(info, _priv(finite=False), {}) == ("fail", "physics_nan")
    assert t.check(info, _priv(pad_penetration=np.array([0.0, 0.02])), {}) == ("fail", "physics_penetration")
    assert t.check(info, _priv(obj_pos=np.array([0.9, 0.0, 0.0])), {}) == ("fail", "object_left_workspace")
    can = tasks.get_task("lift_can")
    cinfo = tasks.sample_episode(can, 0, defaults, ids, m.nq).info
    assert can.check(cinfo, _priv(pad_penetration=np.array([0.007, 0.0])), {}) == ("fail", "gel_overpress")


def test_wilson_interval_and_summary():
    lo, hi = rollout.wilson_interval(90, 100)
    assert lo == pytest.approx(0.8256, abs=1e-3) and hi == pytest.approx(0.9448, abs=1e-3)
    assert rollout.wilson_interval(0, 10)[0] == 0.0
    res = [rollout.EpisodeResult(i, i < 3, "" if i < 3 else "timeout_x", 10 + i, "p.") for i in range(4)]
    s = rollout.summarize("lift_can", ("SimWristFT",), res, "expert")
    assert s["success_rate"] == 0.75 and s["failure_reasons"] == {"timeout_x": 1} and s["mean_length"] == 11.5


def test_action_row_roundtrip():
    a = rollout.action_row(np.array([0.1, 0.2, 0.3]), np.array([0.11, 0.18, 0.3]), 0.04)
    np.testing.assert_allclose(a[0:3], [0.01, -0.02, 0.0], atol=1e-12)
    np.testing.assert_allclose(a[3:9], [1, 0, 0, 0, 1, 0])
    assert a[rollout.GRIPPER_DIM] == 0.04 and rollout.GRIPPER_DIM == 44
    np.testing.assert_allclose(a[9:12], [0.11, 0.18, 0.3])


def test_random_baseline_draws_uniform_wrist_offsets_and_openings():
    """The sim's random baseline (docs/sim.md): per query 8 rows of U(+-3 cm) wrist offsets, then 8 U(0, max)
    openings, from the generator seeded with the policy's seed; rotation and the arm joints hold the state."""
    policy = api.make_policy("random", "lift_can", ("SimWristFT",), seed=5)
    assert policy.needs_images is False and policy.metadata["noise"] == "uniform"
    state = rollout.unified_state(np.array([0.1, -0.2, 0.3]), 0.05)
    rng = np.random.default_rng(5)
    for _ in range(2):  # the second query continues the same stream
        chunk = policy.infer({"state": state, "prompt": "lift the can", "privileged": {"finite": True}})[
            "actions"
        ]
        offsets, openings = rng.uniform(-0.03, 0.03, (8, 3)), rng.uniform(0.0, scene.MAX_OPENING, 8)
        assert chunk.shape == (8, 120) and chunk.dtype == np.float32
        np.testing.assert_array_equal(chunk[:, 0:3], offsets.astype(np.float32))
        np.testing.assert_array_equal(chunk[:, rollout.GRIPPER_DIM], openings.astype(np.float32))
        np.testing.assert_array_equal(chunk[:, 3:9], np.tile([1, 0, 0, 0, 1, 0], (8, 1)))
        np.testing.assert_allclose(chunk[:, 9:12], np.tile([0.1, -0.2, 0.3], (8, 1)), rtol=1e-7)
        others = np.delete(chunk, [*range(12), rollout.GRIPPER_DIM], axis=1)
        np.testing.assert_array_equal(others, 0.0)


def test_frame_strip(tmp_path):
    strip = video.FrameStrip(("SimGelSight", "SimTaxel4x4x3", "SimWristFT"), every=2)
    cams = {c: np.full((1, 8, 8, 3), 100, np.uint8) for c in ("camera_main_rgb", "right_wrist_camera_rgb")}
    sens = {
        "SimGelSight": np.zeros((1, 2, 4, 4, 3), np.uint8),
        "SimTaxel4x4x3": np.ones((1, 2, 4, 4, 3), np.float32),
    }
    for t in range(5):
        strip(t, cams, sens)
    path = strip.save(tmp_path / "s.png")
    import imagecodecs

    img = imagecodecs.png_decode(pathlib.Path(path).read_bytes())
    assert img.shape == (3 * 8, 6 * 8, 3) and img[0, 0, 0] == 100


def test_frame_video_is_an_mp4_of_every_step(tmp_path):
    import av

    rec = video.make_recorder(tmp_path / "v.mp4", ("SimGelSight", "SimWristFT"))
    assert isinstance(rec, video.FrameVideo)
    rng = np.random.default_rng(0)
    frames = []
    for t in range(6):
        level = 40 * t  # a flat grey that changes every step: survives H.264 within a few levels
        cams = {
            c: np.full((1, 7, 7, 3), level, np.uint8) for c in ("camera_main_rgb", "right_wrist_camera_rgb")
        }
        sens = {"SimGelSight": rng.integers(0, 255, (1, 2, 7, 7, 3)).astype(np.uint8)}
        rec(t, cams, sens)
        frames.append(level)
    path = rec.save(tmp_path / "v.mp4")
    with av.open(path) as container:
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    # 4 tiles of 7 px, scaled 4x: 28 x 112, even already; one frame per control step
    assert len(decoded) == 6 and decoded[0].shape == (28, 112, 3)
    for img, level in zip(decoded, frames):
        assert abs(float(img[2:26, 2:54].mean()) - level) < 4  # the two camera tiles
    with pytest.raises(ValueError, match=r"expected a \.mp4 \(video\) or \.png"):
        video.make_recorder(tmp_path / "v.gif", ("SimWristFT",))
