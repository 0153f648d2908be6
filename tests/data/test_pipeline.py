from __future__ import annotations

import json

import numpy as np
import pytest

from ftp1_jax.data.loader import make_train_iterator
from ftp1_jax.data.mixture import expand_copies
from ftp1_jax.data.mixture import ftp1_mix_scales
from ftp1_jax.data.mixture import load_mixture
from ftp1_jax.data.mixture import resolve_domains
from ftp1_jax.data.pipeline import DomainBatchIterator
from ftp1_jax.data.pipeline import epoch_batches
from ftp1_jax.data.pipeline import make_domain_batch_iterator
from ftp1_jax.data.pipeline import make_sources


@pytest.fixture(scope="module")
def sources(toy_config):
    return make_sources(toy_config)


@pytest.fixture(scope="module")
def light_sources(toy_config):
    """Without camera frames: the index/plan tests do not need them."""
    return make_sources(toy_config, load_images=False)


def test_epoch_plan_follows_ftp1_domain_batch_sampler():
    plan = epoch_batches([10, 3], 4, seed=5, epoch=2)
    assert len(plan) == 3 + 1
    for entry, idx in plan:
        assert len(idx) == 4 and all(0 <= i < [10, 3][entry] for i in idx)
    tail = next(idx for e, idx in plan if e == 1)
    assert tail[3] == tail[0]  # the short tail is filled by cycling its own indices
    covered = sorted({i for e, idx in plan if e == 0 for i in idx})
    assert covered == list(range(10))
    assert plan == epoch_batches([10, 3], 4, seed=5, epoch=2) != epoch_batches([10, 3], 4, seed=5, epoch=3)


def test_batches_hold_one_domain_and_documented_keys(sources, toy_config):
    it = DomainBatchIterator(sources, batch_size=3, seed=0, local_devices=2)
    step = next(it)
    assert len(step) == 2
    for b in step:
        assert len(set(b["domain"].tolist())) == 1 and len(set(b["domain_id"].tolist())) == 1
        assert b["state"].shape == (3, 1, 120) and b["state"].dtype == np.float32
        assert b["actions"].shape == (3, 8, 120) and b["action_mask"].shape == (3, 8, 120)
        assert b["prompt"].dtype.kind == "U"
        tac = [k for k in b if k.startswith("tactile/")]
        assert tac
        for k in tac:
            name = k.split("/", 1)[1]
            assert b[f"tactile_area/{name}"].dtype == np.int32 and b[f"tactile_present/{name}"].all()
            if f"tactile_affine/{name}" in b:  # image tactile, normalised on the accelerator (default)
                assert b[k].dtype == np.uint8 and b[f"tactile_affine/{name}"].shape == (3, 2, 3)
                assert b[f"tactile_clip/{name}"].shape == (3,)
            else:
                assert b[k].dtype == np.float32 and np.all(np.abs(b[k]) <= 10)
        cams = [k for k in b if k.startswith("images/")]
        assert cams and all(b[k].shape == (3, 224, 224, 3) and b[k].dtype == np.uint8 for k in cams)
        left = [k for k in b if k.startswith("tactile_area/left")]
        for k in left:
            assert b[k].min() >= 24


def test_normalised_values_match_stats(sources):
    src = sources[0]
    s = src[5]
    raw = src.raw(5)
    mean, std = src.stats[0].params["actions"]["mean"], src.stats[0].params["actions"]["std"]
    np.testing.assert_allclose(s["actions"], np.clip((raw["actions"] - mean) / std, -10, 10), atol=1e-5)


def test_deterministic_and_resumable(light_sources):
    sources = light_sources
    a = DomainBatchIterator(sources, batch_size=2, seed=7, local_devices=2)
    b = DomainBatchIterator(sources, batch_size=2, seed=7, local_devices=2)
    for _ in range(2):
        x, y = next(a), next(b)
        assert [d["data_index"].tolist() for d in x] == [d["data_index"].tolist() for d in y]
    state = json.loads(json.dumps(a.get_state()))
    assert state["step"] == 2
    state["step"] = a.steps_per_epoch - 1  # jump near the epoch end so the replay crosses into epoch 1
    a.set_state(state)
    expected = [[(d["domain"][0], d["data_index"].tolist()) for d in next(a)] for _ in range(2)]
    assert a.get_state()["epoch"] == 1 and a.get_state()["step"] == 1
    c = DomainBatchIterator(sources, batch_size=2, seed=7, local_devices=2)
    c.set_state(state)
    got = [[(d["domain"][0], d["data_index"].tolist()) for d in next(c)] for _ in range(2)]
    assert got == expected
    d = DomainBatchIterator(sources, batch_size=3, seed=7, local_devices=2)
    with pytest.raises(ValueError, match="batch_size"):
        d.set_state(state)


