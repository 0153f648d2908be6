"""Per-interval training metrics: averaged on the host, written to metrics.jsonl, TensorBoard (tensorboardX's
event writer: one event of ``train/...`` scalars per interval), a tqdm progress bar on stderr and (optionally)
wandb."""

from __future__ import annotations

import json
import os
import pathlib
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np
import tqdm

from ftp1_jax.training.config import LoggingConfig

TB_FLUSH_SECS = 10


class NonFiniteLossError(FloatingPointError):
    """A step produced a non-finite loss; the message names the step and the domain."""


def domain_name(domain_id: int, names: Sequence[str] | None) -> str:
    """The data pipeline's name for a domain id, else 'domain_<id>'."""
    if names is not None and 0 <= domain_id < len(names):
        return str(names[domain_id])
    return f"domain_{domain_id}"


def check_finite(
    step: int, device_loss: np.ndarray, device_domain: np.ndarray, names: Sequence[str] | None
) -> None:
    """Raise NonFiniteLossError naming the step and domain(s) whose per-device loss is not finite."""
    bad = np.flatnonzero(~np.isfinite(device_loss))
    if bad.size:
        doms = sorted({domain_name(int(device_domain[d]), names) for d in bad})
        raise NonFiniteLossError(
            f"non-finite loss at step {step} on domain(s) {', '.join(doms)} (devices {bad.tolist()}, "
            f"losses {device_loss[bad].tolist()})"
        )


class MetricsLogger:
    """Accumulates per-step host metrics; `flush(step)` writes the interval means everywhere."""

    def __init__(
        self,
        run_dir: str | os.PathLike,
        cfg: LoggingConfig,
        start: int,
        total: int,
        config_dict: dict[str, Any],
    ):
        self.run_dir = pathlib.Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl = (self.run_dir / "metrics.jsonl").open("a")
        self.tb = None
        if cfg.tensorboard:
            # Imported here: tensorboardX's import (google-cloud-storage included) takes about 1 s.
            import tensorboardX

            # It writes on its own thread: what is queued reaches the file within TB_FLUSH_SECS and at close().
            self.tb = tensorboardX.FileWriter(str(self.run_dir / "tensorboard"), flush_secs=TB_FLUSH_SECS)
        self.bar = (
            tqdm.tqdm(
                total=total, initial=start, file=sys.stderr, unit="step", mininterval=0, dynamic_ncols=True
            )
            if cfg.progress_bar
            else None
        )
        self.wandb = None
        if cfg.wandb:
            try:
                import wandb
            except ImportError as err:
                raise ImportError("logging.wandb=true needs the wandb package (pip install wandb)") from err
            self.wandb = wandb.init(project=cfg.wandb_project, config=config_dict, dir=str(self.run_dir))
        self._reset()

    def _reset(self) -> None:
        self.losses: list[float] = []
        self.grad_norms: list[float] = []
        self.lrs: list[float] = []
        self.domain_losses: dict[str, list[float]] = defaultdict(list)
        self.samples = 0
        self.t0 = time.perf_counter()

    def add(
        self,
        loss: float,
        grad_norm: float,
        lr: float,
        device_loss: np.ndarray,
        device_domain: np.ndarray,
        names: Sequence[str] | None,
        samples: int,
    ) -> None:
        """Record one step's metrics (host values)."""
        self.losses.append(float(loss))
        self.grad_norms.append(float(grad_norm))
        self.lrs.append(float(lr))
        for d, value in zip(device_domain.tolist(), device_loss.tolist()):
            self.domain_losses[domain_name(int(d), names)].append(float(value))
        self.samples += samples

    def flush(self, step: int, extra: dict[str, float] | None = None) -> dict[str, Any] | None:
        """Write the interval's means at `step` (the number of steps done), plus `extra` scalars as they are
        (e.g. `skipped_samples`); returns the record."""
        if not self.losses:
            return None
        seconds = max(time.perf_counter() - self.t0, 1e-9)
        record = {
            "step": step,
            "loss": float(np.mean(self.losses)),
            "domain_loss": {k: float(np.mean(v)) for k, v in sorted(self.domain_losses.items())},
            "grad_norm": float(np.mean(self.grad_norms)),
            "lr": self.lrs[-1],
            "samples_per_sec": self.samples / seconds,
            **(extra or {}),
        }
        self.jsonl.write(json.dumps(record) + "\n")
        self.jsonl.flush()
        scalars = {
            "train/loss": record["loss"],
            "train/grad_norm": record["grad_norm"],
            "train/lr": record["lr"],
            "train/samples_per_sec": record["samples_per_sec"],
        }
        scalars.update({f"train/domain_loss/{k}": v for k, v in record["domain_loss"].items()})
        scalars.update({f"train/{k}": float(v) for k, v in (extra or {}).items()})
        self._write_scalars(step, scalars)
        if self.wandb is not None:
            self.wandb.log(scalars, step=step)
        if self.bar is not None:
            self.bar.set_postfix_str(
                f"loss {record['loss']:.4f} gnorm {record['grad_norm']:.3f} lr {record['lr']:.2e} "
                f"{record['samples_per_sec']:.1f} samples/s",
                refresh=False,
            )
            self.bar.update(step - self.bar.n)
        self._reset()
        return record

    def log_eval(self, step: int, results: dict[str, dict[str, Any]]) -> dict[str, Any]:
        """Write one evaluation ({task: {"success_rate", "ci95", ...}}) at ``step`` to metrics.jsonl
        (``{"step", "eval"}``), TensorBoard (``eval/<task>/success_rate``) and wandb; returns the record."""
        record = {"step": step, "eval": results}
        self.jsonl.write(json.dumps(record) + "\n")
        self.jsonl.flush()
        scalars = {f"eval/{task}/success_rate": float(r["success_rate"]) for task, r in results.items()}
        self._write_scalars(step, scalars)
        if self.wandb is not None:
            self.wandb.log(scalars, step=step)
        return record

    def _write_scalars(self, step: int, scalars: dict[str, float]) -> None:
        """One TensorBoard event at ``step`` holding every scalar (tag -> simple value)."""
        if self.tb is None:
            return
        from tensorboardX.proto.summary_pb2 import Summary

        summary = Summary(value=[Summary.Value(tag=tag, simple_value=float(v)) for tag, v in scalars.items()])
        self.tb.add_summary(summary, global_step=step)

    def close(self) -> None:
        self.jsonl.close()
        if self.tb is not None:
            self.tb.close()
        if self.bar is not None:
            self.bar.close()
        if self.wandb is not None:
            self.wandb.finish()
