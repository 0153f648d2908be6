"""LoRA adapters for the experts of the multi-expert Gemma (Hu et al. 2021), NNX-native.

An adapted weight ``W`` gets two factors beside it, ``lora_a`` and ``lora_b``, held as :class:`LoRAParam` (a
subtype of ``nnx.Param``, so ``nnx.state(model, LoRAParam)`` and the trainer's ``wrt`` filter select exactly the
adapters). The layer computes ``x·W + (alpha / rank)·(x·A)·B``; ``B`` starts at zero, so at initialisation the
adapted model equals the base model. ``merge_lora_params`` folds ``(alpha / rank)·A·B`` into ``W`` and drops the
adapters (serving and export use the merged tree).

Targets are the five weights of an expert layer, named as in the parameter paths:

| target            | weight shape   | what             | lora_a       | lora_b       |
|-------------------|----------------|------------------|--------------|--------------|
| ``q_einsum``      | (N, D, H)      | attention q      | (D, r)       | (r, N, H)    |
| ``kv_einsum``     | (2, K, D, H)   | attention k and v| (2, D, r)    | (2, r, K, H) |
| ``attn_vec_einsum``| (N, H, D)     | attention o      | (N, H, r)    | (r, D)       |
| ``gating_einsum`` | (2, D, F)      | MLP gate and up  | (2, D, r)    | (2, r, F)    |
| ``linear``        | (F, D)         | MLP down         | (F, r)       | (r, D)       |

The leading 2 of ``kv_einsum`` and ``gating_einsum`` keeps separate adapters for k and v, and for gate and up. Inside
the stacked layers every array also has the leading layer axis L.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.shared import params_io

LORA_TARGETS = ("q_einsum", "kv_einsum", "attn_vec_einsum", "gating_einsum", "linear")
ADAPTER_NAMES = ("lora_a", "lora_b")
RANK = "r"  # the einsum letter of the rank axis


class LoRAParam(nnx.Param):
    """A LoRA factor (``lora_a`` / ``lora_b``): an ``nnx.Param`` that filters can tell from the base weights."""


@dataclasses.dataclass(frozen=True)
class Factorisation:
    """Einsum letters of a target's base weight and of its two factors (``r`` is the rank axis).

    ``eqn`` is the base layer's equation ``x,W->y``; the adapter runs ``x,A->m`` then ``m,B->y`` with the same input
    and output letters, so the delta is added to the base output as it is."""

    w: str
    a: str
    b: str
    eqn: str


FACTORISATIONS: dict[str, Factorisation] = {
    "q_einsum": Factorisation("NDH", "Dr", "rNH", "BTD,NDH->BTNH"),
    "kv_einsum": Factorisation("CKDH", "CDr", "CrKH", "BSD,CKDH->CBSKH"),
    "attn_vec_einsum": Factorisation("NHD", "NHr", "rD", "BTNH,NHD->BTD"),
    "gating_einsum": Factorisation("CDF", "CDr", "CrF", "BTD,CDF->CBTF"),
    "linear": Factorisation("FD", "Fr", "rD", "BTF,FD->BTD"),
}


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    """Which expert weights get adapters and how large they are.

    rank: r, the inner width of ``A·B``. alpha: the adapter's output is scaled by ``alpha / rank``.
    targets: a subset of ``LORA_TARGETS``. experts: expert names (``vlm``, ``tactile``, ``action``); empty means no
    adapters at all (the default). init_scale: ``A`` is drawn N(0, init_scale² / fan_in); ``B`` is zero.
    """

    rank: int = 16
    alpha: float = 16.0
    targets: tuple[str, ...] = LORA_TARGETS
    experts: tuple[str, ...] = ()
    init_scale: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "targets", tuple(self.targets))
        object.__setattr__(self, "experts", tuple(self.experts))
        object.__setattr__(self, "alpha", float(self.alpha))
        object.__setattr__(self, "init_scale", float(self.init_scale))
        if isinstance(self.rank, bool) or not isinstance(self.rank, int) or self.rank < 1:
            raise ValueError(f"lora.rank must be a positive integer, found {self.rank!r}")
        unknown = [t for t in self.targets if t not in LORA_TARGETS]
        if unknown or not self.targets:
            raise ValueError(
                f"lora.targets: expected a non-empty subset of {list(LORA_TARGETS)}, found {list(self.targets)}"
            )
        for name, values in (("targets", self.targets), ("experts", self.experts)):
            if len(set(values)) != len(values):
                raise ValueError(f"lora.{name} lists a name twice: {list(values)}")

    @property
    def active(self) -> bool:
        """True when some expert gets adapters."""
        return bool(self.experts)

    @property
    def scaling(self) -> float:
        """alpha / rank, the factor on the adapter's output."""
        return self.alpha / self.rank

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], base: LoRAConfig | None = None) -> LoRAConfig:
        """Build from a TOML/JSON table; the keys given replace those of ``base`` (default: the defaults)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown lora field(s) {unknown}; known fields: {sorted(names)}")
        return dataclasses.replace(base or cls(), **dict(d))


def factor_shapes(
    target: str, w_shape: tuple[int, ...], rank: int
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(lora_a shape, lora_b shape) for a base weight of ``target`` with shape ``w_shape`` (no layer axis)."""
    f = FACTORISATIONS[target]
    if len(w_shape) != len(f.w):
        raise ValueError(
            f"LoRA target {target}: expected a weight of rank {len(f.w)} ({f.w}), found {w_shape}"
        )
    size = dict(zip(f.w, w_shape)) | {RANK: rank}
    return tuple(size[c] for c in f.a), tuple(size[c] for c in f.b)


