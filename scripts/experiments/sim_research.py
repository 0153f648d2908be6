#!/usr/bin/env python
"""FTP-1's two experiments at simulator scale: generate, train, evaluate, one JSON per run.

    python scripts/experiments/sim_research.py --plan                      # runs, what is done, the cost
    python scripts/experiments/sim_research.py run [--only exp1_*,pre_*] [--budget-s 540] [--jobs 10]
    python scripts/experiments/sim_report.py                               # the tables and plots of the JSONs

The study is data (``configs/experiments/sim_research.toml``): datasets of scripted-expert demonstrations,
baselines (expert, expert without touch, random) and runs (a named training config on a dataset, some seeds,
optionally started from a pretraining run's export). ``run`` does everything a bare machine needs, in one call:

1. it generates the datasets the selected runs need (``shard_episodes`` demonstrations a process, every shard its
   own seed range and ``*.zarr`` store of the task's domain folder) and their normalisation statistics;
2. it trains the runs, ``--jobs`` processes at a time on the one accelerator (the sim-sized models are
   launch-bound, so concurrent processes fill the GPU that one leaves idle), a run waiting for the pretraining
   run it starts from;
3. it evaluates each export closed loop on the evaluation seeds (C MuJoCo physics on a CPU core per process,
   cameras and tactile in JAX on the accelerator) and writes ``<results>/<run>__seed<s>.json``: the device, the
   wall time of every phase, the config hash, the seeds, the loss, and per task the successes with 95 %
   intervals and failure reasons.

Runs whose JSON is already in ``--results`` are skipped, so the study advances across calls and sessions. A
pretraining run also packs its export as ``<exports>/<run>.tar``; later calls that start from it unpack it from
``--exports`` (or rerun it when it is absent). ``--budget-s`` stops launching work that cannot finish and ends
the rest at the deadline, keeping every JSON written so far.
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import hashlib
import json
import logging
import os
import pathlib
import signal
import subprocess
import sys
import tarfile
import time
import tomllib
from typing import Any

REPO = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_SPEC = REPO / "configs" / "experiments" / "sim_research.toml"
DEFAULT_RESULTS = REPO / "results" / "sim_research"
SHARD_SEED_STRIDE = 10_000
STATS_DONE_GLOB = "share_norm_stats_*.json"  # compute_norm_stats writes it last
log = logging.getLogger("sim_research")


# --- the study as data -------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Dataset:
    """Expert demonstrations: ``episodes`` per task with ``sensor``, seeds from ``seed`` (shard k: + 10,000 k)."""

    name: str
    tasks: tuple[str, ...]
    sensor: str
    episodes: int
    seed: int


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run: ``config`` on ``dataset`` with ``seed``; ``init`` names the run whose export starts it."""

    name: str
    config: str
    dataset: str
    seed: int
    init: str = ""
    init_missing: tuple[str, ...] = ()
    init_reinit: tuple[str, ...] = ()
    evaluate: bool = True
    overrides: tuple[
        tuple[str, str], ...
    ] = ()  # training config overrides of this run (the CLI's --set wins)
    eval_episodes: int = 0  # 0: the study's common eval_episodes

    @property
    def id(self) -> str:
        return f"{self.name}__seed{self.seed}"


@dataclasses.dataclass(frozen=True)
class Baseline:
    """A scripted or random policy evaluated on the evaluation seeds of ``tasks``."""

    name: str
    policy: str
    tasks: tuple[str, ...]
    sensor: str
    episodes: int

    @property
    def id(self) -> str:
        return f"baseline_{self.name}_{self.policy}"


@dataclasses.dataclass(frozen=True)
class Study:
    common: dict[str, Any]
    datasets: dict[str, Dataset]
    runs: dict[str, Run]  # by id
    baselines: dict[str, Baseline]  # by id


def _fail(where: str, msg: str) -> None:
    raise SystemExit(f"{where}: {msg}")


