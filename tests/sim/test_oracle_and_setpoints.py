"""Observation -> action plumbing, independent of learning.

- The recorded state is the controller's set-point and a successful demonstration carries a tail past its
  success step, so replaying the recorded set-points (FTP-1's "actions are future states", row 0 dropped)
  reproduces the expert's episode exactly.
- The oracle (``sim.oracle.OraclePolicy``) serves the training pipeline's own chunks through a ``Policy``'s
  input and output transforms; it must succeed wherever the expert did, and its state check must agree with
  the pipeline to float32 rounding.
- Training and serving see the same observation: a trained toy policy's episode in process and through
  ``scripts/serve_policy.py`` + the websocket client takes the same actions.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.config import DomainConfig
from ftp1_jax.data.norm_stats import compute_norm_stats
from ftp1_jax.data.pipeline import load_stats_for
from ftp1_jax.data.sample import SampleSpec
from ftp1_jax.data.source import DomainSource
from ftp1_jax.data.zarr_io import ZarrEpisodeReader
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models.batch import make_tokenizer
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.loading import model_from_params
from ftp1_jax.models.loading import random_params
from ftp1_jax.policies.policy import Policy
from ftp1_jax.sim import api
from ftp1_jax.sim import oracle
from ftp1_jax.sim import rollout
from ftp1_jax.sim import tactile
from ftp1_jax.sim import tasks
from ftp1_jax.sim import train_eval

B = 4
TASK = "lift_can"
H = 16
# The gel pads as the model sees them: rendered at 16 px (``tactile_size``), resized to 32 px.
PAD = (32, 32)


@pytest.fixture(scope="module")
def sim():
    return api.make_env(tactile.SENSOR_NAMES, tactile_size=16, camera_size=32)


@pytest.fixture(scope="module")
def demos(sim, tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    summary = api.generate(TASK, tactile.SENSOR_NAMES, episodes=B, out_dir=out, seed=0, batch_size=B, sim=sim)
    assert summary["expert_success_rate"] == 1.0  # so episode e is seed e
    return out


class Replay:
    """Replays the zarr's recorded set-points as FTP-1 chunks (rows t..t+H-1 relative to row t)."""

    chunk_starts_at_present = True
    needs_images = False

    def __init__(self, reader: ZarrEpisodeReader, replan_every: int):
        self.eps = []
        for e in range(reader.num_episodes):
            n = reader.episode_length(e)
            self.eps.append(
                (
                    reader.read("right_arm_joints", e, slice(0, n)).astype(np.float64),
                    reader.read("right_hand_joints", e, slice(0, n))[:, 0].astype(np.float64),
                )
            )
        self.replan_every, self.t = replan_every, {}

    def reset(self, i: int) -> None:
        self.t[i] = 0

    def infer(self, obs: dict) -> dict:
        i = obs["env_index"]
        wrist, grip = self.eps[i]
        t = min(self.t[i], len(wrist) - 1)
        self.t[i] += self.replan_every
        np.testing.assert_allclose(obs["state"][rollout.ARM_JOINT_DIMS], wrist[t], atol=1e-6)
        rows = np.minimum(np.arange(t, t + H), len(wrist) - 1)
        a = np.zeros((H, 120))
        a[:, rollout.WRIST_DIMS] = wrist[rows] - wrist[t]
        a[:, rollout.GRIPPER_DIM] = grip[rows]
        return {"actions": a}


def test_demonstrations_record_setpoints_and_a_tail(sim, demos):
    """State = the commanded set-point: during the squeeze the commanded opening is tighter than the
    measured one (the gap is the grip force), and the recording goes on past the success step."""
    r = ZarrEpisodeReader(demos / f"{TASK}.zarr")
    res = rollout.run_batch(sim, rollout.ExpertPolicy(TASK), tasks.get_task(TASK), list(range(B)))
    for e in range(B):
        n = r.episode_length(e)
        assert n == res[e].length + api.TAIL_STEPS
        grip = r.read("right_hand_joints", e, slice(0, n))[:, 0]
        assert grip[0] == pytest.approx(0.09)  # the initial set-point: fully open
        assert grip[-1] < 0.06 - 2 * 8.0 / 3000 + 1e-3  # squeezing below the can width (<= 6 cm) by >= 5 mm


@pytest.mark.parametrize("replan_every", [1, 8])
def test_replaying_recorded_setpoints_reproduces_the_expert(sim, demos, replan_every):
    r = ZarrEpisodeReader(demos / f"{TASK}.zarr")
    expert = rollout.run_batch(sim, rollout.ExpertPolicy(TASK), tasks.get_task(TASK), list(range(B)))
    replay = rollout.run_batch(
        sim, Replay(r, replan_every), tasks.get_task(TASK), list(range(B)), replan_every=replan_every
    )
    assert [x.success for x in replay] == [True] * B
    assert [x.length for x in replay] == [x.length for x in expert]