def _fan_in(target: str, w_shape: tuple[int, ...]) -> int:
    f = FACTORISATIONS[target]
    size = dict(zip(f.w, w_shape))
    return math.prod(size[c] for c in f.a if c != RANK and c not in f.b)


def init_factors(
    target: str, w_shape: tuple[int, ...], cfg: LoRAConfig, rngs: nnx.Rngs
) -> tuple[LoRAParam, LoRAParam]:
    """Fresh factors of one target: ``A`` ~ N(0, init_scale²/fan_in) and ``B`` = 0, float32."""
    shape_a, shape_b = factor_shapes(target, w_shape, cfg.rank)
    std = cfg.init_scale / math.sqrt(_fan_in(target, w_shape))
    a = std * jax.random.normal(rngs.params(), shape_a, jnp.float32)
    return LoRAParam(a), LoRAParam(jnp.zeros(shape_b, jnp.float32))


def adapter_output(target: str, x: jax.Array, a: jax.Array, b: jax.Array, scaling: float) -> jax.Array:
    """``scaling·(x·A)·B`` in x's dtype, shaped like the base layer's output for input ``x``.

    x: the base layer's input (e.g. [B, T, D] for ``q_einsum``); a, b: the factors (``factor_shapes``)."""
    f = FACTORISATIONS[target]
    x_in, _ = f.eqn.split("->")[0].split(",")
    out = f.eqn.split("->")[1]
    mid = "".join(c for c in x_in if c not in f.a) + "".join(c for c in f.a if c not in x_in)
    h = jnp.einsum(f"{x_in},{f.a}->{mid}", x, a.astype(x.dtype))
    y = jnp.einsum(f"{mid},{f.b}->{out}", h, b.astype(x.dtype))
    return y * jnp.asarray(scaling, x.dtype)


