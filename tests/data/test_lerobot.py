"""LeRobot datasets (v2.1, v3.0): our torch-free reader against lerobot's own decoding, the mapping onto FTP-1's
samples, bad input, bounded open files, and the converter to FTP-1's zarr.

The fixtures under ``lerobot_fixtures/`` were written by the real lerobot (0.4.4 for v3.0, 0.3.3 for v2.1; see
``make_fixtures.py``), and ``reference.npz`` beside each is lerobot's ``LeRobotDataset[i]`` for every frame.
"""

from __future__ import annotations

import json
import pathlib
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.errors import DataError
from ftp1_jax.data.lerobot import LeRobotEpisodeReader
from ftp1_jax.data.lerobot import LeRobotMapping
from ftp1_jax.data.lerobot_format import LeRobotDataset
from ftp1_jax.data.sample import SampleSpec
from ftp1_jax.data.source import DomainSource
from ftp1_jax.data.video import codec_available
from ftp1_jax.data.zarr_io import ZarrEpisodeReader
from ftp1_jax.tools import parity

FIXTURES = pathlib.Path(__file__).resolve().parent / "lerobot_fixtures"
NAMES = ("v30_video_av1", "v30_images", "v21_video_h264")
MAPPING = FIXTURES / "mapping.json"
MAPPING_STATE = FIXTURES / "mapping_state_actions.json"
CAMERAS = ("observation.images.top", "observation.images.wrist")
NUMBERS = ("observation.state", "action", "observation.tactile", "episode_index", "frame_index", "index")


def _reference(name: str) -> dict[str, np.ndarray]:
    z = np.load(FIXTURES / name / "reference.npz")
    return {k: z[k] for k in z.files}


def _copy(name: str, tmp_path: pathlib.Path) -> pathlib.Path:
    dst = tmp_path / name
    shutil.copytree(FIXTURES / name / "dataset", dst)
    return dst


def _edit_info(root: pathlib.Path, edit) -> None:
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    edit(info)
    path.write_text(json.dumps(info))


def test_the_pyav_wheel_decodes_h264_and_av1():
    assert codec_available("h264") and codec_available("av1")
    assert not codec_available("no-such-codec")


@pytest.mark.parametrize("name", NAMES)
def test_parity_cli_equals_lerobots_own_decoding(name, tmp_path):
    out = tmp_path / "pred.npz"
    assert parity.main(["lerobot", "--fixture", str(FIXTURES / name), "--out", str(out)]) == 0
    pred, ref = dict(np.load(out)), _reference(name)
    for key in NUMBERS:
        assert pred[key].dtype == ref[key].dtype, key
        np.testing.assert_array_equal(pred[key], ref[key], err_msg=key)
    np.testing.assert_array_equal(pred["task"], ref["task"])
    assert set(ref["task"].tolist()) == {"pick up the red cube", "place the cube in the bowl"}
    np.testing.assert_array_equal(pred["timestamp"], ref["timestamp"].reshape(-1))
    for cam in CAMERAS:
        assert pred[cam].shape == ref[cam].shape == (28, 32, 48, 3) and pred[cam].dtype == np.uint8
        diff = np.abs(pred[cam].astype(np.int16) - ref[cam].astype(np.int16))
        # PyAV's FFmpeg and lerobot's torchcodec decode these frames identically (measured: 0 everywhere);
        # the issue allows one uint8 step where decoders differ, embedded PNGs must be exact.
        assert diff.max() <= (0 if name.endswith("images") else 1), (cam, int(diff.max()))
    # frames really differ over time, so a decoder returning the wrong frame would fail
    assert np.abs(ref[CAMERAS[0]][1].astype(int) - ref[CAMERAS[0]][0]).max() > 0


