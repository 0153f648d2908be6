"""Checkpoints (Orbax CheckpointManager) and the params-only export the policy loads.

Layout of a run directory:
  <run_dir>/checkpoints/<step>/{params, opt_state, ema, meta, data_state, assets}   (orbax items)
      params     all parameters (nested pure dict, no `value` level)
      opt_state  {"step", "count", "mu", "nu"} over the trainable parameters
      ema        EMA of the trainable parameters (only when optimizer.ema_decay is set)
      meta       {"step": int32[], "rng": uint32[2]}
      data_state the data iterator's JSON state after the batches of steps < step
      assets     {"config": resolved config, "norm_stats": the data pipeline's norm stats}
  <run_dir>/export/{params, assets/config.json, assets/norm_stats.json, export.json}

Saves are asynchronous and atomic: orbax writes `<step>.orbax-checkpoint-tmp*` and renames it on commit, so a
crash mid-save leaves the previous step as the latest one. `max_to_keep` keeps the last K; `keep_period`
also keeps every step divisible by it.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import time
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from ftp1_jax.training import state as _state
from ftp1_jax.training.config import CheckpointConfig

# Orbax saves a replicated array "replica-parallel": one slice per replica, each cut by an eager slice op that
# compiles once per shape. For the small arrays of toy models on 8 simulated CPU devices that is thousands of
# compiles on the first save (minutes on 2 cores); below this slice size one replica writes the array whole.
MIN_SLICE_BYTES_FOR_REPLICA_PARALLEL = 16 * 2**20
ocp.type_handlers.register_type_handler(
    jax.Array,
    ocp.type_handlers.ArrayHandler(min_slice_bytes_for_replica_parallel=MIN_SLICE_BYTES_FOR_REPLICA_PARALLEL),
    override=True,
)


def _abstract(tree: Any) -> Any:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


class Checkpointer:
    """Saves and restores whole train states (plus data-iterator state and assets) under one directory."""

    def __init__(self, directory: str | os.PathLike, cfg: CheckpointConfig):
        self.directory = pathlib.Path(directory).absolute()
        self._manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=cfg.max_to_keep,
                keep_period=cfg.keep_period,
                enable_async_checkpointing=cfg.async_save,
                create=True,
                cleanup_tmp_directories=True,
            ),
        )

    def latest_step(self) -> int | None:
        """The newest committed step, or None."""
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, state: _state.TrainState, data_state: dict[str, Any], assets: dict[str, Any]) -> None:
        """Start an (async) save of `state` at step `state.step`."""
        step = int(state.step)
        items: dict[str, Any] = {
            "params": ocp.args.StandardSave(state.params),
            "opt_state": ocp.args.StandardSave(state.opt_state),
            "meta": ocp.args.StandardSave({"step": state.step, "rng": state.rng}),
            "data_state": ocp.args.JsonSave(data_state),
            "assets": ocp.args.JsonSave(assets),
        }
        if state.ema is not None:
            items["ema"] = ocp.args.StandardSave(state.ema)
        self._manager.save(step, args=ocp.args.Composite(**items))

    def restore(
        self, like: _state.TrainState, step: int | None = None
    ) -> tuple[_state.TrainState, dict[str, Any], dict[str, Any]]:
        """Restore (state, data_state, assets) at `step` (default latest) into the sharding of `like`."""
        self.wait()
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no committed checkpoint in {self.directory}")
        items: dict[str, Any] = {
            "params": ocp.args.StandardRestore(_abstract(like.params)),
            "opt_state": ocp.args.StandardRestore(_abstract(like.opt_state)),
            "meta": ocp.args.StandardRestore(_abstract({"step": like.step, "rng": like.rng})),
            "data_state": ocp.args.JsonRestore(),
            "assets": ocp.args.JsonRestore(),
        }
        if like.ema is not None:
            items["ema"] = ocp.args.StandardRestore(_abstract(like.ema))
        out = self._manager.restore(step, args=ocp.args.Composite(**items))
        state = _state.TrainState(
            step=out["meta"]["step"],
            params=out["params"],
            opt_state=out["opt_state"],
            ema=out["ema"] if like.ema is not None else None,
            rng=out["meta"]["rng"],
        )
        return state, out["data_state"], out["assets"]

    def wait(self) -> None:
        """Block until pending async saves have committed."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


def export_params(
    directory: str | os.PathLike, params: dict[str, Any], assets: dict[str, Any], step: int
) -> pathlib.Path:
    """Write a params-only export atomically (into a temp dir, then renamed over `directory` by process 0).

    `params`: the full nested parameter dict (EMA values where EMA is on). `assets`: {"config": ...,
    "norm_stats": ...}. Returns the export path."""
    final = pathlib.Path(directory).absolute()
    tmp = final.with_name(
        f"{final.name}.tmp-step{step}"
    )  # the same on every process (orbax saves collectively)
    primary = jax.process_index() == 0
    if primary and tmp.exists():
        shutil.rmtree(tmp)  # left over by a crashed export
    multihost_utils.sync_global_devices("ftp1_export_start")
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(tmp / "params", params)
    ckptr.wait_until_finished()
    multihost_utils.sync_global_devices("ftp1_export_saved")
    if primary:
        (tmp / "assets").mkdir(parents=True)
        for name, value in assets.items():
            (tmp / "assets" / f"{name}.json").write_text(json.dumps(value, indent=1, sort_keys=True))
        (tmp / "export.json").write_text(json.dumps({"step": step, "format": "ftp1_jax params export v1"}))
        old = None
        if final.exists():
            old = final.with_name(f"{final.name}.old-{os.getpid()}-{time.time_ns()}")
            final.rename(old)
        tmp.rename(final)
        if old is not None:
            shutil.rmtree(old)
    multihost_utils.sync_global_devices("ftp1_export_done")
    return final


def load_exported_params(
    directory: str | os.PathLike, like: Any = None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read an export: (params, assets). With `like` (a tree of arrays/ShapeDtypeStructs with shardings) the
    params come back as jax arrays in that layout; without it, as numpy arrays on the host."""
    path = pathlib.Path(directory).absolute()
    if not (path / "export.json").is_file():
        raise FileNotFoundError(
            f"{path} is not a params export (no export.json); exports live in <run_dir>/export"
        )
    ckptr = ocp.PyTreeCheckpointer()
    if like is not None:
        params = ocp.StandardCheckpointer().restore(path / "params", _abstract(like))
    else:
        meta = ckptr.metadata(path / "params")
        tree = meta.item_metadata.tree if hasattr(meta, "item_metadata") else meta
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
        params = ckptr.restore(path / "params", args=ocp.args.PyTreeRestore(restore_args=restore_args))
    assets = {p.stem: json.loads(p.read_text()) for p in sorted((path / "assets").glob("*.json"))}
    return params, assets