def _toy_cfg():
    """A tiny FTP-1 with an encoder for every sim sensor (the observations carry all five). The gel pads are
    rendered at 16 px and resized to 32 px for the model (4 T3 tokens a pad: the resize is exercised without
    the 196 tokens a pad of FTP-1's 224 px, which made this file the suite's slowest)."""
    sensors = tuple(
        TactileSensor(n, tactile.sensor_type(n), tuple(s))
        for n, s in (
            ("SimGelSight", (*PAD, 3)),
            ("SimOptical2", (*PAD, 3)),
            ("SimTaxel4x4x3", (4, 4, 3)),
            ("SimTaxel12x32", (12, 32)),
            ("SimWristFT", (6,)),
        )
    )
    return get_model_config("ftp1_debug").replace(
        tactile_sensors=sensors,
        image_keys=("camera_main_rgb_0", "right_wrist_camera_rgb_0"),
        image_size=32,
        action_horizon=H,
        max_token_len=48,
    )


def _toy_policy(data_cfg: DataConfig, stats) -> Policy:
    """A ``Policy`` of the toy model for the oracle, which uses only its transforms: the weights are numpy
    draws (``random_params``), which skips compiling the model's initialisers."""
    cfg = _toy_cfg()
    return Policy(
        model_from_params(cfg, random_params(cfg, seed=0)),
        stats,
        domain=data_cfg.domains[0].name,
        robot="sim",
        tokenizer=make_tokenizer(cfg),
        image_size=(32, 32),
    )


def test_oracle_through_the_policy_transforms_succeeds(sim, demos, tmp_path):
    domain = DomainConfig(name=f"Sim_{TASK}", path=str(demos))
    data_cfg = DataConfig(domains=(domain,), action_horizon=H, image_size=(32, 32), tactile_image_size=PAD)
    data_cfg = dataclasses.replace(data_cfg, norm_stats_dir=str(tmp_path))
    compute_norm_stats(data_cfg, tmp_path)
    stats = load_stats_for(data_cfg, data_cfg.domains)[domain.name]
    policy = _toy_policy(data_cfg, stats)
    spec = SampleSpec(action_horizon=H, image_size=(32, 32), tactile_image_size=PAD)
    source = DomainSource(domain, spec, stats, load_images=False)
    orc = oracle.OraclePolicy(policy, source, replan_every=8)
    res = api.evaluate(orc, TASK, tactile.SENSOR_NAMES, episodes=B, seed=0, batch_size=B, sim=sim, image_size=32,
                       tactile_size=16)  # fmt: skip
    assert res["successes"] == B, res["failure_reasons"]


def test_oracle_names_a_state_the_pipeline_did_not_train_on(sim, demos, tmp_path):
    domain = DomainConfig(name=f"Sim_{TASK}", path=str(demos))
    data_cfg = DataConfig(
        domains=(domain,),
        action_horizon=H,
        image_size=(32, 32),
        tactile_image_size=PAD,
        norm_stats_dir=str(tmp_path),
    )
    compute_norm_stats(data_cfg, tmp_path)
    stats = load_stats_for(data_cfg, data_cfg.domains)[domain.name]
    source = DomainSource(
        domain,
        SampleSpec(action_horizon=H, image_size=(32, 32), tactile_image_size=PAD),
        stats,
        load_images=False,
    )
    orc = oracle.OraclePolicy(_toy_policy(data_cfg, stats), source, replan_every=8)
    with pytest.raises(ValueError, match="no recorded episode starts at this state"):
        api.evaluate(orc, TASK, tactile.SENSOR_NAMES, episodes=1, seed=500, batch_size=B, sim=sim, image_size=32,
                     tactile_size=16)  # fmt: skip


