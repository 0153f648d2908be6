"""The train loop: `main(config)` builds mesh, data, state; runs domain-parallel steps; logs; checkpoints."""

from __future__ import annotations

import dataclasses
import functools
import logging
import pathlib
import shutil
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding

from ftp1_jax.data import loader as _loader
from ftp1_jax.data.config import DataConfig
from ftp1_jax.data.errors import DataError
from ftp1_jax.models import lora as _lora
from ftp1_jax.training import checkpoints as _checkpoints
from ftp1_jax.training import config as _config
from ftp1_jax.training import data_iface as _data
from ftp1_jax.training import domain_step as _domain_step
from ftp1_jax.training import eval_iface as _eval
from ftp1_jax.training import init as _init
from ftp1_jax.training import metrics as _metrics
from ftp1_jax.training import sharding as _sharding
from ftp1_jax.training import state as _state
from ftp1_jax.training import weights as _weights

log = logging.getLogger("ftp1_jax.training")

DataFactory = Callable[[_data.BatchLayout], _data.BatchIterator]
TOY_HINT = "To try the training stack without any data or weights: python scripts/train.py --config=ftp1_toy"


class MissingPathError(FileNotFoundError):
    """A config names data or weights that are not on disk."""


def required_paths(config: _config.TrainConfig) -> dict[str, str]:
    """{config field: path} of every file/folder the run needs: non-empty `init.*_checkpoint` fields and the
    data section's `required_paths()` (or, lacking that, its non-empty `root`/`*_dir`/`*_path` fields)."""
    out = {
        f"init.{f}": getattr(config.init, f) for f in ("pi05_checkpoint", "t3_checkpoint", "ftp1_checkpoint")
    }
    out["model.tokenizer_path"] = getattr(config.model, "tokenizer_path", None) or ""
    data = config.data
    if callable(getattr(data, "required_paths", None)):
        out.update({f"data.{k}": v for k, v in data.required_paths().items()})
    elif dataclasses.is_dataclass(data):
        for f in dataclasses.fields(data):
            value = getattr(data, f.name)
            if isinstance(value, str) and (f.name == "root" or f.name.endswith(("_dir", "_path"))):
                out[f"data.{f.name}"] = value
    return {k: v for k, v in out.items() if v}


def preflight(config: _config.TrainConfig) -> None:
    """Fail at once, naming every missing path and how to get going."""
    missing = {k: v for k, v in required_paths(config).items() if not pathlib.Path(v).exists()}
    if missing:
        lines = "\n".join(f"  --{k}={v}  (not found)" for k, v in missing.items())
        raise MissingPathError(
            f"config {config.name!r} needs files that are not here:\n{lines}\n"
            "Point these fields at your copies on the command line (e.g. --init.pi05_checkpoint=PATH, "
            "--data.root=PATH); docs/training.md says how to convert weights and fetch data.\n" + TOY_HINT
        )


def prepare_run_dir(config: _config.TrainConfig) -> pathlib.Path:
    """Create the run dir; refuse to touch an existing run unless --resume or --overwrite."""
    run_dir = config.run_dir
    ckpt_dir = run_dir / "checkpoints"
    if ckpt_dir.exists() and any(ckpt_dir.iterdir()) and not (config.overwrite or config.resume):
        raise FileExistsError(
            f"{run_dir} already holds a run; pass --resume to continue it or --overwrite to start over"
        )
    if config.overwrite:  # also the logs of an earlier run that never reached a checkpoint
        for name in ("checkpoints", "tensorboard", "export", "eval", "metrics.jsonl"):
            target = run_dir / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def _section_method(config: _config.TrainConfig, section: str, method: str, argument: str) -> Callable:
    fn = getattr(getattr(config, section), method, None)
    if not callable(fn):
        raise TypeError(
            f"the {section} section ({type(getattr(config, section)).__name__}) has no {method}(); give one or "
            f"pass {argument}= to ftp1_jax.training.train.main (docs/training.md, 'Plugging in')"
        )
    return fn


def _default_model_factory(config: _config.TrainConfig) -> _init.ModelFactory:
    return _section_method(config, "model", "create", "model_factory")


