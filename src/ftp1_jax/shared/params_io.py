"""Parameter trees on disk: Orbax PyTree checkpoints of pure dicts, read back as numpy without a target tree.

Our params checkpoint is ``<dir>/params/`` holding one item ``{"params": <pure dict>}`` (openpi's released layout,
our tree), so ``load_params(dir / "params")`` and ``nnx.replace_by_pure_dict`` restore a model directly.
"""

from __future__ import annotations

import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

PathTuple = tuple[str, ...]


def flatten(tree: dict) -> dict[PathTuple, Any]:
    """Nested dict -> {(k1, k2, ...): leaf}. Keys are turned into strings."""
    out: dict[PathTuple, Any] = {}

    def rec(node, prefix):
        if isinstance(node, dict):
            for k, v in node.items():
                rec(v, (*prefix, str(k)))
        else:
            out[prefix] = node

    rec(tree, ())
    return out


def unflatten(flat: dict[PathTuple, Any]) -> dict:
    """{(k1, k2, ...): leaf} -> nested dict."""
    root: dict = {}
    for path, leaf in flat.items():
        node = root
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = leaf
    return root


def read_orbax_tree(path: str | pathlib.Path) -> dict:
    """Restore a whole Orbax PyTree checkpoint as nested dicts of numpy arrays (dtypes as stored)."""
    path = pathlib.Path(path).resolve()
    if not path.exists():
        raise FileNotFoundError(f"no Orbax checkpoint at {path}")
    ckptr = ocp.PyTreeCheckpointer()
    metadata = ckptr.metadata(path)
    tree = getattr(metadata, "item_metadata", metadata)
    tree = getattr(tree, "tree", tree)
    restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
    return ckptr.restore(path, args=ocp.args.PyTreeRestore(restore_args=restore_args))


def strip_value_level(flat: dict[PathTuple, Any]) -> dict[PathTuple, Any]:
    """Drop a trailing ``value`` key when *every* path ends in it (nnx.State saved directly, training style)."""
    if flat and all(p[-1] == "value" for p in flat):
        return {p[:-1]: v for p, v in flat.items()}
    return flat


def load_params(path: str | pathlib.Path) -> dict:
    """Read ``<ckpt>/params`` (with or without the ``value`` level) -> pure dict of numpy arrays under "params"."""
    tree = read_orbax_tree(path)
    if "params" not in tree:
        raise KeyError(f"{path}: expected one top-level item 'params', found {sorted(tree)}")
    return unflatten(strip_value_level(flatten(tree["params"])))


def save_params(path: str | pathlib.Path, pure: dict) -> None:
    """Write ``{"params": pure}`` as an Orbax PyTree checkpoint at ``path`` (atomic: tmp dir + rename by Orbax)."""
    path = pathlib.Path(path).resolve()
    arrays = jax.tree.map(np.asarray, pure)
    ckptr = ocp.PyTreeCheckpointer()
    ckptr.save(path, {"params": arrays})
    ckptr.wait_until_finished() if hasattr(ckptr, "wait_until_finished") else None