@pytest.fixture(scope="module")
def trained_run(demos, tmp_path_factory):
    """A toy FTP-1 trained for 2 steps on the demos, evaluating itself in the simulator after each step.

    What this file tests is the evaluation and serving of a run, not learning, so the run is cheap to compile:
    it starts from numpy-drawn weights (``random_params``, as the oracle's policy; the modules' jitted
    initialisers cost ~20 s of compile on a CPU) and trains only the action head (``init.trainable``: the
    backward pass, and the step's compile, shrink to about a quarter; the export is the EMA of the head
    joined with the frozen rest)."""
    from ftp1_jax.training import train
    from ftp1_jax.training.config import get_config

    tmp_path = tmp_path_factory.mktemp("trained")
    cfg = get_config(
        "ftp1_toy_sim",
        {
            "checkpoint_dir": str(tmp_path / "run"),
            "num_train_steps": "2",
            "schedule.warmup_steps": "1",
            "batch_size": "8",
            "init.trainable": "^action_out_proj/",
            "eval.every": "1",
            "eval.episodes": "2",
            # one env at a time, as the served rollout below runs: its sensing, camera and sampling programs
            # are then these, read back from the compilation cache instead of compiled again
            "eval.batch_size": "1",
            "eval.image_size": "32",
            "eval.tactile_size": "16",
            "eval.sensor": ",".join(tactile.SENSOR_NAMES),
            "logging.progress_bar": "false",
        },
    )
    domain = DomainConfig(name=f"Sim_{TASK}", path=str(demos))
    data_cfg = dataclasses.replace(
        cfg.data, domains=(domain,), norm_stats_dir=str(tmp_path / "stats"), image_size=(32, 32),
        tactile_image_size=PAD,
    )  # fmt: skip
    compute_norm_stats(data_cfg, tmp_path / "stats")
    model_cfg = _toy_cfg()
    params = random_params(model_cfg, seed=0)
    cfg = dataclasses.replace(cfg, data=data_cfg, model=model_cfg)
    result = train.main(
        cfg,
        model_factory=lambda rngs: model_from_params(model_cfg, params),
        evaluator_factory=train_eval.SimEvaluator,
    )
    return result, tmp_path / "run"


def test_training_writes_the_learning_curve(trained_run):
    """``eval.every`` evaluates the run's own export in the simulator and logs success rates."""
    import json

    result, run = trained_run
    assert [e["step"] for e in result["evals"]] == [1, 2]
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    evals = [x for x in lines if "eval" in x]
    assert evals == [json.loads(json.dumps(e)) for e in result["evals"]]
    for e in evals:
        r = e["eval"][TASK]
        assert r["episodes"] == 2 and r["success_rate"] == r["successes"] / 2
        assert sum(r["failure_reasons"].values()) == 2 - r["successes"]
    events = list((run / "tensorboard").glob("events.out.tfevents.*"))
    assert events and b"eval/lift_can/success_rate" in events[0].read_bytes()


def _load(path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(path.stem + "_under_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_served_rollout_takes_the_in_process_actions(sim, trained_run):
    """One closed-loop episode of the trained toy policy, in process (``sim.load_checkpoint_policy``, what
    ``eval_sim.py`` runs) and through ``scripts/serve_policy.py`` with the websocket client (the adapter of
    ``examples/sim_client.py``): both run the same transforms from the same seed, so every executed set-point,
    camera frame and tactile reading of the two rollouts is identical."""
    import pathlib

    from ftp1_jax.serving.client import WebsocketClientPolicy
    from ftp1_jax.serving.server import ServerThread
    from ftp1_jax.serving.server import WebsocketPolicyServer

    root = pathlib.Path(__file__).resolve().parents[2]
    serve, example = _load(root / "scripts" / "serve_policy.py"), _load(root / "examples" / "sim_client.py")
    export = trained_run[1] / "export"
    task = tasks.get_task(TASK)
    seeds = [123]

    in_process = api.load_checkpoint_policy(export, TASK, tactile.SENSOR_NAMES)
    local = rollout.run_batch(sim, in_process, task, seeds, record=True, replan_every=4, horizon=40)[0]

    args = serve.parse_args(
        ["--checkpoint", str(export), "--domain", f"Sim_{TASK}", "--robot", "sim", "--port", "0"]
    )
    with (
        ServerThread(WebsocketPolicyServer(serve.build_policy(args), "127.0.0.1", 0)) as running,
        WebsocketClientPolicy("127.0.0.1", running.port, connect_timeout=10.0) as client,
    ):
        served_policy = example.ServedPolicy(client)
        assert served_policy.chunk_starts_at_present is True and served_policy.needs_images is True
        served = rollout.run_batch(sim, served_policy, task, seeds, record=True, replan_every=4, horizon=40)[
            0
        ]

    assert (served.success, served.reason, served.length) == (local.success, local.reason, local.length)
    assert local.frames.keys() == served.frames.keys() and len(local.frames["state"]) > 8
    moved = np.abs(np.diff(local.frames["state"][:, rollout.ARM_JOINT_DIMS], axis=0)).max()
    assert moved > 1e-4  # the policy's actions moved the wrist: the comparison is not between two idle arms
    for k in local.frames:
        np.testing.assert_array_equal(served.frames[k], local.frames[k], err_msg=k)