def load_study(path: pathlib.Path) -> Study:
    """Parse the study file; every reference (dataset, init run, task) is checked here, naming the entry."""
    from ftp1_jax import sim

    raw = tomllib.loads(path.read_text())
    common = {
        "image_size": 32,
        "tactile_size": 32,
        "eval_seed": 1_000_000,
        "eval_episodes": 50,
        "eval_batch": 50,
        "shard_episodes": 50,
        **raw.get("common", {}),
    }
    datasets = {}
    for name, d in raw.get("datasets", {}).items():
        bad = [t for t in d.get("tasks", []) if t not in sim.TASK_NAMES]
        if bad or not d.get("tasks"):
            _fail(
                f"{path} [datasets.{name}]",
                f"tasks must be sim tasks {list(sim.TASK_NAMES)}, found {bad or []}",
            )
        datasets[name] = Dataset(name, tuple(d["tasks"]), d["sensor"], int(d["episodes"]), int(d["seed"]))
    runs = {}
    for name, r in raw.get("runs", {}).items():
        where = f"{path} [runs.{name}]"
        if r.get("dataset") not in datasets:
            _fail(where, f"dataset {r.get('dataset')!r} is not one of {sorted(datasets)}")
        if r.get("init") and r["init"] not in raw.get("runs", {}):
            _fail(where, f"init {r['init']!r} is not a run of the study ({sorted(raw.get('runs', {}))})")
        for seed in r.get("seeds", [0]):
            run = Run(
                name,
                r["config"],
                r["dataset"],
                int(seed),
                r.get("init", ""),
                tuple(r.get("init_missing", ())),
                tuple(r.get("init_reinit", ())),
                bool(r.get("evaluate", True)),
                tuple((str(k), str(v)) for k, v in r.get("set", {}).items()),
                int(r.get("eval_episodes", 0)),
            )
            runs[run.id] = run
    baselines = {}
    for name, b in raw.get("baselines", {}).items():
        for policy in b["policies"]:
            base = Baseline(name, policy, tuple(b["tasks"]), b["sensor"], int(b["episodes"]))
            baselines[base.id] = base
    return Study(common, datasets, runs, baselines)


def init_run(study: Study, run: Run) -> Run | None:
    """The run whose export starts ``run`` (its seed 0), or None."""
    return study.runs[f"{run.init}__seed0"] if run.init else None


def select(study: Study, patterns: list[str]) -> list[str]:
    """Run and baseline ids matching any of the glob patterns (a run's name or id; default: all)."""
    ids = list(study.baselines) + list(study.runs)
    if not patterns:
        return ids
    out = []
    for i in ids:
        name = study.runs[i].name if i in study.runs else i
        if any(fnmatch.fnmatch(name, p) or fnmatch.fnmatch(i, p) for p in patterns):
            out.append(i)
    if not out:
        _fail("--only", f"{patterns} match no run or baseline; known: {ids}")
    return out


# --- costs ---------------------------------------------------------------------------------------------------------
def estimate_minutes(study: Study, run_ids: list[str], measured: list[dict]) -> dict[str, float]:
    """Device minutes per run from the measured JSONs of the same config (train) and task count (eval); runs
    with no measurement of their config get the mean of all measured ones. Unmeasured studies return {}."""
    per_cfg: dict[str, list[float]] = {}
    eval_per_task: list[float] = []
    for m in measured:
        if "train_seconds" in m:
            per_cfg.setdefault(m["config"], []).append(m["train_seconds"] / max(m["steps"], 1))
        if m.get("eval_seconds") and m.get("tasks"):
            eval_per_task.append(m["eval_seconds"] / len(m["tasks"]))
    if not per_cfg:
        return {}
    every = [v for vs in per_cfg.values() for v in vs]
    step_s = {c: sum(v) / len(v) for c, v in per_cfg.items()}
    task_s = sum(eval_per_task) / len(eval_per_task) if eval_per_task else 0.0
    out = {}
    for i in run_ids:
        if i not in study.runs:
            continue
        r = study.runs[i]
        steps = run_steps(r, dict(r.overrides))
        s = step_s.get(r.config, sum(every) / len(every)) * steps
        if r.evaluate:
            s += task_s * len(study.datasets[r.dataset].tasks)
        out[i] = s / 60
    return out