def _default_data_factory(config: _config.TrainConfig) -> DataFactory:
    if isinstance(config.data, DataConfig):  # the project's data: its Grain loader
        make = functools.partial(_loader.make_train_iterator, config.data)
    else:
        make = _section_method(config, "data", "make_train_iterator", "data_factory")
    from ftp1_jax.models import batch as model_batch
    from ftp1_jax.models.config import ModelConfig

    if not isinstance(config.model, ModelConfig):
        return make  # another model type brings batches it can read
    # The model's host-side transform: prompts -> token ids (strings cannot enter the jitted step).
    tokenizer = model_batch.make_tokenizer(config.model)
    if tokenizer is None:
        raise MissingPathError(
            "model.tokenizer_path is empty, but this model's vocabulary is PaliGemma's: set "
            "--model.tokenizer_path=/path/to/paligemma_tokenizer.model. " + TOY_HINT
        )
    discrete = config.model.use_discrete_state  # pi0.5: the state goes into the prompt, as at inference
    return lambda layout: model_batch.TokenizingIterator(make(layout), tokenizer, discrete_state=discrete)


def _check_batch_fits_model(config: _config.TrainConfig, host_batch: dict[str, Any]) -> None:
    """The first batch against the model's action layout, horizon and tactile encoders (project models only)."""
    from ftp1_jax.models import batch as model_batch
    from ftp1_jax.models.config import ModelConfig

    if isinstance(config.model, ModelConfig):
        model_batch.check_batch_fits_model(host_batch, config.model)


def _pretrained_params(config: _config.TrainConfig, params: dict[str, Any]) -> dict[str, np.ndarray]:
    """{slash path: numpy array} of the parameters the `init` checkpoints give (`weights.merge_pretrained` against
    `params`, nested arrays or ShapeDtypeStructs in their storage dtypes); empty when `init` names none."""
    sources = _weights.load_sources(config.init, config.model)
    if not sources:
        return {}
    taken, fresh = _weights.merge_pretrained(params, sources, config.init)
    log.info("init: %d params from checkpoints, %d fresh", len(taken), len(fresh))
    return taken


def _close(data_it: Any) -> None:
    """Stop a batch iterator's read-ahead (its worker processes, when data.num_workers > 0), where it has one."""
    if callable(getattr(data_it, "close", None)):
        data_it.close()


def _device_arrays(host_batch: dict[str, Any]) -> tuple[dict[str, np.ndarray], list[str]]:
    """Split a host batch into numeric/bool arrays (sent to the devices) and the names of the others
    (strings such as raw prompts), which stay on the host."""
    numeric, host_only = {}, []
    for key, value in host_batch.items():
        arr = np.asarray(value)
        if arr.dtype.kind in "biuf":
            numeric[key] = arr
        else:
            host_only.append(key)
    return numeric, sorted(host_only)


def _export_tree(spec, state: _state.TrainState) -> dict[str, Any]:
    """The exported parameters: EMA values where EMA is on; as stored (see `_export_contents` for the cast)."""
    if state.ema is None:
        return state.params
    _, frozen = _state.split_trainable(state.params, spec.trainable)
    return _state.join(state.ema, frozen)


def _require_evaluator(config: _config.TrainConfig, evaluator_factory: Any) -> None:
    """``eval.every > 0`` needs an evaluator factory: fail before anything heavy runs."""
    if config.eval.every > 0 and evaluator_factory is None:
        raise ValueError(
            f"eval.every={config.eval.every} but train.main got no evaluator_factory; pass one (scripts/train.py "
            "and scripts/quickstart.py pass ftp1_jax.sim.train_eval.SimEvaluator) or set eval.every=0"
        )


def _make_evaluator(
    config: _config.TrainConfig, names, evaluator_factory: _eval.EvaluatorFactory | None
) -> _eval.Evaluator | None:
    """The in-training evaluation (``eval.every > 0``), built by the factory the caller passed, or None."""
    if config.eval.every <= 0:
        return None
    _require_evaluator(config, evaluator_factory)
    domains = list(names or ()) or [d.name for d in getattr(config.data, "domains", ())]
    return evaluator_factory(config, domains)


def _evaluate(
    config: _config.TrainConfig, evaluator: _eval.Evaluator, run_dir: pathlib.Path, step: int, params, assets
) -> dict[str, dict[str, Any]]:
    """Export ``params`` to ``<run_dir>/eval/<step>`` (as the final export), run the evaluator on it, and
    delete the export unless ``eval.keep_exports``; returns the checked results."""
    path = _checkpoints.export_params(run_dir / "eval" / str(step), params, assets, step)
    results = _eval.check_results(step, evaluator(step, path))
    if not config.eval.keep_exports:
        shutil.rmtree(path, ignore_errors=True)
    return results