def test_process_sharding_partitions_each_step(light_sources):
    sources = light_sources
    full = DomainBatchIterator(sources, batch_size=2, seed=1, local_devices=4)
    shards = [
        DomainBatchIterator(sources, batch_size=2, seed=1, process_index=p, process_count=2, local_devices=2)
        for p in range(2)
    ]
    for _ in range(1):
        want = [(x["domain"][0], x["data_index"].tolist()) for x in next(full)]
        got = [(x["domain"][0], x["data_index"].tolist()) for s in shards for x in next(s)]
        assert got == want


def test_mixture_scales_and_copies(toy_config):
    mix = load_mixture("ftp1_26_sources")
    assert len(mix["sources"]) == 26
    assert {s["group"] for s in mix["sources"]} == {"Human", "DexHand", "GripperAndUMI"}
    steps = {"a": 100, "b": 400, "c": 1000}
    scales = ftp1_mix_scales(
        steps,
        {"a": "G1", "b": "G1", "c": "G2"},
        {"G1": {"share": 0.5, "alpha": 0.0}, "G2": {"share": 0.5, "alpha": 1.0}},
    )
    np.testing.assert_allclose([scales["a"] * 100, scales["b"] * 400, scales["c"] * 1000], [375, 375, 750])
    doms = resolve_domains(toy_config)
    assert [d.name for d in doms] == ["ToyGripper", "ToyBimanualDex_copy0", "ToyBimanualDex_copy1"]
    assert {d.norm_domain for d in doms} == {"ToyGripper", "ToyBimanualDex"}
    from ftp1_jax.data.config import DomainConfig

    parts = expand_copies([DomainConfig("x", "/p", sample_scale=2.3456)])
    assert [(p.name, p.use_trajectory_ratio) for p in parts] == [
        ("x_copy0", 1.0),
        ("x_copy1", 1.0),
        ("x_copy2_partial", 0.3456),
    ]


def test_make_iterator_from_config(toy_config):
    it = make_domain_batch_iterator(toy_config, batch_size=2, local_devices=1, seed=3)
    (b,) = next(it)
    assert b["state"].shape == (2, 1, 120)
    assert it.get_state()["step"] == 1


def test_tactile_images_on_device_affine_matches_host(toy_config):
    import dataclasses

    host = make_sources(dataclasses.replace(toy_config, tactile_images_on_device=False), load_images=False)[0]
    dev = make_sources(dataclasses.replace(toy_config, tactile_images_on_device=True), load_images=False)[0]
    a, b = host[3], dev[3]
    key = "right_tactile_gripper"
    assert b[f"tactile/{key}"].dtype == np.uint8 and b[f"tactile_affine/{key}"].shape == (2, 3)
    scale, offset = b[f"tactile_affine/{key}"]
    clip = b[f"tactile_clip/{key}"]
    on_device = np.clip(b[f"tactile/{key}"].astype(np.float32) * scale + offset, -clip, clip)
    np.testing.assert_allclose(on_device, a[f"tactile/{key}"], atol=1e-5)
    np.testing.assert_array_equal(a["tactile/right_tactile_wristft"], b["tactile/right_tactile_wristft"])


def test_trainer_iterator_stacks_device_batches(toy_config):
    from ftp1_jax.training.data_iface import BatchLayout
    from ftp1_jax.training.data_iface import check_batch

    layout = BatchLayout(
        num_devices=2, num_local_devices=2, local_batch_size=2, process_index=0, process_count=1, seed=4
    )
    it = make_train_iterator(toy_config, layout)
    assert it.domain_names == ["ToyGripper", "ToyBimanualDex_copy0", "ToyBimanualDex_copy1"]
    keys = {"GelSightMini_image_224_224_3", "ATI-Mini45_state_6", "XelaUSkin_matrix_4_4_3"}
    seen_domains = set()
    for step in range(3):
        batch = next(it)
        doms = check_batch(batch, layout, step)
        seen_domains |= set(doms.tolist())
        for k in keys:
            assert batch[f"tactile_present/{k}"].shape == (4,)
        for dev, d in enumerate(doms):
            rows = slice(2 * dev, 2 * dev + 2)
            gripper = it.domain_names[d] == "ToyGripper"
            assert batch["tactile_present/GelSightMini_image_224_224_3"][rows].all() == gripper
            assert batch["tactile_present/XelaUSkin_matrix_4_4_3"][rows].all() != gripper
            if not gripper:  # both hands' fingertips in one key: slots 0..4 and 24..28
                np.testing.assert_array_equal(
                    batch["tactile_area/XelaUSkin_matrix_4_4_3"][rows][0], [0, 1, 2, 3, 4, 24, 25, 26, 27, 28]
                )
                assert not batch["image_masks/camera_main_rgb_0"][rows].any()
                assert not batch["tactile/GelSightMini_image_224_224_3"][rows].any()
    assert batch["tactile/XelaUSkin_matrix_4_4_3"].shape == (4, 1, 10, 4, 4, 3)
    assert batch["tactile/GelSightMini_image_224_224_3"].shape == (4, 1, 2, 224, 224, 3)
    state = it.get_state()
    nxt = next(it)
    it.set_state(state)
    np.testing.assert_array_equal(next(it)["data_index"], nxt["data_index"])
    stats = it.norm_stats()
    assert set(stats) == {"ToyGripper", "ToyBimanualDex"} and json.dumps(stats)