def run_steps(run: Run, overrides: dict[str, str] | None = None) -> int:
    from ftp1_jax.training.config import get_config

    return get_config(run.config, overrides or {}).num_train_steps


def is_done(results: pathlib.Path, run_id: str) -> bool:
    """A run is done when its JSON is there and complete (a run stopped at a train deadline is redone)."""
    path = results / f"{run_id}.json"
    return path.exists() and json.loads(path.read_text()).get("complete", True)


def plan(study: Study, results: pathlib.Path, patterns: list[str]) -> list[dict]:
    """One row per selected run/baseline: done or not, and the estimated device minutes of a sequential run."""
    measured = [json.loads(p.read_text()) for p in sorted(results.glob("*.json"))]
    ids = select(study, patterns)
    est = estimate_minutes(study, ids, measured)
    rows = []
    for i in ids:
        done = is_done(results, i)
        row = {"id": i, "done": done, "partial": (results / f"{i}.json").exists() and not done}
        if i in study.runs:
            r = study.runs[i]
            row.update(config=r.config, dataset=r.dataset, init=r.init or "-", minutes=est.get(i))
        rows.append(row)
    return rows


# --- jobs (each a subprocess of this script) -----------------------------------------------------------------------
def _device_line() -> str:
    import jax

    d = jax.devices()[0]
    return f"{jax.default_backend()}:{getattr(d, 'device_kind', d.platform)} x{jax.device_count()}"


