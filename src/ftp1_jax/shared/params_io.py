"""Parameter trees: the one flatten / unflatten of nested dicts by path, and parameter trees on disk (Orbax PyTree
checkpoints of pure dicts, read back as numpy without a target tree).

Our params checkpoint is ``<dir>/params/`` holding one item ``{"params": <pure dict>}`` (openpi's released layout,
our tree), so ``load_params(dir / "params")`` and ``nnx.replace_by_pure_dict`` restore a model directly.
"""

from __future__ import annotations

import pathlib
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import traverse_util

PathTuple = tuple[str, ...]


def flatten(tree: Mapping[str, Any], *, sep: str | None = None) -> dict[Any, Any]:
    """Nested dict -> {(k1, k2, ...): leaf}, or {"k1/k2": leaf} with ``sep="/"`` (``flax.traverse_util.flatten_dict``).

    Keys are turned into strings first. This is the one reason for a helper over the bare library call: NNX pure
    dicts key list entries by int (``blocks/0``), Orbax restores the same path as ``"0"``, and every comparison of
    trees by path (checkpoints against models, masks against params) must see one spelling; ``flatten_dict`` keeps
    the int, and with ``sep`` raises a TypeError on it. Empty dicts vanish, as in ``flatten_dict``.
    """
    flat = traverse_util.flatten_dict(dict(tree))
    if sep is None:
        return {tuple(str(k) for k in path): leaf for path, leaf in flat.items()}
    return {sep.join(str(k) for k in path): leaf for path, leaf in flat.items()}


def unflatten(flat: Mapping[Any, Any], *, sep: str | None = None) -> dict:
    """{(k1, k2, ...): leaf} (or {"k1/k2": leaf} with ``sep``) -> nested dict (``traverse_util.unflatten_dict``)."""
    return traverse_util.unflatten_dict(dict(flat), sep=sep)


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
    """Write ``{"params": pure}`` as an Orbax PyTree checkpoint at ``path`` (atomic: tmp dir + rename by Orbax).

    Leaves become numpy arrays and keys strings (``flatten``), as ``load_params`` reads them back."""
    path = pathlib.Path(path).resolve()
    arrays = unflatten({p: np.asarray(v) for p, v in flatten(pure).items()})
    ckptr = ocp.PyTreeCheckpointer()
    ckptr.save(path, {"params": arrays})
    ckptr.wait_until_finished() if hasattr(ckptr, "wait_until_finished") else None