def _model_lora(config: _config.TrainConfig) -> _lora.LoRAConfig | None:
    """The model section's LoRA config when it has adapters, else None."""
    lora = getattr(config.model, "lora", None)
    return lora if isinstance(lora, _lora.LoRAConfig) and lora.active else None


def _export_contents(
    config: _config.TrainConfig, tree: dict[str, Any], assets: dict[str, Any]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(params, assets) of the export, every parameter float32. A LoRA model is exported merged
    (`lora.merge_lora_params`): the base model's tree, a config whose model has no adapters, and `lora_merged`
    naming what was folded in."""
    lora = _model_lora(config)

    def to_export(t: dict[str, Any]) -> dict[str, Any]:  # float32 (frozen leaves may be stored in bfloat16)
        t = jax.tree.map(lambda x: x.astype(np.float32), t)
        return t if lora is None else _lora.merge_lora_params(t, lora)

    if lora is None and all(x.dtype == np.float32 for x in jax.tree.leaves(tree)):
        return tree, assets  # nothing to cast or merge
    if all(x.is_fully_addressable for x in jax.tree.leaves(tree)):
        # On the host: no second float32 copy of the model on the device, no per-leaf compiles.
        merged = to_export(jax.device_get(tree))
    else:  # parameters spread over hosts: one jitted program
        merged = jax.jit(to_export)(tree)
    if lora is None:
        return merged, assets
    cfg = dict(assets["config"])
    cfg["model"] = _config.config_to_dict(config.model.without_lora())
    lora_info = {**_config.config_to_dict(lora), "note": "adapters folded into the base weights at export"}
    return merged, {**assets, "config": cfg, "lora_merged": lora_info}


def _log_trainable(spec, params: dict[str, Any]) -> None:
    trainable, frozen = _state.split_trainable(params, spec.trainable)
    n_t, n_f = _lora.count_params(trainable), _lora.count_params(frozen)
    log.info(
        "trainable parameters: %s of %s (%.2f%%); frozen: %s",
        f"{n_t:,}",
        f"{n_t + n_f:,}",
        100 * n_t / max(n_t + n_f, 1),
        f"{n_f:,}",
    )


def main(
    config: _config.TrainConfig,
    *,
    model_factory: _init.ModelFactory | None = None,
    data_factory: DataFactory | None = None,
    loss_fn: _domain_step.LossFn = _domain_step.default_loss,
    evaluator_factory: _eval.EvaluatorFactory | None = None,
) -> dict[str, Any]:
    """Train `config`. Returns {"run_dir", "final_step", "records" (the logged interval records), "evals"
    (the in-training simulator evaluations, ``eval.every``)}.

    model_factory(rngs) -> NNX model (default `config.model.create`); data_factory(BatchLayout) ->
    BatchIterator (default `data.loader.make_train_iterator(config.data, ·)` for a `DataConfig`, else
    `config.data.make_train_iterator`); loss_fn(model, rng, local_batch) -> scalar
    (default `model.compute_loss(rng, batch, train=True)`); evaluator_factory(config, domain_names) ->
    Evaluator, needed when `eval.every > 0` (`training.eval_iface`)."""
    preflight(config)
    _require_evaluator(config, evaluator_factory)
    if config.sharding.distributed:
        jax.distributed.initialize()
    model_factory = model_factory or _default_model_factory(config)
    data_factory = data_factory or _default_data_factory(config)
    mesh = _sharding.make_mesh(config.sharding)
    if config.batch_size % mesh.size:
        raise ValueError(f"batch_size={config.batch_size} must be divisible by the device count {mesh.size}")
    run_dir = prepare_run_dir(config)
    layout = _data.BatchLayout(
        num_devices=mesh.size,
        num_local_devices=jax.local_device_count(),
        local_batch_size=config.batch_size // mesh.size,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
        seed=config.seed,
    )
    data_it = data_factory(layout)
    names = getattr(data_it, "domain_names", None)
    norm_stats = data_it.norm_stats() if callable(getattr(data_it, "norm_stats", None)) else {}
    config_dict = _config.config_to_dict(config)
    assets = {"config": config_dict, "norm_stats": norm_stats}

    ckpt = _checkpoints.Checkpointer(run_dir / "checkpoints", config.checkpoint)
    try:
        resuming = config.resume and ckpt.latest_step() is not None
        first_batch = None
        if not resuming:  # check the data against the model before anything is compiled
            first_batch = next(data_it)
            _check_batch_fits_model(config, first_batch)
        # a fresh run takes the init checkpoints' parameters as given: only the others are initialised
        given = None if resuming else functools.partial(_pretrained_params, config)
        spec, state = _init.create_state(model_factory, config, mesh, loss_fn, given)
        if resuming:
            state, data_state, _ = ckpt.restore(state)
            data_it.set_state(data_state)
            log.info("resumed %s at step %d", run_dir, int(state.step))
    except BaseException:
        ckpt.close()
        _close(data_it)
        raise
    start = int(state.step)
    total = config.num_train_steps
    _log_trainable(spec, state.params)
    log.info(
        "params: %.1f%% of bytes unsharded", 100 * _sharding.unsharded_fraction(state.params, spec.specs)
    )

    logger = _metrics.MetricsLogger(run_dir, config.logging, start, total, config_dict)
    evaluator = _make_evaluator(config, names, evaluator_factory)
    batch_sharding = NamedSharding(mesh, _sharding.batch_spec())
    step_fn = None
    pending: tuple[int, dict[str, Any]] | None = None
    records: list[dict[str, Any]] = []
    evals: list[dict[str, Any]] = []

    def last_good() -> str:
        ckpt.wait()  # a save in flight holds state from before the bad step: let it commit
        last = ckpt.latest_step()
        return f"Last good checkpoint: {'none' if last is None else f'step {last}'} in {ckpt.directory}"

    def settle(done: int, metrics: dict[str, Any]) -> None:
        host = jax.tree.map(np.asarray, metrics)
        try:
            _metrics.check_finite(done - 1, host["device_loss"], host["device_domain"], names)
        except _metrics.NonFiniteLossError as err:
            raise _metrics.NonFiniteLossError(f"{err}; stopped. {last_good()}") from None
        logger.add(
            host["loss"],
            host["grad_norm"],
            host["lr"],
            host["device_loss"],
            host["device_domain"],
            names,
            config.batch_size,
        )

    try:
        for step in range(start, total):
            ckpt.check()  # a failed asynchronous save stops the run here, not at the next save
            try:
                host_batch, first_batch = (
                    (next(data_it), None) if first_batch is None else (first_batch, None)
                )
                _data.check_batch(host_batch, layout, step)
                _data.check_finite(host_batch, layout, step, names)
            except DataError as err:
                hint = (
                    ' (data.on_bad_sample="skip" leaves bad samples out instead)'
                    if getattr(config.data, "on_bad_sample", None) == "raise"
                    else ""
                )
                raise DataError(
                    f"bad data at train step {step}: {err}. Stopped before training on it{hint}. {last_good()}"
                ) from err
            if step == start and resuming:
                _check_batch_fits_model(config, host_batch)
            data_state = data_it.get_state()
            numeric, host_only = _device_arrays(host_batch)
            if step == start and host_only:
                log.info(
                    "batch keys kept on the host (not numeric, the model cannot read them): %s", host_only
                )
            batch = {k: jax.make_array_from_process_local_data(batch_sharding, v) for k, v in numeric.items()}
            if step_fn is None:
                step_fn = _domain_step.jit_train_step(spec, mesh, state, batch)
            state, metrics = step_fn(state, batch)
            if pending is not None:
                settle(*pending)  # the previous step's metrics, while this one runs
            pending = (step + 1, metrics)
            done = step + 1
            save = done % config.checkpoint.save_interval == 0 or done == total
            if save or done % config.logging.log_interval == 0:
                settle(*pending)
                pending = None
                if done % config.logging.log_interval == 0 or done == total:
                    skipped = getattr(data_it, "skipped_samples", None)
                    record = logger.flush(
                        done, None if skipped is None else {"skipped_samples": int(skipped)}
                    )
                    if record is not None:
                        records.append(record)
            if save:
                ckpt.save(state, data_state, assets)
            if evaluator is not None and (done % config.eval.every == 0 or done == total):
                params, export_assets = _export_contents(config, _export_tree(spec, state), assets)
                results = _evaluate(config, evaluator, run_dir, done, params, export_assets)
                evals.append(logger.log_eval(done, results))
        ckpt.wait()
        if config.checkpoint.export_params:
            params, export_assets = _export_contents(config, _export_tree(spec, state), assets)
            path = _checkpoints.export_params(run_dir / "export", params, export_assets, int(state.step))
            log.info("params export: %s", path)
    finally:
        logger.close()
        ckpt.close()
        _close(data_it)
    return {"run_dir": run_dir, "final_step": int(state.step), "records": records, "evals": evals}