def _git_commit(repo: pathlib.Path = REPO) -> str:
    """The commit of the checkout at ``repo``, with ``-dirty`` when tracked files differ from it (a copied working tree, as the
    accelerator machine's, keeps an older ``.git``: its HEAD alone would name code that did not run)."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(repo), *args], capture_output=True, text=True, check=True
        ).stdout.strip()

    try:
        head = git("rev-parse", "HEAD")
        return head + ("-dirty" if git("status", "--porcelain", "--untracked-files=no") else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def job_generate(a: dict) -> dict:
    """One shard: ``a["episodes"]`` demonstrations of ``a["task"]`` into ``a["out"]/<store>``."""
    from ftp1_jax import sim
    from ftp1_jax.sim import api

    env = api.make_env(
        api.parse_sensors(a["sensor"]), a["tactile_size"], a["image_size"], backend=a["backend"]
    )
    out = pathlib.Path(a["out"])
    partial = out / f".partial_{a['store']}"  # not *.zarr: a domain never reads an unfinished shard
    summary = sim.generate(
        a["task"],
        a["sensor"],
        episodes=a["episodes"],
        out_dir=partial,
        seed=a["seed"],
        image_size=a["image_size"],
        tactile_size=a["tactile_size"],
        batch_size=a["batch"],
        sim=env,
        store_name=a["store"],
    )
    os.replace(partial / a["store"], out / a["store"])
    partial.rmdir()
    return summary


def _domains(dataset_root: pathlib.Path, tasks) -> tuple:
    from ftp1_jax.data.config import DomainConfig

    return tuple(DomainConfig(name=f"Sim_{t}", path=str((dataset_root / t).resolve())) for t in tasks)


def job_stats(a: dict) -> dict:
    """Normalisation statistics of a generated dataset (one norm domain per task)."""
    import dataclasses as dc

    from ftp1_jax.data.norm_stats import compute_norm_stats
    from ftp1_jax.training.config import get_config

    cfg = get_config(a["config"], {})
    data_cfg = dc.replace(cfg.data, domains=_domains(pathlib.Path(a["root"]), a["tasks"]))
    compute_norm_stats(data_cfg, a["out"])
    return {"stats": a["out"]}


def _evaluate(export, tasks, sensor, common, backend, policy_name, video_prefix="") -> tuple[dict, float]:
    """Closed-loop success per task; with ``video_prefix``, the first episode of each task is also saved as
    ``<video_prefix>_<task>.mp4`` (cameras beside the tactile images)."""
    from ftp1_jax import sim
    from ftp1_jax.sim import api

    sensors = api.parse_sensors(sensor)
    env = api.make_env(sensors, common["tactile_size"], common["image_size"], backend=backend)
    t0 = time.time()
    out = {}
    for task in tasks:
        policy = sim.load_checkpoint_policy(export, task, sensors) if export else policy_name
        recorder = None
        if video_prefix:  # PyAV and imagecodecs are needed only here
            from ftp1_jax.sim import video

            recorder = video.FrameVideo(sensors)
        res = api.evaluate(
            policy,
            task,
            sensors,
            episodes=common["eval_episodes"],
            seed=common["eval_seed"],
            image_size=common["image_size"],
            tactile_size=common["tactile_size"],
            batch_size=min(common["eval_batch"], common["eval_episodes"]),
            sim=env,
            policy_name=policy_name,
            frame_hook=recorder,
        )
        out[task] = {
            k: res[k]
            for k in ("successes", "episodes", "success_rate", "ci95", "failure_reasons", "mean_length")
        }
        if recorder is not None:
            out[task]["video"] = pathlib.Path(recorder.save(f"{video_prefix}_{task}.mp4")).name
        log.info("%s %s: %d/%d", policy_name, task, res["successes"], res["episodes"])
    return out, time.time() - t0


def _mean_rate(per_task: dict) -> float:
    return sum(v["success_rate"] for v in per_task.values()) / max(len(per_task), 1)


def job_train(a: dict) -> dict:
    """Train one run, evaluate its export, write its JSON (and pack its export when asked)."""
    import dataclasses as dc

    from ftp1_jax.training import train
    from ftp1_jax.training.config import config_to_dict
    from ftp1_jax.training.config import get_config

    t_start = time.time()
    overrides = {
        "checkpoint_dir": a["run_dir"],
        "overwrite": "true",
        "seed": str(a["seed"]),
        "data.seed": str(a["seed"]),
        "eval.every": "0",  # the driver evaluates the export itself, after training
        **a["overrides"],
    }
    if a.get("init_export"):
        overrides["init.ftp1_checkpoint"] = a["init_export"]
    cfg = get_config(a["config"], overrides)
    init = dc.replace(
        cfg.init,
        allow_missing=tuple(a["init_missing"]) or cfg.init.allow_missing,
        reinit=tuple(a["init_reinit"]) or cfg.init.reinit,
    )
    data_cfg = dc.replace(
        cfg.data, domains=_domains(pathlib.Path(a["data_root"]), a["tasks"]), norm_stats_dir=a["stats"]
    )
    cfg = dc.replace(cfg, data=data_cfg, init=init)
    config_hash = hashlib.sha256(
        json.dumps(config_to_dict(cfg), sort_keys=True, default=str).encode()
    ).hexdigest()
    t0 = time.time()
    stopped = _train_until_signalled(lambda: train.main(cfg))
    train_s = time.time() - t0
    run_dir = pathlib.Path(cfg.run_dir)
    if stopped is not None:
        records = stopped["records"]
        export, steps = pathlib.Path(stopped["run_dir"]) / "export", stopped["final_step"]
    else:  # ended at the train deadline: evaluate the newest committed checkpoint (its EMA weights)
        from ftp1_jax.training.checkpoints import committed_steps

        done_steps = committed_steps(run_dir / "checkpoints")
        if not done_steps:
            raise SystemExit(f"{a['id']}: stopped at the train deadline before its first checkpoint")
        steps = max(done_steps)
        export = run_dir
        records = _metrics_records(run_dir / "metrics.jsonl")
    out = {
        "id": a["id"],
        "run": a["name"],
        "config": a["config"],
        "config_hash": config_hash[:16],
        "seed": a["seed"],
        "dataset": a["dataset"],
        "init": a.get("init", ""),
        "steps": steps,
        "planned_steps": cfg.num_train_steps,
        "complete": steps == cfg.num_train_steps,
        "batch_size": cfg.batch_size,
        "loss_first": records[0]["loss"] if records else None,
        "loss_final": records[-1]["loss"] if records else None,
        "loss_curve": [[r["step"], round(float(r["loss"]), 5)] for r in records],
        "train_seconds": round(train_s, 1),
        "device": _device_line(),
        "concurrent_jobs": a["jobs"],
        "commit": a["commit"],
    }
    if a.get("pack_to") and out["complete"]:
        pack = pathlib.Path(a["pack_to"])
        pack.parent.mkdir(parents=True, exist_ok=True)
        with tarfile.open(pack.with_suffix(".tmp"), "w") as tar:
            tar.add(export, arcname="export")
        os.replace(pack.with_suffix(".tmp"), pack)
        out["export_tar"] = pack.name
    if a["evaluate"]:
        per_task, eval_s = _evaluate(
            export, a["tasks"], a["sensor"], a["common"], a["backend"], "trained", a.get("video_prefix", "")
        )
        out.update(
            tasks=per_task,
            mean_success_rate=round(_mean_rate(per_task), 4),
            eval_seconds=round(eval_s, 1),
            eval_seed=a["common"]["eval_seed"],
        )
    out["wall_seconds"] = round(time.time() - t_start, 1)
    return out


class TrainDeadline(Exception):
    """Raised in a train job by SIGUSR1: the driver's train deadline has come."""


