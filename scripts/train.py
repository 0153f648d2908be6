"""Train FTP-1: `python scripts/train.py --config=NAME [--field=value ...] [--flag ...]` (dotted paths for
nested fields; a bare `--flag` sets a boolean field to true, `--flag=false` clears it).

Examples:
  python scripts/train.py --config=ftp1_toy --checkpoint_dir=/tmp/ftp1_toy
  python scripts/train.py --config=ftp1_toy --checkpoint_dir=/tmp/ftp1_toy --num_train_steps=400 --resume
Configs live in configs/train/*.toml; see docs/training.md.
"""

from __future__ import annotations

import logging
import sys

from ftp1_jax.training import config as _config
from ftp1_jax.training import train as _train


def _evaluator_factory(config: _config.TrainConfig):
    """The simulator's evaluator when ``eval.every > 0`` (the trainer imports no simulator), else None."""
    if config.eval.every <= 0:
        return None
    from ftp1_jax.sim.train_eval import SimEvaluator

    return SimEvaluator


def run(argv: list[str]) -> int:
    """Parse `argv` (`--help` prints this text and the config names) and train; returns the exit status."""
    if any(arg in ("-h", "--help") for arg in argv):
        print(__doc__.strip())
        print(f"\nconfigs: {', '.join(_config.available_configs())}")
        return 0
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(asctime)s %(name)s: %(message)s")
    try:
        config = _config.parse_cli(argv)
        _train.main(config, evaluator_factory=_evaluator_factory(config))
    except (_config.ConfigError, _train.MissingPathError, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