def test_reader_metadata_per_version():
    v3, v2 = (
        LeRobotDataset(FIXTURES / "v30_video_av1" / "dataset"),
        LeRobotDataset(FIXTURES / "v21_video_h264" / "dataset"),
    )
    for ds in (v3, v2):
        assert ds.num_episodes == 3 and ds.num_frames == 28
        np.testing.assert_array_equal(ds.episode_lengths, [9, 12, 7])
        np.testing.assert_array_equal(ds.episode_starts, [0, 9, 21])
        assert ds.tasks == {0: "pick up the red cube", 1: "place the cube in the bowl"}
    assert v3.v3 and v3.video_file(1, CAMERAS[0])[0].name == "file-000.mp4"
    assert v3.video_file(1, CAMERAS[0])[1] == pytest.approx(0.9)  # episode 1 starts 9 frames into the file
    assert not v2.v3 and v2.video_file(1, CAMERAS[0]) == (
        v2.root / "videos" / "chunk-000" / CAMERAS[0] / "episode_000001.mp4",
        0.0,
    )


def test_random_access_equals_sequential_and_decoders_are_reused():
    ds = LeRobotDataset(FIXTURES / "v30_video_av1" / "dataset", max_open_videos=8)
    ref = _reference("v30_video_av1")
    rng = np.random.default_rng(0)
    for i in rng.permutation(28).tolist() * 2:
        np.testing.assert_array_equal(ds.read(CAMERAS[0], i, i + 1)[0], ref[CAMERAS[0]][i])
        np.testing.assert_array_equal(ds.read(CAMERAS[1], i, i + 1)[0], ref[CAMERAS[1]][i])
    assert ds.videos.opened == 2 and ds.videos.num_open == 2  # one file per camera, opened once
    # an LRU of one decoder reopens on every switch, and never holds more than one
    small = LeRobotDataset(FIXTURES / "v30_video_av1" / "dataset", max_open_videos=1)
    for i in (3, 5, 7):
        for cam in CAMERAS:
            np.testing.assert_array_equal(small.read(cam, i, i + 1)[0], ref[cam][i])
            assert small.videos.num_open == 1
    assert small.videos.opened == 6


def test_parquet_tables_are_bounded_by_the_lru():
    ds = LeRobotDataset(FIXTURES / "v21_video_h264" / "dataset", max_open_files=2)  # one parquet per episode
    ref = _reference("v21_video_h264")
    for e in (0, 1, 2, 0, 2):
        lo, hi = int(ds.episode_starts[e]), int(ds.episode_ends[e])
        np.testing.assert_array_equal(ds.read("observation.state", lo, hi), ref["observation.state"][lo:hi])
        assert ds.num_open_files <= 2


# ------------------------------------------------------------------------------------------ mapping and samples
def _source(name: str, mapping: pathlib.Path = MAPPING, horizon: int = 4, **spec) -> DomainSource:
    dom = DomainConfig(
        name="LR", path=str(FIXTURES / name / "dataset"), format="lerobot", mapping=str(mapping)
    )
    return DomainSource(dom, SampleSpec(action_horizon=horizon, image_size=(32, 48), **spec), None)


@pytest.mark.parametrize("name", NAMES)
def test_samples_follow_the_mapping_and_ftp1_rules(name):
    src, ref = _source(name), _reference(name)
    assert len(src) == 28
    state, action = ref["observation.state"].astype(np.float64), ref["action"].astype(np.float64)
    for i in (0, 5, 7, 8, 9, 27):
        s = src[i]
        ep_end = {0: 9, 5: 9, 7: 9, 8: 9, 9: 21, 27: 28}[i]
        # state: 7 joints in unified dims 9..15, the gripper in FAAS slot 28 of the right hand (dim 44)
        np.testing.assert_array_equal(s["state"][0, 9:16], state[i, :7].astype(np.float32))
        assert s["state"][0, 44] == np.float32(state[i, 7])
        others = np.delete(s["state"][0], [*range(9, 16), 44])
        assert not others.any()
        # actions: the recorded action rows, joints relative to the current state (mix), gripper absolute;
        # rows past the episode end repeat the last row and its mask
        rows = np.minimum(np.arange(i, i + 4), ep_end - 1)
        np.testing.assert_allclose(s["actions"][:, 9:16], action[rows, :7] - state[i, :7], rtol=0, atol=1e-7)
        np.testing.assert_array_equal(s["actions"][:, 44], action[rows, 7].astype(np.float32))
        mask = np.zeros(120, np.float32)
        mask[[*range(9, 16), 44]] = 1
        np.testing.assert_array_equal(s["action_mask"], np.tile(mask, (4, 1)))
        assert s["prompt"] == str(ref["task"][i]) + "."
        np.testing.assert_array_equal(s["images/camera_main_rgb_0"], ref[CAMERAS[0]][i])
        np.testing.assert_array_equal(s["images/right_wrist_camera_rgb_0"], ref[CAMERAS[1]][i])
        np.testing.assert_array_equal(s["tactile/right_tactile_xela"][0], ref["observation.tactile"][i])
        np.testing.assert_array_equal(s["tactile_area/right_tactile_xela"], [0, 1])
        assert s["tactile_sensor/right_tactile_xela"] == "XelaUSkin"
        assert s["tactile_type/right_tactile_xela"] == "matrix"