def _train_until_signalled(train_fn):
    """Run ``train_fn()``; SIGUSR1 during it stops the training (returns None) instead of killing the job, so the
    job can still evaluate its newest checkpoint. Returns train_fn's result otherwise."""
    import signal

    def handler(signum, frame):
        raise TrainDeadline

    previous = signal.signal(signal.SIGUSR1, handler)
    try:
        return train_fn()
    except TrainDeadline:
        log.warning("train deadline: training stopped; evaluating the newest checkpoint")
        return None
    finally:
        signal.signal(signal.SIGUSR1, signal.SIG_IGN)  # a late signal during evaluation is ignored
        del previous


def _metrics_records(path: pathlib.Path) -> list[dict]:
    """The interval records (with a loss) of a run's metrics.jsonl."""
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if "loss" in r and "step" in r]


def job_baseline(a: dict) -> dict:
    per_task, eval_s = _evaluate(None, a["tasks"], a["sensor"], a["common"], a["backend"], a["policy"])
    return {
        "id": a["id"],
        "policy": a["policy"],
        "sensor": a["sensor"],
        "tasks": per_task,
        "mean_success_rate": round(_mean_rate(per_task), 4),
        "eval_seconds": round(eval_s, 1),
        "eval_seed": a["common"]["eval_seed"],
        "device": _device_line(),
        "commit": a["commit"],
    }


JOBS = {"generate": job_generate, "stats": job_stats, "train": job_train, "baseline": job_baseline}