def test_threaded_read_ahead_gives_the_same_batches(light_sources):
    plain = DomainBatchIterator(light_sources, batch_size=2, seed=9, local_devices=2)
    threaded = DomainBatchIterator(
        light_sources, batch_size=2, seed=9, local_devices=2, num_threads=2, prefetch=2
    )
    for _ in range(3):
        a, b = next(plain), next(threaded)
        assert [x["data_index"].tolist() for x in a] == [x["data_index"].tolist() for x in b]
        np.testing.assert_array_equal(a[0]["actions"], b[0]["actions"])
    assert threaded.get_state() == plain.get_state()


def test_on_device_tactile_batch_gives_the_host_observation(toy_config):
    """The trainer batch with uint8 image tactile + affine feeds the model the host-normalised values."""
    import dataclasses

    import jax

    from ftp1_jax.embodiment.schema import TactileSensor
    from ftp1_jax.models.config import get_model_config
    from ftp1_jax.models.observation import observation_from_batch
    from ftp1_jax.training.data_iface import BatchLayout

    layout = BatchLayout(
        num_devices=2, num_local_devices=2, local_batch_size=2, process_index=0, process_count=1, seed=4
    )
    dev_config = dataclasses.replace(toy_config, tactile_images_on_device=True)
    host_it = make_train_iterator(dataclasses.replace(toy_config, tactile_images_on_device=False), layout)
    dev_it = make_train_iterator(dev_config, layout)
    cfg = get_model_config("ftp1_debug").replace(
        tactile_sensors=(
            TactileSensor("GelSightMini", "image", (224, 224, 3)),
            TactileSensor("ATI-Mini45", "state", (6,)),
            TactileSensor("XelaUSkin", "matrix", (4, 4, 3)),
        )
    )
    key = "GelSightMini_image_224_224_3"
    to_obs = jax.jit(lambda b: observation_from_batch(b, cfg)[0].tactile)
    numeric = lambda b: {k: v for k, v in b.items() if np.asarray(v).dtype.kind in "biuf"}  # noqa: E731
    checked_gripper = False
    for _ in range(4):
        host, dev = next(host_it), next(dev_it)
        np.testing.assert_array_equal(host["data_index"], dev["data_index"])
        assert dev[f"tactile/{key}"].dtype == np.uint8 and host[f"tactile/{key}"].dtype == np.float32
        extras = {
            "tokenized_prompt": np.zeros((4, 8), np.int32),
            "tokenized_prompt_mask": np.ones((4, 8), bool),
        }
        got = to_obs({**numeric(dev), **extras})
        want = to_obs({**numeric(host), **extras})
        for k in want:
            np.testing.assert_allclose(np.asarray(got[k].values), np.asarray(want[k].values), atol=1e-5)
            np.testing.assert_array_equal(np.asarray(got[k].areas), np.asarray(want[k].areas))
        rows = np.asarray(host[f"tactile_present/{key}"])
        if rows.any():
            checked_gripper = True
            assert np.abs(np.asarray(want[key].values)[rows]).max() > 0.1  # real normalised images compared
    assert checked_gripper


def _all_arrays(batches: list[dict]) -> list[dict[str, np.ndarray]]:
    return [{k: np.asarray(v) for k, v in b.items()} for b in batches]


def test_worker_processes_give_the_same_batches_and_resume(light_sources):
    """num_workers > 0 builds the batches in Grain worker processes: every array of every batch equals the in-process
    iterator's, across an epoch's end, after a restored state and after close()."""
    plain = DomainBatchIterator(light_sources, batch_size=2, seed=9, local_devices=2)
    pooled = DomainBatchIterator(
        light_sources, batch_size=2, seed=9, local_devices=2, num_workers=2, prefetch=1
    )
    start = dict(plain.get_state(), step=plain.steps_per_epoch - 2)  # the replay crosses into epoch 1
    plain.set_state(start)
    pooled.set_state(start)
    for _ in range(4):
        a, b = _all_arrays(next(plain)), _all_arrays(next(pooled))
        assert [sorted(x) for x in a] == [sorted(x) for x in b]
        for x, y in zip(a, b, strict=True):
            for k in x:
                np.testing.assert_array_equal(x[k], y[k], err_msg=k)
    assert pooled.get_state() == plain.get_state() and pooled.get_state()["epoch"] == 1
    pooled.close()  # the workers stop; the next batch starts new ones where the iterator stood
    a, b = next(plain)[0], next(pooled)[0]
    np.testing.assert_array_equal(a["data_index"], b["data_index"])
    np.testing.assert_array_equal(a["actions"], b["actions"])
    pooled.close()
    with pytest.raises(ValueError, match="num_workers"):
        DomainBatchIterator(light_sources, batch_size=2, seed=9, num_workers=-1)