def test_an_image_tactile_group_from_a_video_feature():
    gel = {"feature": CAMERAS[1], "side": "right", "group": "gel", "sensor": "GelSightMini", "areas": [3]}
    reader = LeRobotEpisodeReader(FIXTURES / "v30_video_av1" / "dataset", _mapping(tactile=[gel]))
    assert reader.shape("right_tactile_data_gel") == (28, 1, 32, 48, 3)
    dom = DomainConfig(name="LR", path=str(reader.path), format="lerobot", mapping=str(MAPPING))
    src = DomainSource(dom, SampleSpec(action_horizon=2, tactile_image_size=(32, 48)), None)
    src.readers = [reader]
    s, ref = src[12], _reference("v30_video_av1")
    np.testing.assert_array_equal(s["tactile/right_tactile_gel"][0, 0], ref[CAMERAS[1]][12])
    assert s["tactile_area/right_tactile_gel"].tolist() == [3]
    assert s["tactile_type/right_tactile_gel"] == "image"
    # the arm7_gripper layout has no left hand, and FTP-1 zeroes a side without hand joints: refused, not dropped
    with pytest.raises(DataError, match=r"left_tactile_gel: the robot layout fills no left arm or hand dims"):
        LeRobotEpisodeReader(reader.path, _mapping(tactile=[{**gel, "side": "left"}]))