def job_main(kind: str, spec_file: str) -> int:
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s [{kind}] %(message)s", datefmt="%H:%M:%S")
    for noisy in ("absl", "orbax", "jax"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    a = json.loads(pathlib.Path(spec_file).read_text())
    out = JOBS[kind](a)
    target = pathlib.Path(a["result"])
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(".tmp")
    tmp.write_text(json.dumps(out, indent=1, default=str) + "\n")
    os.replace(tmp, target)  # a JSON is whole or absent
    return 0


# --- the scheduler -------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Job:
    key: str
    kind: str
    args: dict
    deps: tuple[str, ...] = ()
    gpu: bool = True
    proc: subprocess.Popen | None = None
    started: float = 0.0
    ended: float = 0.0
    status: str = "waiting"  # waiting | running | done | failed | skipped


def build_jobs(study: Study, ids: list[str], a: argparse.Namespace) -> list[Job]:
    """The jobs behind the selected runs/baselines: datasets (shards, stats), pretraining dependencies, runs."""
    common = dict(study.common)
    if a.eval_episodes:
        common["eval_episodes"] = a.eval_episodes
    work, results, exports = a.work, a.results, a.exports
    overrides = dict(kv.split("=", 1) for kv in a.set)
    commit = _git_commit()
    jobs: dict[str, Job] = {}

    def dataset_jobs(name: str) -> str:
        ds = study.datasets[name]
        key = f"stats:{name}"
        if key in jobs:
            return key
        episodes = min(ds.episodes, a.episodes) if a.episodes else ds.episodes
        shard = min(common["shard_episodes"], episodes)
        shards = []
        for task in ds.tasks:
            n_shards = -(-episodes // shard)
            for k in range(n_shards):
                sk = f"gen:{name}:{task}:{k}"
                if (work / "data" / name / task / f"{task}_{k}.zarr").exists():
                    continue  # a finished shard (written whole, then renamed)
                jobs[sk] = Job(
                    sk,
                    "generate",
                    {
                        "task": task,
                        "sensor": ds.sensor,
                        "episodes": min(shard, episodes - k * shard),
                        "seed": ds.seed + SHARD_SEED_STRIDE * k,
                        "out": str(work / "data" / name / task),
                        "store": f"{task}_{k}.zarr",
                        "image_size": common["image_size"],
                        "tactile_size": common["tactile_size"],
                        "batch": min(a.gen_batch, shard),
                        "backend": a.backend,
                        "result": str(work / "jobs" / f"{sk.replace(':', '_')}.json"),
                    },
                )
                shards.append(sk)
        if not shards and any((work / "stats" / name).glob(STATS_DONE_GLOB)):
            jobs[key] = Job(key, "stats", {}, status="done")
            return key
        jobs[key] = Job(
            key,
            "stats",
            {
                "config": "ftp1_sim",
                "root": str(work / "data" / name),
                "tasks": list(ds.tasks),
                "out": str(work / "stats" / name),
                "result": str(work / "jobs" / f"stats_{name}.json"),
            },
            deps=tuple(shards),
            gpu=False,
        )
        return key

    def run_job(rid: str, needed_by_export: bool = False) -> str:
        key = f"train:{rid}"
        if key in jobs:
            if needed_by_export:
                jobs[key].args["pack_to"] = str(exports / f"{study.runs[rid].name}.tar")
            return key
        r = study.runs[rid]
        ds = study.datasets[r.dataset]
        deps = [dataset_jobs(r.dataset)]
        init_export = ""
        parent = init_run(study, r)
        if parent is not None:
            tar = exports / f"{parent.name}.tar"
            unpacked = work / "init" / parent.name / "export"
            init_export = str(unpacked)
            if tar.exists():
                deps.append(f"unpack:{parent.name}")
                jobs.setdefault(
                    f"unpack:{parent.name}",
                    Job(
                        f"unpack:{parent.name}",
                        "unpack",
                        {"tar": str(tar), "to": str(unpacked.parent)},
                        gpu=False,
                    ),
                )
            else:
                deps.append(run_job(parent.id, needed_by_export=True))
                init_export = str(work / "runs" / parent.id / "export")
        jobs[key] = Job(
            key,
            "train",
            {
                "id": rid,
                "name": r.name,
                "config": r.config,
                "dataset": r.dataset,
                "seed": r.seed,
                "init": r.init,
                "init_export": init_export,
                "init_missing": list(r.init_missing),
                "init_reinit": list(r.init_reinit),
                "evaluate": r.evaluate,
                "tasks": list(ds.tasks),
                "sensor": ds.sensor,
                "data_root": str(work / "data" / r.dataset),
                "stats": str(work / "stats" / r.dataset),
                "run_dir": str(work / "runs" / rid),
                "overrides": {**dict(r.overrides), **overrides},
                "common": {
                    **common,
                    "eval_episodes": a.eval_episodes or r.eval_episodes or common["eval_episodes"],
                },
                "backend": a.backend,
                "jobs": a.jobs,
                "commit": commit,
                "pack_to": str(exports / f"{r.name}.tar") if (needed_by_export or not r.evaluate) else "",
                "video_prefix": str(results / "videos" / rid)
                if any(fnmatch.fnmatch(rid, g) for g in a.videos)
                else "",
                "result": str(results / f"{rid}.json"),
            },
            deps=tuple(deps),
        )
        return key

    for i in ids:
        if is_done(results, i):
            continue
        if i in study.baselines:
            b = study.baselines[i]
            bc = dict(common, eval_episodes=a.eval_episodes or b.episodes)
            jobs[f"baseline:{i}"] = Job(
                f"baseline:{i}",
                "baseline",
                {
                    "id": i,
                    "policy": b.policy,
                    "tasks": list(b.tasks),
                    "sensor": b.sensor,
                    "common": bc,
                    "backend": a.backend,
                    "commit": commit,
                    "result": str(results / f"{i}.json"),
                },
            )
        else:
            run_job(i)
    return list(jobs.values())


def _child_env(job: Job, n_jobs: int) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"  # many processes share one accelerator
    env.setdefault("PYTHONUNBUFFERED", "1")
    if not job.gpu:
        env["JAX_PLATFORMS"] = "cpu"
    return env


def schedule(jobs: list[Job], a: argparse.Namespace) -> dict:
    """Run ``jobs`` respecting dependencies, at most ``a.jobs`` at once, within ``a.budget_s``. Returns a summary."""
    t0 = time.time()
    deadline = t0 + a.budget_s if a.budget_s else float("inf")
    train_deadline = deadline - a.eval_reserve_s  # running trainings are told to stop and evaluate
    told: set[str] = set()
    by_key = {j.key: j for j in jobs}
    logs = a.work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    (a.work / "jobs").mkdir(parents=True, exist_ok=True)

    def ready(j: Job) -> bool:
        return all(by_key[d].status == "done" for d in j.deps)

    def blocked(j: Job) -> bool:
        return any(by_key[d].status in ("failed", "skipped") for d in j.deps)

    while True:
        now = time.time()
        for j in jobs:
            if j.status == "running" and j.proc is not None and j.proc.poll() is not None:
                j.ended = now
                j.status = "done" if j.proc.returncode == 0 else "failed"
                log.info("%s %s after %.0f s", j.key, j.status, j.ended - j.started)
            if j.status == "waiting" and blocked(j):
                j.status = "skipped"
        running = [j for j in jobs if j.status == "running"]
        waiting = [j for j in jobs if j.status == "waiting"]
        if not running and not waiting:
            break
        if now > train_deadline:
            for j in running:
                if j.kind == "train" and j.key not in told:
                    j.proc.send_signal(signal.SIGUSR1)
                    told.add(j.key)
                    log.warning("%s told to stop training at the train deadline", j.key)
        if now > deadline:
            for j in running:
                j.proc.kill()
                j.status, j.ended = "failed", now
                log.warning("%s killed at the budget deadline", j.key)
            for j in waiting:
                j.status = "skipped"
            break
        slots = a.jobs - sum(1 for j in running if j.kind != "unpack")
        for j in waiting:
            if not ready(j):
                continue
            if j.kind == "unpack":
                with tarfile.open(j.args["tar"]) as tar:
                    tar.extractall(j.args["to"], filter="data")
                j.status, j.started, j.ended = "done", now, now
                continue
            if slots <= 0 or (j.kind == "train" and now > train_deadline):
                continue
            spec = a.work / "jobs" / f"{j.key.replace(':', '_').replace('/', '_')}.spec.json"
            spec.write_text(json.dumps(j.args, default=str))
            out = open(logs / f"{spec.stem}.log", "w")  # noqa: SIM115 (closed with the process)
            j.proc = subprocess.Popen(
                [sys.executable, __file__, "_job", j.kind, str(spec)],
                stdout=out,
                stderr=subprocess.STDOUT,
                env=_child_env(j, a.jobs),
            )
            j.status, j.started = "running", now
            slots -= 1
            log.info("start %s", j.key)
        time.sleep(0.5)
    phases: dict[str, float] = {}
    for j in jobs:
        if j.started and j.ended:
            phases[j.kind] = max(phases.get(j.kind, 0.0), j.ended - t0)
    return {
        "seconds": round(time.time() - t0, 1),
        "jobs": {j.key: {"status": j.status, "seconds": round(j.ended - j.started, 1)} for j in jobs},
        "phase_end_seconds": {k: round(v, 1) for k, v in phases.items()},
    }


# --- the command line ----------------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", nargs="?", default="plan", choices=["plan", "run"])
    p.add_argument("--plan", action="store_true", help="same as the plan command")
    p.add_argument("--spec", type=pathlib.Path, default=DEFAULT_SPEC)
    p.add_argument("--results", type=pathlib.Path, default=DEFAULT_RESULTS)
    p.add_argument(
        "--exports",
        type=pathlib.Path,
        default=None,
        help="packed pretraining exports (default: <results>/exports)",
    )
    p.add_argument("--work", type=pathlib.Path, default=pathlib.Path("runs/sim_research/work"))
    p.add_argument("--only", default="", help="comma-separated globs of run names/ids and baseline ids")
    p.add_argument("--jobs", type=int, default=8, help="processes at once (they share the accelerator)")
    p.add_argument("--budget-s", type=float, default=0.0, help="stop at this many seconds (0: no limit)")
    p.add_argument(
        "--eval-reserve-s",
        type=float,
        default=150.0,
        help="seconds before --budget-s at which running trainings stop and evaluate their newest checkpoint",
    )
    p.add_argument(
        "--backend", default="mujoco", choices=["auto", "mujoco", "mjx"], help="sim physics backend"
    )
    p.add_argument("--gen-batch", type=int, default=50, help="environments per generation batch")
    p.add_argument("--episodes", type=int, default=0, help="cap on demonstrations per task (0: the study's)")
    p.add_argument(
        "--eval-episodes", type=int, default=0, help="evaluation episodes per task (0: the study's)"
    )
    p.add_argument(
        "--set", action="append", default=[], help="training config override KEY=VALUE for every run"
    )
    p.add_argument(
        "--videos",
        action="append",
        default=[],
        help="run-id glob whose evaluation also saves the first episode of each task as an MP4 (repeatable)",
    )
    p.add_argument("--summary", type=pathlib.Path, default=None, help="write the schedule summary JSON here")
    a = p.parse_args(argv)
    a.exports = a.exports or a.results / "exports"
    for kv in a.set:
        if "=" not in kv:
            p.error(f"--set expects KEY=VALUE, found {kv!r}")
    return a


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_job"]:
        return job_main(argv[1], argv[2])
    a = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    study = load_study(a.spec)
    patterns = [p.strip() for p in a.only.split(",") if p.strip()]
    if a.plan or a.command == "plan":
        rows = plan(study, a.results, patterns)
        for r in rows:
            mins = "" if r.get("minutes") is None else f"{r['minutes']:6.1f} min"
            extra = (
                f"{r.get('config', ''):20s} {r.get('dataset', ''):14s} init={r.get('init', '-')}"
                if "config" in r
                else ""
            )
            state = "done" if r["done"] else "part" if r["partial"] else "todo"
            print(f"{state:4s}  {r['id']:34s} {extra} {mins}")
        todo = [r for r in rows if not r["done"]]
        known = [r["minutes"] for r in todo if r.get("minutes") is not None]
        print(
            json.dumps(
                {
                    "runs": len(rows),
                    "done": len(rows) - len(todo),
                    "todo": len(todo),
                    "todo_sequential_minutes": round(sum(known), 1) if known else None,
                    "todo_minutes_at_jobs": round(sum(known) / max(a.jobs, 1), 1) if known else None,
                }
            )
        )
        return 0
    a.work.mkdir(parents=True, exist_ok=True)
    a.results.mkdir(parents=True, exist_ok=True)
    jobs = build_jobs(study, select(study, patterns), a)
    log.info("%d jobs", len(jobs))
    summary = schedule(jobs, a)
    failed = [k for k, v in summary["jobs"].items() if v["status"] != "done"]
    summary["failed_or_skipped"] = failed
    text = json.dumps(summary, indent=1)
    if a.summary:
        a.summary.parent.mkdir(parents=True, exist_ok=True)
        a.summary.write_text(text + "\n")
    print(text)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