def delta_weight(target: str, a: jax.Array, b: jax.Array, scaling: float) -> jax.Array:
    """``scaling·A·B`` in the base weight's layout, float32; leading axes (the layer axis L) are kept.

    numpy factors give a numpy result (no JAX dispatch, for host-side merges); jax arrays a jax one (traceable)."""
    f = FACTORISATIONS[target]
    eqn = f"...{f.a},...{f.b}->...{f.w}"
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):  # a BLAS contraction over the rank axis
        prod = np.einsum(eqn, a.astype(np.float32), b.astype(np.float32), optimize=True)
        return prod * np.float32(scaling)
    prod = jnp.einsum(eqn, a.astype(jnp.float32), b.astype(jnp.float32), precision=jax.lax.Precision.HIGHEST)
    return prod * jnp.float32(scaling)


def _split_adapter_path(path: tuple[str, ...]) -> tuple[tuple[str, ...], str, str] | None:
    """(base weight path, target, factor name) of an adapter leaf path, or None for any other leaf.

    Einsum targets keep their factors beside ``w`` (``.../q_einsum/lora_a`` -> ``.../q_einsum/w``); MLP targets are
    plain parameters of ``mlp`` (``.../mlp/linear_lora_a`` -> ``.../mlp/linear``)."""
    last = path[-1]
    for name in ADAPTER_NAMES:
        if last == name and len(path) >= 2 and path[-2] in LORA_TARGETS:
            return (*path[:-1], "w"), path[-2], name
        if last.endswith("_" + name) and last[: -len(name) - 1] in LORA_TARGETS:
            target = last[: -len(name) - 1]
            return (*path[:-1], target), target, name
    return None


def is_adapter_path(path: str | tuple[str, ...]) -> bool:
    """True for a ``lora_a`` / ``lora_b`` leaf (slash path or key tuple)."""
    parts = tuple(path.split("/")) if isinstance(path, str) else tuple(path)
    return _split_adapter_path(parts) is not None


def merge_lora_params(params: Mapping[str, Any], cfg: LoRAConfig) -> dict[str, Any]:
    """Fold every adapter into its base weight: ``W + (alpha/rank)·A·B`` in float32; the adapters are dropped.

    params: the nested parameter dict of an adapted model: numpy leaves (merged on the host) or jax arrays
    (traceable: jit the call, one program instead of one dispatch per op). Returns the nested dict of the base
    model (every merged weight float32, other leaves unchanged). A factor without its partner or its base weight
    is an error naming the path."""
    flat = params_io.flatten(dict(params))
    factors: dict[tuple[str, ...], dict[str, Any]] = {}
    for path, leaf in flat.items():
        split = _split_adapter_path(path)
        if split is not None:
            base, target, name = split
            factors.setdefault(base, {"target": target})[name] = leaf
    out = {p: v for p, v in flat.items() if _split_adapter_path(p) is None}
    for base, f in factors.items():
        where = "/".join(base)
        missing = [n for n in ADAPTER_NAMES if n not in f]
        if missing:
            raise ValueError(
                f"LoRA adapter of {where}: {missing} missing (found {sorted(set(f) - {'target'})})"
            )
        if base not in out:
            raise ValueError(f"LoRA adapter without a base weight: no parameter {where}")
        delta = delta_weight(f["target"], f["lora_a"], f["lora_b"], cfg.scaling)
        w = (
            out[base].astype(np.float32)
            if isinstance(out[base], np.ndarray)
            else out[base].astype(jnp.float32)
        )
        if delta.shape != w.shape:
            raise ValueError(f"LoRA adapter of {where}: A·B has shape {delta.shape}, the weight {w.shape}")
        out[base] = w + delta
    return params_io.unflatten(out)


def adapter_paths(model: nnx.Module) -> set[str]:
    """Slash paths of every :class:`LoRAParam` of ``model`` (also works on an abstract ``nnx.eval_shape`` model)."""
    return {
        "/".join(str(k) for k in p) for p in params_io.flatten(nnx.to_pure_dict(nnx.state(model, LoRAParam)))
    }


def count_params(tree: Mapping[str, Any]) -> int:
    """Number of scalars in a nested dict of arrays / ShapeDtypeStructs."""
    return sum(math.prod(getattr(v, "shape", ())) for v in params_io.flatten(dict(tree)).values())