def test_future_state_actions_are_the_zarr_rule():
    src, ref = _source("v30_video_av1", MAPPING_STATE), _reference("v30_video_av1")
    state = ref["observation.state"].astype(np.float64)
    s = src[6]  # rows 6, 7, 8, then the last row repeated
    rows = [6, 7, 8, 8]
    np.testing.assert_allclose(s["actions"][:, 9:16], state[rows, :7] - state[6, :7], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(s["actions"][:, 44], state[rows, 7].astype(np.float32))


def test_a_domain_mapping_is_found_beside_the_dataset(tmp_path):
    root = _copy("v30_video_av1", tmp_path)
    shutil.copy(MAPPING, root / "ftp1_mapping.json")
    dom = DomainConfig(name="LR", path=str(root), format="lerobot", mapping="ftp1_mapping.json")
    assert dom.mapping_path() == root / "ftp1_mapping.json"
    assert len(DomainSource(dom, SampleSpec(action_horizon=2), None)) == 28
    with pytest.raises(ValueError, match="needs a mapping file"):
        DomainConfig(name="LR", path=str(root), format="lerobot")
    with pytest.raises(ValueError, match="format must be one of"):
        DomainConfig(name="LR", path=str(root), format="rlds")


def test_a_mixture_source_can_be_a_lerobot_dataset(tmp_path):
    from ftp1_jax.data.config import DataConfig
    from ftp1_jax.data.mixture import resolve_domains
    from ftp1_jax.data.mixture import source_counts

    source = {"name": "LR", "path": "v30_video_av1/dataset", "format": "lerobot", "mapping": str(MAPPING)}
    mix = tmp_path / "mix.json"
    mix.write_text(json.dumps({"sources": [{**source, "sample_scale": 1.5}]}))
    entries = resolve_domains(DataConfig(mixture=str(mix), root=str(FIXTURES), action_horizon=2))
    assert [(d.name, d.format, d.use_trajectory_ratio) for d in entries] == [
        ("LR_copy0", "lerobot", 1.0),
        ("LR_copy1_partial", "lerobot", 0.5),
    ]
    spec = SampleSpec(action_horizon=2)
    assert [len(DomainSource(d, spec, None)) for d in entries] == [
        28,
        9,
    ]  # the partial copy: int(3 * 0.5) episodes
    assert source_counts(FIXTURES / "v30_video_av1" / "dataset", "lerobot") == (3, 28)


# ------------------------------------------------------------------------------------------ bad input
def _mapping(**override) -> LeRobotMapping:
    d = json.loads(MAPPING.read_text())
    d.update(override)
    return LeRobotMapping.from_dict(d, source="test-mapping")


def test_missing_feature_names_the_feature_and_file():
    cams = {"camera_main_rgb": "observation.images.front"}
    with pytest.raises(DataError, match=r"missing LeRobot feature 'observation.images.front'.*info.json"):
        LeRobotEpisodeReader(FIXTURES / "v30_video_av1" / "dataset", _mapping(cameras=cams))


def test_feature_of_the_wrong_shape_names_the_feature():
    with pytest.raises(DataError, match=r"state feature 'observation.tactile'.*\(2, 4, 4, 3\).*\(8,\)"):
        LeRobotEpisodeReader(
            FIXTURES / "v30_video_av1" / "dataset",
            _mapping(state={"feature": "observation.tactile", "robot": "arm7_gripper"}),
        )
    bad_tactile = [
        {
            "feature": "observation.tactile",
            "side": "right",
            "group": "x",
            "sensor": "ATI-Mini45",
            "areas": [15],
        }
    ]
    with pytest.raises(
        DataError, match=r"right_tactile_x \(sensor ATI-Mini45.*observation.tactile.*expected \(1, 6\)"
    ):
        LeRobotEpisodeReader(FIXTURES / "v30_video_av1" / "dataset", _mapping(tactile=bad_tactile))
    with pytest.raises(DataError, match=r"camera camera_main_rgb maps to feature 'action'"):
        LeRobotEpisodeReader(
            FIXTURES / "v30_video_av1" / "dataset", _mapping(cameras={"camera_main_rgb": "action"})
        )


def test_bad_mapping_fields_are_named():
    with pytest.raises(ValueError, match="not in the sensor registry"):
        _mapping(
            tactile=[{"feature": "f", "side": "right", "group": "g", "sensor": "NoSuchSensor", "areas": [0]}]
        )
    with pytest.raises(ValueError, match="wrist-pose or head dim"):
        _mapping(state={"feature": "observation.state", "robot": {"state_dims": ["0:8"]}})
    with pytest.raises(ValueError, match="unknown mapping fields"):
        _mapping(camera={})


def test_video_shorter_than_its_index(tmp_path):
    root = _copy("v21_video_h264", tmp_path)
    videos = root / "videos" / "chunk-000" / CAMERAS[0]
    shutil.copy(
        videos / "episode_000002.mp4", videos / "episode_000001.mp4"
    )  # 7 frames for a 12-frame episode
    ds = LeRobotDataset(root)
    ds.read(CAMERAS[0], 9 + 6, 9 + 7)  # frames the short video has
    with pytest.raises(
        DataError,
        match=r"video is shorter than its index.*episode_000001.mp4.*key=observation.images.top, episode=1",
    ):
        ds.read(CAMERAS[0], 9 + 10, 9 + 11)


def test_v3_video_shorter_than_its_index(tmp_path):
    root = _copy("v30_video_av1", tmp_path)
    path = next((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    t = pq.read_table(path)
    col = f"videos/{CAMERAS[1]}/from_timestamp"
    shifted = pa.array([x + 1.0 for x in t.column(col).to_pylist()], t.schema.field(col).type)
    pq.write_table(t.set_column(t.column_names.index(col), col, shifted), path)
    ds = LeRobotDataset(root)
    with pytest.raises(
        DataError,
        match=r"video is shorter than its index.*file-000.mp4.*key=observation.images.wrist, episode=2",
    ):
        ds.read(CAMERAS[1], 27, 28)


def test_unknown_codec_and_newer_version(tmp_path):
    root = _copy("v30_video_av1", tmp_path)
    _edit_info(root, lambda i: i["features"][CAMERAS[0]]["info"].update({"video.codec": "vp42"}))
    with pytest.raises(DataError, match=r"unknown video codec 'vp42'.*info.json.*observation.images.top"):
        LeRobotDataset(root)
    _edit_info(root, lambda i: i.update(codebase_version="v4.0"))
    with pytest.raises(DataError, match=r"'v4.0' is newer than supported.*info.json"):
        LeRobotDataset(root)


def test_a_missing_column_names_the_file_and_episode(tmp_path):
    root = _copy("v21_video_h264", tmp_path)
    path = root / "data" / "chunk-000" / "episode_000001.parquet"
    t = pq.read_table(path)
    pq.write_table(t.drop(["action"]), path)
    ds = LeRobotDataset(root)
    ds.read("action", 0, 9)
    with pytest.raises(
        DataError,
        match=r"missing LeRobot feature 'action' in the data file.*episode_000001.parquet.*episode=1",
    ):
        ds.read("action", 9, 21)


# ------------------------------------------------------------------------------------------ converter
def test_converter_writes_ftp1_zarr_that_reads_back_equal(tmp_path):
    from ftp1_jax.conversion.lerobot_to_zarr import convert_lerobot_to_zarr

    dst = tmp_path / "domain" / "converted.zarr"
    report = convert_lerobot_to_zarr(
        FIXTURES / "v30_video_av1" / "dataset", dst, MAPPING_STATE, image_codec="none"
    )
    assert report == {"episodes": 3, "frames": 28}
    z = ZarrEpisodeReader(dst)
    assert z.num_episodes == 3 and z.episode_ends.tolist() == [9, 21, 28]
    ref = _reference("v30_video_av1")
    np.testing.assert_array_equal(z.read_range("camera_main_rgb", 0, 28), ref[CAMERAS[0]])
    np.testing.assert_array_equal(z.read_range("right_arm_joints", 0, 28), ref["observation.state"][:, :7])
    assert z.read_range("right_hand_joints_idx", 0, 1).tolist() == [[28]]
    assert z.read_range("sub_task_instruction", 9, 10)[0] == "place the cube in the bowl"
    zsrc = DomainSource(
        DomainConfig(name="LR", path=str(dst.parent)), SampleSpec(action_horizon=4, image_size=(32, 48)), None
    )
    lsrc = _source("v30_video_av1", MAPPING_STATE)
    assert len(zsrc) == len(lsrc) == 28
    for i in range(28):
        a, b = zsrc[i], lsrc[i]
        assert sorted(a) == sorted(b)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"sample {i} key {k}")
    with pytest.raises(ValueError, match="no action key"):
        convert_lerobot_to_zarr(FIXTURES / "v30_video_av1" / "dataset", tmp_path / "x.zarr", MAPPING)


def test_convert_dataset_script(tmp_path):
    import runpy

    dst = tmp_path / "out.zarr"
    argv = [
        "lerobot-to-zarr",
        str(FIXTURES / "v21_video_h264" / "dataset"),
        str(dst),
        "--mapping",
        str(MAPPING),
    ]
    mod = runpy.run_path(str(pathlib.Path(__file__).resolve().parents[2] / "scripts" / "convert_dataset.py"))
    assert mod["main"]([*argv, "--actions-from-state", "--image-codec", "none"]) == 0
    z = ZarrEpisodeReader(dst)
    ref = _reference("v21_video_h264")
    np.testing.assert_array_equal(z.read_range("right_wrist_camera_rgb", 0, 28), ref[CAMERAS[1]])
    np.testing.assert_array_equal(z.read_range("right_tactile_data_xela", 0, 28), ref["observation.tactile"])


# ------------------------------------------------------------------------------------------ end to end
@pytest.mark.slow
def test_train_toy_on_a_lerobot_domain_mixed_with_a_zarr_domain(tmp_path):
    """scripts/compute_norm_stats.py and scripts/train.py on a mixture of a zarr domain and a LeRobot domain."""
    import subprocess
    import sys

    from ftp1_jax.data.generate import write_synthetic_dataset

    repo = pathlib.Path(__file__).resolve().parents[2]
    write_synthetic_dataset(
        tmp_path / "zarr" / "a.zarr",
        num_episodes=2,
        episode_lengths=[16, 20],
        sensors=[{"sensor": "ATI-Mini45", "group": "wristft", "areas": [15]}],
        cameras=["camera_main_rgb"],
        camera_size=(32, 32),
    )
    domains = (
        f'{{ name = "ToyZarr", path = "{tmp_path / "zarr"}" }}, '
        f'{{ name = "ToyLeRobot", path = "{FIXTURES / "v30_video_av1" / "dataset"}", format = "lerobot", '
        f'mapping = "{MAPPING}" }}'
    )
    data = (
        f'[data]\nmixture = ""\nroot = ""\ndomains = [{domains}]\nnorm_stats_dir = "{tmp_path / "stats"}"\n'
        "action_horizon = 4\nimage_size = [28, 28]\ncache_chunks = 64\n"
    )
    (tmp_path / "data.toml").write_text(data)
    model = (
        '[model]\nimage_keys = ["camera_main_rgb_0", "right_wrist_camera_rgb_0"]\ntactile_sensors = [{ sensor = "ATI-Mini45", type = "state", shape = [6] }, '
        '{ sensor = "XelaUSkin", type = "matrix", shape = [4, 4, 3] }]\n'
    )
    (tmp_path / "train.toml").write_text(f'base = "ftp1_toy"\nnum_train_steps = 4\n{model}{data}')
    done = subprocess.run(
        [sys.executable, "scripts/compute_norm_stats.py", "--data-config", str(tmp_path / "data.toml")],
        cwd=repo,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    stats = json.loads(
        (tmp_path / "stats" / "ToyLeRobot" / "independent_norm_stats_all_t0_zscore.json").read_text()
    )
    ref = _reference("v30_video_av1")
    # the LeRobot domain's state stats are those of its state feature, placed in the unified dims
    mean = np.asarray(stats["params"]["state"]["mean"])
    np.testing.assert_allclose(
        mean[[*range(9, 16), 44]], ref["observation.state"].astype(np.float64).mean(0), atol=1e-6
    )
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "scripts/train.py",
        f"--config={tmp_path / 'train.toml'}",
        f"--checkpoint_dir={run}",
        "--logging.log_interval=1",
        "--checkpoint.save_interval=4",
        "--schedule.warmup_steps=1",
    ]
    done = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records if "loss" in r]
    assert len(losses) == 4 and all(np.isfinite(losses)), losses


def test_threaded_grain_reads_equal_unthreaded():
    from ftp1_jax.data.config import DataConfig
    from ftp1_jax.data.pipeline import make_domain_batch_iterator

    dom = DomainConfig(
        name="LR", path=str(FIXTURES / "v30_video_av1" / "dataset"), format="lerobot", mapping=str(MAPPING)
    )
    batches = []
    for threads in (0, 3):
        cfg = DataConfig(
            domains=(dom,), action_horizon=4, image_size=(32, 48), num_read_threads=threads, prefetch=3
        )
        it = make_domain_batch_iterator(cfg, batch_size=4, normalize=False)
        batches.append([next(it)[0] for _ in range(6)])
    for a, b in zip(*batches):
        assert sorted(a) == sorted(b)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
