"""Checkpoints (Orbax) and the params-only export the policy loads.

Layout of a run directory:
  <run_dir>/checkpoints/<step>/{params, opt_state, ema, meta, data_state, assets}   (orbax items)
      params     all parameters (nested pure dict, no `value` level)
      opt_state  {"step", "count", "mu", "nu"} over the trainable parameters
      ema        EMA of the trainable parameters (only when optimizer.ema_decay is set)
      meta       {"step": int32[], "rng": uint32[2]}
      data_state the data iterator's JSON state after the batches of steps < step
      assets     {"config": resolved config, "norm_stats": the data pipeline's norm stats}
  <run_dir>/export/{params, assets/config.json, assets/norm_stats.json, export.json}

Guarantees (tested by killing a training subprocess at several points and by an injected ENOSPC):

- A save is atomic: orbax writes `<step>.orbax-checkpoint-tmp*`, puts `commit_success.txt` in it last and
  renames it to `<step>`. Only a `<step>` directory holding that file counts as a checkpoint, so a process
  killed at any point leaves the previous step as the latest one; leftover temporary directories are removed
  when the next `Checkpointer` opens the directory.
- Retention (`max_to_keep` last K, plus every step divisible by `keep_period`) runs only after the new step
  has committed, and a step is deleted by renaming it to `<step>.deleting-*` first: a failed save never costs
  the previous checkpoint, and a half-deleted step is never read.
- A failed save (e.g. a full disk) raises `CheckpointSaveError` naming the path, the bytes the checkpoint
  needs and the last good step, from `save`, `check` (non-blocking, called once per train step) or `wait`.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import pathlib
import shutil
import threading
import time
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils

from ftp1_jax.shared.files import atomic_write_text
from ftp1_jax.training import state as _state
from ftp1_jax.training.config import CheckpointConfig

log = logging.getLogger("ftp1_jax.training")

COMMIT_FILE = "commit_success.txt"  # orbax writes it into the temporary directory just before the rename
TMP_MARKER = ".orbax-checkpoint-tmp"
DELETING_MARKER = ".deleting-"
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


class CheckpointSaveError(OSError):
    """A checkpoint could not be written; the message names the path, the bytes needed and the last good step."""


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


def _find_os_error(exc: BaseException, codes: tuple[int, ...]) -> OSError | None:
    """The first OSError with an errno in `codes` in `exc`, its causes, contexts and exception groups."""
    seen: set[int] = set()
    todo: list[BaseException] = [exc]
    while todo:
        e = todo.pop()
        if id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in codes:
            return e
        todo.extend(x for x in (e.__cause__, e.__context__) if x is not None)
        if isinstance(e, BaseExceptionGroup):
            todo.extend(e.exceptions)
    return None


def state_nbytes(state: _state.TrainState, *json_items: Any) -> int:
    """Bytes a checkpoint of `state` (global array sizes) plus the JSON items holds, before compression."""
    arrays = sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(state))
    return arrays + sum(len(json.dumps(item)) for item in json_items)


def committed_steps(directory: str | os.PathLike) -> list[int]:
    """The steps under a checkpoint directory that committed (`<step>` dirs holding orbax's commit file),
    ascending; temporary, half-deleted or uncommitted directories are never among them."""
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return []
    return sorted(
        int(p.name) for p in directory.iterdir() if p.name.isdigit() and (p / COMMIT_FILE).is_file()
    )


def _rmtree_atomically(path: pathlib.Path) -> None:
    """Rename `path` out of the step namespace, then delete it (a kill mid-way leaves no half step)."""
    doomed = path.with_name(f"{path.name}{DELETING_MARKER}{os.getpid()}-{time.time_ns()}")
    path.rename(doomed)
    shutil.rmtree(doomed)


class _PendingSave:
    """An asynchronous save in flight: a watcher thread waits for orbax and keeps its exception."""

    def __init__(self, step: int, path: pathlib.Path, nbytes: int, ckptr: Any):
        self.step, self.path, self.nbytes = step, path, nbytes
        self.error: BaseException | None = None
        self._thread = threading.Thread(
            target=self._wait, args=(ckptr,), name=f"ckpt-wait-{step}", daemon=True
        )
        self._thread.start()

    def _wait(self, ckptr: Any) -> None:
        try:
            ckptr.wait_until_finished()  # raises the background write's exception
        except BaseException as exc:
            self.error = exc

    def done(self) -> bool:
        return not self._thread.is_alive()

    def join(self) -> None:
        self._thread.join()


class Checkpointer:
    """Saves and restores whole train states (plus data-iterator state and assets) under one directory."""

    def __init__(self, directory: str | os.PathLike, cfg: CheckpointConfig):
        self.directory = pathlib.Path(directory).absolute()
        self.cfg = cfg
        self._primary = jax.process_index() == 0
        if self._primary:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._remove_leftovers()
        multihost_utils.sync_global_devices("ftp1_checkpointer_open")
        handler = ocp.CompositeCheckpointHandler()
        self._ckptr = ocp.AsyncCheckpointer(handler) if cfg.async_save else ocp.Checkpointer(handler)
        self._pending: _PendingSave | None = None

    def _remove_leftovers(self) -> None:
        """Delete what a killed process left: uncommitted temporary dirs and half-deleted steps."""
        for child in self.directory.iterdir():
            if TMP_MARKER in child.name or DELETING_MARKER in child.name:
                log.info("removing leftover %s", child)
                shutil.rmtree(child, ignore_errors=True)
            elif child.name.isdigit() and not (child / COMMIT_FILE).is_file():
                log.warning(
                    "ignoring %s: it has no %s, so it is not a complete checkpoint", child, COMMIT_FILE
                )

    def all_steps(self) -> list[int]:
        """The committed steps, ascending (`committed_steps`)."""
        return committed_steps(self.directory)

    def latest_step(self) -> int | None:
        """The newest committed step, or None."""
        steps = self.all_steps()
        return steps[-1] if steps else None

    def save(self, state: _state.TrainState, data_state: dict[str, Any], assets: dict[str, Any]) -> None:
        """Start an (async) save of `state` at step `state.step`; raise `CheckpointSaveError` if this save
        cannot start or the previous one failed."""
        self.wait()
        step = int(state.step)
        path = self.directory / str(step)
        nbytes = state_nbytes(state, data_state, assets)
        if path.exists():
            if (path / COMMIT_FILE).is_file():
                raise CheckpointSaveError(errno.EEXIST, f"checkpoint step {step} already exists at {path}")
            if self._primary:
                _rmtree_atomically(path)  # an incomplete directory of that name (never a checkpoint)
            multihost_utils.sync_global_devices("ftp1_checkpointer_clear")
        items: dict[str, Any] = {
            "params": ocp.args.StandardSave(state.params),
            "opt_state": ocp.args.StandardSave(state.opt_state),
            "meta": ocp.args.StandardSave({"step": state.step, "rng": state.rng}),
            "data_state": ocp.args.JsonSave(data_state),
            "assets": ocp.args.JsonSave(assets),
        }
        if state.ema is not None:
            items["ema"] = ocp.args.StandardSave(state.ema)
        try:
            self._ckptr.save(path, args=ocp.args.Composite(**items))
        except Exception as exc:
            raise self._save_error(step, path, nbytes, exc) from exc
        if self.cfg.async_save:
            self._pending = _PendingSave(step, path, nbytes, self._ckptr)
        else:
            self._committed(step, path, nbytes)

    def check(self) -> None:
        """Non-blocking: if the save in flight has finished, raise `CheckpointSaveError` if it failed, else
        apply retention."""
        pending = self._pending
        if pending is None or not pending.done():
            return
        self._pending = None
        if pending.error is not None:
            raise self._save_error(
                pending.step, pending.path, pending.nbytes, pending.error
            ) from pending.error
        self._committed(pending.step, pending.path, pending.nbytes)

    def wait(self) -> None:
        """Block until the save in flight has committed (or raise `CheckpointSaveError`)."""
        if self._pending is not None:
            self._pending.join()
            self.check()

    def _committed(self, step: int, path: pathlib.Path, nbytes: int) -> None:
        """Process 0 (which renames the temporary directory) checks the commit, then applies retention. No
        barrier here: `check` runs whenever this process sees its save done, which processes may see at
        different steps."""
        if not self._primary:
            return
        if not (path / COMMIT_FILE).is_file():
            raise self._save_error(
                step,
                path,
                nbytes,
                FileNotFoundError(f"orbax reported success but {path / COMMIT_FILE} is missing"),
            )
        for old in self._steps_to_delete():
            log.info("deleting checkpoint step %d (retention)", old)
            _rmtree_atomically(self.directory / str(old))

    def _steps_to_delete(self) -> list[int]:
        steps = self.all_steps()
        keep_last = self.cfg.max_to_keep
        if keep_last is None:
            return []
        recent = set(steps[-keep_last:]) if keep_last > 0 else set()
        period = self.cfg.keep_period
        return [s for s in steps if s not in recent and not (period and s % period == 0)]

    def _save_error(
        self, step: int, path: pathlib.Path, nbytes: int, exc: BaseException
    ) -> CheckpointSaveError:
        last = self.latest_step()
        try:
            free = f"{shutil.disk_usage(self.directory).free} bytes are free there"
        except OSError as err:
            free = f"free space unknown ({err})"
        no_space = _find_os_error(exc, _NO_SPACE)
        if no_space is not None:
            what = f"no space left on the device ({no_space.strerror}" + (
                f": {no_space.filename})" if no_space.filename else ")"
            )
        else:
            what = f"{type(exc).__name__}: {exc}"
        previous = (
            f"the previous checkpoint, step {last}, is intact"
            if last is not None
            else "there is no earlier checkpoint"
        )
        return CheckpointSaveError(
            no_space.errno if no_space is not None else errno.EIO,
            f"saving checkpoint step {step} to {path} failed: {what}. It needs about {nbytes} bytes "
            f"({nbytes / 2**20:.1f} MiB, uncompressed); {free}. {previous[0].upper()}{previous[1:]}; the run "
            "stops rather than train on without checkpoints. Free space, then rerun with --resume=true.",
        )

    def restore(
        self, like: _state.TrainState, step: int | None = None
    ) -> tuple[_state.TrainState, dict[str, Any], dict[str, Any]]:
        """Restore (state, data_state, assets) at `step` (default latest) into the sharding of `like`."""
        self.wait()
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no committed checkpoint in {self.directory}")
        path = self.directory / str(step)
        if not (path / COMMIT_FILE).is_file():
            raise FileNotFoundError(
                f"{path} is not a committed checkpoint (no {COMMIT_FILE}); committed steps: {self.all_steps()}"
            )
        items: dict[str, Any] = {
            "params": ocp.args.StandardRestore(_abstract(like.params)),
            "opt_state": ocp.args.StandardRestore(_abstract(like.opt_state)),
            "meta": ocp.args.StandardRestore(_abstract({"step": like.step, "rng": like.rng})),
            "data_state": ocp.args.JsonRestore(),
            "assets": ocp.args.JsonRestore(),
        }
        if like.ema is not None:
            items["ema"] = ocp.args.StandardRestore(_abstract(like.ema))
        out = self._ckptr.restore(path, args=ocp.args.Composite(**items))
        state = _state.TrainState(
            step=out["meta"]["step"],
            params=out["params"],
            opt_state=out["opt_state"],
            ema=out["ema"] if like.ema is not None else None,
            rng=out["meta"]["rng"],
        )
        return state, out["data_state"], out["assets"]

    def close(self) -> None:
        """Wait for the save in flight (raising if it failed), then release orbax's resources."""
        try:
            self.wait()
        finally:
            self._ckptr.close()


def export_params(
    directory: str | os.PathLike, params: dict[str, Any], assets: dict[str, Any], step: int
) -> pathlib.Path:
    """Write a params-only export atomically: everything goes into `<directory>.tmp-step<step>`, which process
    0 then renames over `directory` (the previous export is renamed aside first and deleted after).

    A failed export (e.g. a full disk) removes its temporary directory and leaves the previous export as it
    was; leftovers of a killed export (`<name>.tmp-*`, `<name>.old-*`) are removed by the next one.
    `params`: the full nested parameter dict (EMA values where EMA is on). `assets`: {"config": ...,
    "norm_stats": ...}. Returns the export path."""
    final = pathlib.Path(directory).absolute()
    tmp = final.with_name(
        f"{final.name}.tmp-step{step}"
    )  # the same on every process (orbax saves collectively)
    primary = jax.process_index() == 0
    if primary and final.parent.is_dir():
        for stale in final.parent.iterdir():
            if stale.name.startswith((f"{final.name}.tmp-", f"{final.name}.old-")):
                log.info("removing leftover export %s", stale)
                shutil.rmtree(stale)
    multihost_utils.sync_global_devices("ftp1_export_start")
    try:
        ckptr = ocp.StandardCheckpointer()
        ckptr.save(tmp / "params", params)
        ckptr.wait_until_finished()
        multihost_utils.sync_global_devices("ftp1_export_saved")
        if primary:
            for name, value in assets.items():
                atomic_write_text(
                    tmp / "assets" / f"{name}.json", json.dumps(value, indent=1, sort_keys=True)
                )
            atomic_write_text(
                tmp / "export.json", json.dumps({"step": step, "format": "ftp1_jax params export v1"})
            )
            old = None
            if final.exists():
                old = final.with_name(f"{final.name}.old-{os.getpid()}-{time.time_ns()}")
                final.rename(old)
            tmp.rename(final)
            if old is not None:
                shutil.rmtree(old)
    except BaseException:
        if primary and tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        raise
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
