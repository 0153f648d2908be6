"""Data parity: our samples for a fixture folder in the form of ``ftp1_zarr_fixtures/*``.

Reads only the fixture's inputs: ``fixture_config.json`` (sample requests, and FTP-1's CLI for the action
horizon, representations and norm settings), ``dataset_config.json`` (domains; paths relative to the fixture), ``data/`` and the normalisation
JSON under ``assets/``. It never opens ``samples.npz`` / ``samples.json``. Writes, per request ``sNN``:
``state_raw``, ``actions_raw``, ``action_mask``, ``state``, ``actions``, ``state_mask``,
``image/<cam>_<i>`` (float32 uint8/255*2-1), ``image_mask/<cam>_<i>``, ``tactile_raw/<key>``,
``tactile/<key>``, ``tactile_function_area/<key>``, and as 0-d string arrays ``prompt``, ``domain_name``,
``tactile_sensor/<key>``, ``tactile_type/<key>``.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from ftp1_jax.data.errors import DataError
from ftp1_jax.data.errors import where
from ftp1_jax.data.mixture import read_ftp1_dataset_config
from ftp1_jax.data.normalize import group_names
from ftp1_jax.data.normalize import load_domain_stats
from ftp1_jax.data.normalize import normalize
from ftp1_jax.data.sample import SampleSpec
from ftp1_jax.data.sample import read_example
from ftp1_jax.data.sample import sample_transforms
from ftp1_jax.data.transforms import apply
from ftp1_jax.data.zarr_io import ZarrEpisodeReader

_SPEC_FIELDS = (
    "proprioception_pose_rep",
    "action_pose_rep",
    "proprioception_joint_rep",
    "action_joint_rep",
    "action_down_sample_steps",
    "use_domain_condition",
)


def parse_ftp1_cli(argv: list[str]) -> dict[str, object]:
    """FTP-1 tyro CLI (``[config_name, --key=value, --flag, --no-flag, ...]``) -> {key: value}; the config
    name is stored under ``"_config"``. Values stay strings except bare flags (True / False)."""
    out: dict[str, object] = {"_config": argv[0] if argv and not argv[0].startswith("--") else "ftp1"}
    for arg in argv:
        if not arg.startswith("--"):
            continue
        body = arg[2:]
        if "=" in body:
            k, v = body.split("=", 1)
            k, value = k.replace("-", "_"), v
        elif body.startswith("no-"):
            k, value = body[3:].replace("-", "_"), False
        else:
            k, value = body.replace("-", "_"), True
        out[k] = value
        if k.startswith("data."):  # data-config fields may be given as --data.<field>
            out.setdefault(k[len("data.") :], value)
    return out


def _find_stats_dir(fixture: pathlib.Path, cli: dict) -> pathlib.Path:
    base = fixture / str(cli.get("assets_base_dir", "assets")) / str(cli["_config"])
    repo = cli.get("data.repo_id") or cli.get("repo_id")
    if repo and (base / str(repo)).is_dir():
        return base / str(repo)
    hits = sorted(p.parent for p in fixture.glob("assets/*/*/share_norm_stats_*.json"))
    if len(hits) != 1:
        raise DataError(f"{fixture}: cannot find the normalisation folder under assets/ (found {hits})")
    return hits[0]


def _steps(value: object) -> tuple[int, ...]:
    text = str(value).strip("[]() ")
    return tuple(int(v) for v in text.replace(",", " ").split()) if text else ()


def _spec_from(cli: dict, *, strict_sensors: bool = False) -> SampleSpec:
    kw: dict = {k: str(cli[k]) for k in _SPEC_FIELDS[:4] if k in cli}
    if "action_down_sample_steps" in cli:
        kw["action_down_sample_steps"] = int(str(cli["action_down_sample_steps"]))
    if "use_domain_condition" in cli:
        kw["use_domain_condition"] = cli["use_domain_condition"] in (True, "True", "true")
    if cli.get("disable_history") in (False, "False", "false"):
        kw["state_history"] = _steps(cli.get("state_down_sample_steps", ""))
        kw["image_history"] = _steps(cli.get("image_down_sample_steps", ""))
        kw["tactile_history"] = _steps(cli.get("tactile_down_sample_steps", ""))
    return SampleSpec(
        action_horizon=int(str(cli.get("model.action_horizon", 32))), strict_sensors=strict_sensors, **kw
    )


def run(fixture: pathlib.Path, out: pathlib.Path, *, strict_sensors: bool = False) -> dict[str, np.ndarray]:
    """Write our arrays for the fixture's requested samples to ``out`` (npz) and return them.

    Tactile sensors come from the data (``strict_sensors`` makes an unregistered or mismatched one an error)."""
    fixture = pathlib.Path(fixture)
    cfg = json.loads((fixture / "fixture_config.json").read_text())
    cli = parse_ftp1_cli(list(cfg.get("ftp1_cli_args", [])))
    spec = _spec_from(cli, strict_sensors=strict_sensors)
    domains = {d.name: d for d in read_ftp1_dataset_config(fixture / "dataset_config.json")}
    stats_dir = _find_stats_dir(fixture, cli)
    norm_kw = {
        "mode": str(cli.get("independent_norm_mode", "all")),
        "norm_time_dim": cli.get("norm_time_dim") in (True, "True", "true"),
        "norm_type": str(cli.get("norm_type", "zscore")),
    }
    arrays: dict[str, np.ndarray] = {}
    readers: dict[pathlib.Path, ZarrEpisodeReader] = {}
    for n, req in enumerate(cfg["samples"]):
        sid = f"s{n:02d}"
        dom = domains.get(req["domain_entry"])
        if dom is None:
            raise DataError(
                f"sample {sid}: domain {req['domain_entry']!r} not in dataset_config.json ({sorted(domains)})"
            )
        zpath = pathlib.Path(dom.path) / req["zarr_file"]
        reader = readers.get(zpath) or readers.setdefault(zpath, ZarrEpisodeReader(zpath))
        episode, step = int(req["episode"]), int(req["step"])
        example = read_example(reader, episode, step, spec, dataset=dom.name)
        try:
            raw = apply(sample_transforms(spec, dom.name).inputs, example)
        except DataError as err:
            raise DataError(
                f"{err}: {where(path=reader.path, episode=episode, step=step, dataset=dom.name)}"
            ) from err
        normed = normalize(raw, load_domain_stats(stats_dir, dom.norm_domain, **norm_kw))
        a = arrays
        a[f"{sid}/state_raw"] = raw["state"]
        a[f"{sid}/actions_raw"] = raw["actions"]
        a[f"{sid}/action_mask"] = raw["action_mask"]
        a[f"{sid}/state"] = normed["state"]
        a[f"{sid}/actions"] = normed["actions"]
        a[f"{sid}/state_mask"] = np.ones(raw["state"].shape[0], dtype=bool)
        for k in [k for k in raw if k.startswith("images/")]:
            cam = k.split("/", 1)[1]
            a[f"{sid}/image/{cam}"] = raw[k].astype(np.float32) / 255.0 * 2.0 - 1.0
            a[f"{sid}/image_mask/{cam}"] = np.array(True)
        for k in group_names(raw):
            a[f"{sid}/tactile_raw/{k}"] = raw[f"tactile/{k}"]
            a[f"{sid}/tactile/{k}"] = normed[f"tactile/{k}"]
            a[f"{sid}/tactile_function_area/{k}"] = raw[f"tactile_area/{k}"]
            a[f"{sid}/tactile_sensor/{k}"] = np.array(raw[f"tactile_sensor/{k}"])
            a[f"{sid}/tactile_type/{k}"] = np.array(raw[f"tactile_type/{k}"])
        a[f"{sid}/prompt"] = np.array(raw["prompt"])
        a[f"{sid}/domain_name"] = np.array(dom.name)
        a[f"{sid}/action_real_horizon"] = np.array(raw["action_real_horizon"], dtype=np.int64)
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, **arrays)
    return arrays
