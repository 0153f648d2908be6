"""Count a model's parameters without allocating them.

    python -m ftp1_jax.tools.param_count NAME      # NAME: a preset in configs/models/ (e.g. pi05_base)

Prints one line per top-level module, then the total as the last line.
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np
from flax import nnx

from ftp1_jax.models.config import ModelConfig
from ftp1_jax.models.config import get_model_config
from ftp1_jax.models.config import model_config_names
from ftp1_jax.models.loading import abstract_params


def count_params(cfg: ModelConfig) -> tuple[int, dict[str, int]]:
    """(total, per top-level module) parameter counts of the model built from ``cfg``."""
    pure = abstract_params(lambda: cfg.create(nnx.Rngs(0)))
    per_module = {k: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(v)) for k, v in pure.items()}
    return sum(per_module.values()), per_module


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ftp1_jax.tools.param_count", description=__doc__)
    parser.add_argument("name", help=f"model preset, one of {model_config_names()}")
    args = parser.parse_args(argv)
    total, per_module = count_params(get_model_config(args.name))
    for key, n in sorted(per_module.items()):
        print(f"{key:24s} {n:>14,d}")
    print(total)
    return 0


if __name__ == "__main__":
    sys.exit(main())
