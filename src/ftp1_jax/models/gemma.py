"""Multi-expert Gemma transformer in Flax NNX.

N token streams ("experts") share one attention per layer: every expert projects its own tokens to q/k/v with its
own weights, the streams are concatenated along the sequence, one softmax runs over everything (under a boolean
mask built from an attention layout, see ``attention.py``), and the result is split back so that each expert applies
its own output projection, norms and MLP. This is openpi's pi0 transformer (and FTP-1's three-expert variant) as one
code path whose number of experts is a list length.

Einsum axis letters (as openpi/big_vision use them):
  B batch, T query length, S key/value length, N query heads, K key/value heads, G query heads per kv head,
  H head dim, D width ("features"), F mlp hidden width, L layers.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import einops
import jax
import jax.numpy as jnp
from flax import nnx

from ftp1_jax.models import lora as lora_lib
from ftp1_jax.models.layer_stack import make_stacked
from ftp1_jax.models.layer_stack import scan_stacked
from ftp1_jax.shared import array_typing as at

PALIGEMMA_VOCAB_SIZE = 257_152
BIG_NEG = -2.3819763e38  # masked logit value used by openpi / gemma


@dataclasses.dataclass(frozen=True, slots=True)
class GemmaConfig:
    """Geometry of one expert. Experts sharing an attention must agree on depth, heads, kv heads and head_dim."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self) -> None:
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"num_heads={self.num_heads} is not a multiple of num_kv_heads={self.num_kv_heads}"
            )


GEMMA_VARIANTS: dict[str, GemmaConfig] = {
    "dummy": GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
    "gemma_small": GemmaConfig(width=512, depth=18, mlp_dim=2048, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_300m": GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_2b": GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
}


def get_gemma_config(variant: str | GemmaConfig | dict) -> GemmaConfig:
    """Resolve a variant name (``dummy``, ``gemma_small``, ``gemma_300m``, ``gemma_2b``) or an explicit geometry."""
    if isinstance(variant, GemmaConfig):
        return variant
    if isinstance(variant, dict):
        return GemmaConfig(**variant)
    try:
        return GEMMA_VARIANTS[variant]
    except KeyError:
        raise ValueError(
            f"unknown Gemma variant {variant!r}; expected one of {sorted(GEMMA_VARIANTS)}"
        ) from None


@dataclasses.dataclass(frozen=True, slots=True)
class ExpertSpec:
    """One expert stream: a name (used in parameter paths), its geometry and its norm kind.

    ``adarms_cond_dim`` set means every norm of this expert is adaptive (scale/shift/gate from a condition vector of
    that width, zero-initialised), as pi0.5's and FTP-1's action expert; ``None`` means plain RMSNorm.
    ``lora`` set gives this expert's ``lora.targets`` LoRA adapters (``lora.py``).
    """

    name: str
    config: GemmaConfig
    adarms_cond_dim: int | None = None
    lora: lora_lib.LoRAConfig | None = None

    def lora_for(self, target: str) -> lora_lib.LoRAConfig | None:
        """This expert's LoRA config when ``target`` is adapted, else None."""
        return self.lora if self.lora is not None and target in self.lora.targets else None


class Einsum(nnx.Module):
    """A weight ``w`` of a fixed shape applied with an einsum equation; computed in the input dtype.

    With ``lora`` (and ``target``, a name of ``lora.LORA_TARGETS``) it also holds the factors ``lora_a`` / ``lora_b``
    and adds their output; the equation must then have the target's layout (``lora.FACTORISATIONS``)."""

    def __init__(
        self,
        shape: tuple[int, ...],
        init: nnx.Initializer,
        *,
        rngs: nnx.Rngs,
        lora: lora_lib.LoRAConfig | None = None,
        target: str | None = None,
    ):
        self.w = nnx.Param(init(rngs.params(), shape, jnp.float32))
        self.target = target
        self.lora_scaling = None if lora is None else lora.scaling
        if lora is not None:
            if target not in lora_lib.LORA_TARGETS:
                raise ValueError(
                    f"Einsum: LoRA target must be one of {lora_lib.LORA_TARGETS}, found {target!r}"
                )
            self.lora_a, self.lora_b = lora_lib.init_factors(target, shape, lora, rngs)

    def __call__(self, eqn: str, x: jax.Array) -> jax.Array:
        y = jnp.einsum(eqn, x, self.w[...].astype(x.dtype))
        if self.lora_scaling is None:
            return y
        return y + lora_lib.adapter_output(
            self.target, x, self.lora_a[...], self.lora_b[...], self.lora_scaling
        )


class RMSNorm(nnx.Module):
    """RMSNorm ``x * rsqrt(mean(x²) + 1e-6) * (1 + scale)`` in float32, or its adaptive form.

    Adaptive (``cond_dim`` given): no scale; ``modulation`` (zero-init Linear cond_dim -> 3·D) gives (scale, shift,
    gate); output ``x̂·(1 + scale) + shift`` and the gate for the residual branch.
    """

    def __init__(self, width: int, cond_dim: int | None, *, rngs: nnx.Rngs):
        self.adaptive = cond_dim is not None
        if self.adaptive:
            self.modulation = nnx.Linear(
                cond_dim,
                3 * width,
                kernel_init=nnx.initializers.zeros,
                bias_init=nnx.initializers.zeros,
                rngs=rngs,
            )
        else:
            self.scale = nnx.Param(jnp.zeros((width,), jnp.float32))

    @at.typecheck
    def modulate(self, cond: at.Float[at.Array, "*e c"], dtype: Any) -> at.Float[at.Array, "*e m"]:
        """The adaptive norm's (scale | shift | gate) in ``dtype``: cond [..., C] -> [..., 3·D]."""
        kernel = self.modulation.kernel[...].astype(dtype)
        bias = self.modulation.bias[...].astype(dtype)
        return cond.astype(dtype) @ kernel + bias

    @at.typecheck
    def __call__(
        self,
        x: at.Float[at.Array, "b t d"],
        cond: at.Float[at.Array, "b c"] | None,
        *,
        modulation: at.Float[at.Array, "b m"] | None = None,
    ) -> tuple[at.Float[at.Array, "b t d"], at.Float[at.Array, "b 1 d"] | None]:
        """x: [B, T, D]; cond: [B, C] or None. Returns (normed [B, T, D] in x.dtype, gate [B, 1, D] or None).

        ``modulation`` [B, 3·D]: this norm's ``modulate(cond, x.dtype)`` computed beforehand (then ``cond`` is unused).
        """
        dtype = x.dtype
        var = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
        normed = x * jnp.reciprocal(jnp.sqrt(var + 1e-6))
        if not self.adaptive:
            return (normed * (1 + self.scale[...])).astype(dtype), None
        if modulation is None:
            if cond is None:
                raise ValueError(
                    "adaptive RMSNorm needs a condition vector (adarms_cond) or a precomputed modulation for this "
                    "expert; got neither"
                )
            modulation = self.modulate(cond, dtype)
        scale, shift, gate = jnp.split(modulation.astype(dtype)[:, None, :], 3, axis=-1)
        return (normed * (1 + scale) + shift).astype(dtype), gate


class FeedForward(nnx.Module):
    """Gated-GELU MLP: ``(gelu(x·W0) * (x·W1)) · W_linear`` with ``gating_einsum`` of shape (2, D, F).

    ``lora_gating`` / ``lora_linear`` add LoRA factors beside the weights (``gating_einsum_lora_a``, ...)."""

    def __init__(
        self,
        width: int,
        hidden: int,
        *,
        rngs: nnx.Rngs,
        lora_gating: lora_lib.LoRAConfig | None = None,
        lora_linear: lora_lib.LoRAConfig | None = None,
    ):
        init = nnx.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0,))
        self.gating_einsum = nnx.Param(init(rngs.params(), (2, width, hidden), jnp.float32))
        self.linear = nnx.Param(nnx.initializers.lecun_normal()(rngs.params(), (hidden, width), jnp.float32))
        self.gating_scaling = None if lora_gating is None else lora_gating.scaling
        self.linear_scaling = None if lora_linear is None else lora_linear.scaling
        if lora_gating is not None:
            self.gating_einsum_lora_a, self.gating_einsum_lora_b = lora_lib.init_factors(
                "gating_einsum", (2, width, hidden), lora_gating, rngs
            )
        if lora_linear is not None:
            self.linear_lora_a, self.linear_lora_b = lora_lib.init_factors(
                "linear", (hidden, width), lora_linear, rngs
            )

    @at.typecheck
    def __call__(self, x: at.Float[at.Array, "b t d"]) -> at.Float[at.Array, "b t d"]:
        """x: [B, T, D] -> [B, T, D]."""
        w = self.gating_einsum[...].astype(x.dtype)
        gate, up = jnp.dot(x, w[0]), jnp.dot(x, w[1])
        if self.gating_scaling is not None:
            delta = lora_lib.adapter_output(
                "gating_einsum",
                x,
                self.gating_einsum_lora_a[...],
                self.gating_einsum_lora_b[...],
                self.gating_scaling,
            )
            gate, up = gate + delta[0], up + delta[1]
        activations = jax.nn.gelu(gate) * up
        out = jnp.dot(activations, self.linear[...].astype(x.dtype))
        if self.linear_scaling is not None:
            out = out + lora_lib.adapter_output(
                "linear", activations, self.linear_lora_a[...], self.linear_lora_b[...], self.linear_scaling
            )
        return out


class ExpertLayer(nnx.Module):
    """One expert's weights in one layer: norms, q/kv/out projections, MLP."""

    def __init__(self, spec: ExpertSpec, *, rngs: nnx.Rngs):
        c = spec.config
        self.pre_attention_norm = RMSNorm(c.width, spec.adarms_cond_dim, rngs=rngs)
        self.q_einsum = Einsum(
            (c.num_heads, c.width, c.head_dim),
            nnx.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0,)),
            rngs=rngs,
            lora=spec.lora_for("q_einsum"),
            target="q_einsum",
        )
        self.kv_einsum = Einsum(
            (2, c.num_kv_heads, c.width, c.head_dim),
            nnx.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0, 1)),
            rngs=rngs,
            lora=spec.lora_for("kv_einsum"),
            target="kv_einsum",
        )
        self.attn_vec_einsum = Einsum(
            (c.num_heads, c.head_dim, c.width),
            nnx.initializers.lecun_normal(in_axis=(-3, -2), out_axis=-1),
            rngs=rngs,
            lora=spec.lora_for("attn_vec_einsum"),
            target="attn_vec_einsum",
        )
        self.pre_ffw_norm = RMSNorm(c.width, spec.adarms_cond_dim, rngs=rngs)
        self.mlp = FeedForward(
            c.width,
            c.mlp_dim,
            rngs=rngs,
            lora_gating=spec.lora_for("gating_einsum"),
            lora_linear=spec.lora_for("linear"),
        )


@at.typecheck
def apply_rope(
    x: at.Float[at.Array, "b t n hd"], positions: at.Int[at.Array, "b t"], max_wavelength: float = 10_000.0
) -> at.Float[at.Array, "b t n hd"]:
    """RoPE with split halves. x: [B, T, N, H]; positions: [B, T] int. Computed in float32, returned in x.dtype."""
    freq_exponents = (2.0 / x.shape[-1]) * jnp.arange(x.shape[-1] // 2, dtype=jnp.float32)
    timescale = max_wavelength**freq_exponents
    radians = positions[..., None].astype(jnp.float32) / timescale[None, None, :]
    radians = radians[..., None, :]
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


@at.typecheck
def attention_weights_einsum(
    q: at.Float[at.Array, "b t n hd"],
    k: at.Float[at.Array, "b s k hd"],
    v: at.Float[at.Array, "b s k hd"],
    mask: at.Bool[at.Array, "b t s"],
) -> at.Float[at.Array, "b t n hd"]:
    """Grouped-query attention as openpi computes it (fp32 logits, big-negative masking, fp32 softmax).

    q: [B, T, N, H] (already scaled); k, v: [B, S, K, H]; mask: [B, T, S] bool. Returns [B, T, N, H].
    """
    num_kv = k.shape[2]
    q = einops.rearrange(q, "B T (K G) H -> B T K G H", K=num_kv)
    logits = jnp.einsum("BTKGH,BSKH->BKGTS", q, k, preferred_element_type=jnp.float32)
    masked = jnp.where(mask[:, None, None, :, :], logits, BIG_NEG)
    probs = jax.nn.softmax(masked, axis=-1).astype(v.dtype)
    encoded = jnp.einsum("BKGTS,BSKH->BTKGH", probs, v)
    return einops.rearrange(encoded, "B T K G H -> B T (K G) H")


ATTENTION_IMPLS = ("einsum", "xla", "cudnn")


@at.typecheck
def attention_fused(
    q: at.Float[at.Array, "b t n hd"],
    k: at.Float[at.Array, "b s k hd"],
    v: at.Float[at.Array, "b s k hd"],
    mask: at.Bool[at.Array, "b t s"],
    implementation: str,
) -> at.Float[at.Array, "b t n hd"]:
    """The same attention through ``jax.nn.dot_product_attention`` (``xla`` or the fused ``cudnn`` kernel).

    q [B, T, N, H] (already scaled), k/v [B, S, K, H], mask [B, T, S]. Query rows with no visible key (padding) are
    set to zero so that no kernel-specific value (cuDNN may return NaN there) reaches later layers.
    """
    out = jax.nn.dot_product_attention(q, k, v, mask=mask[:, None], scale=1.0, implementation=implementation)
    return jnp.where(jnp.any(mask, axis=-1)[:, :, None, None], out, 0).astype(v.dtype)


def _gated_residual(x: jax.Array, y: jax.Array, gate: jax.Array | None) -> jax.Array:
    return x + y if gate is None else x + y * gate


class Block(nnx.Module):
    """One transformer layer over all experts (weights per expert, attention shared)."""

    def __init__(self, experts: Sequence[ExpertSpec], *, attention_impl: str = "einsum", rngs: nnx.Rngs):
        if attention_impl not in ATTENTION_IMPLS:
            raise ValueError(f"unknown attention_impl {attention_impl!r}; expected one of {ATTENTION_IMPLS}")
        self.attention_impl = attention_impl
        self.expert_names = tuple(e.name for e in experts)
        self.head_dim = experts[0].config.head_dim
        self.experts = nnx.Dict({e.name: ExpertLayer(e, rngs=rngs) for e in experts})

    @at.typecheck
    def __call__(
        self,
        xs: Sequence[at.Float[at.Array, "b _ _"] | None],
        positions: at.Int[at.Array, "b t"],
        mask: at.Bool[at.Array, "b t s"],
        conds: Sequence[at.Float[at.Array, "b _"] | None],
        kv_cache: tuple[at.Float[at.Array, "b c k hd"], at.Float[at.Array, "b c k hd"]] | None,
        modulations: Sequence[at.Float[at.Array, "b 2 _"] | None] | None = None,
    ) -> tuple[
        list[at.Float[at.Array, "b _ _"] | None],
        tuple[at.Float[at.Array, "b s k hd"], at.Float[at.Array, "b s k hd"]],
    ]:
        """xs: per expert [B, T_i, D_i] or None; positions [B, T]; mask [B, T, S]; kv_cache ([B, S_c, K, H] x2);
        modulations: per expert None or this layer's precomputed adaRMS modulations [B, 2, 3·D_i] (pre-attention,
        pre-MLP; see ``AdaModulation``), used instead of that expert's condition.

        Returns the new per-expert streams and this layer's (k, v) over cache + new tokens, [B, S, K, H].
        """
        layers = [self.experts[name] for name in self.expert_names]
        mods = list(modulations) if modulations is not None else [None] * len(layers)
        qs, ks, vs, gates = [], [], [], []
        for layer, x, cond, mod in zip(layers, xs, conds, mods):
            if x is None:
                gates.append(None)
                continue
            normed, gate = layer.pre_attention_norm(x, cond, modulation=None if mod is None else mod[:, 0])
            gates.append(gate)
            qs.append(layer.q_einsum("BTD,NDH->BTNH", normed))
            k, v = layer.kv_einsum("BSD,2KDH->2BSKH", normed)
            ks.append(k)
            vs.append(v)
        q, k, v = (jnp.concatenate(parts, axis=1) for parts in (qs, ks, vs))
        q = apply_rope(q, positions) * jnp.asarray(self.head_dim**-0.5, q.dtype)
        k = apply_rope(k, positions)
        if kv_cache is not None:
            k = jnp.concatenate([kv_cache[0].astype(k.dtype), k], axis=1)
            v = jnp.concatenate([kv_cache[1].astype(v.dtype), v], axis=1)
        if mask.shape != (q.shape[0], q.shape[1], k.shape[1]):
            raise ValueError(
                f"attention mask has shape {mask.shape}; expected (B, T, S) = {q.shape[:2] + k.shape[1:2]}"
            )
        if self.attention_impl == "einsum":
            encoded = attention_weights_einsum(q, k, v, mask)
        else:
            encoded = attention_fused(q, k, v, mask, self.attention_impl)

        out: list[jax.Array | None] = []
        start = 0
        for layer, x, gate, cond, mod in zip(layers, xs, gates, conds, mods):
            if x is None:
                out.append(None)
                continue
            end = start + x.shape[1]
            attn_out = layer.attn_vec_einsum("BTNH,NHD->BTD", encoded[:, start:end])
            start = end
            x = _gated_residual(x, attn_out, gate)
            normed, ffw_gate = layer.pre_ffw_norm(x, cond, modulation=None if mod is None else mod[:, 1])
            out.append(_gated_residual(x, layer.mlp(normed), ffw_gate))
        return out, (k, v)


class Embedder(nnx.Module):
    """Token embedding (expert 0 only), scaled by sqrt(width); ``decode`` is the tied output projection."""

    def __init__(self, vocab_size: int, width: int, *, rngs: nnx.Rngs):
        self.input_embedding = nnx.Param(
            nnx.initializers.normal()(rngs.params(), (vocab_size, width), jnp.float32)
        )

    @at.typecheck
    def encode(self, tokens: at.Int[at.Array, "b t"]) -> at.Float[at.Array, "b t d"]:
        """tokens: [B, T] int -> [B, T, D] float32."""
        x = self.input_embedding[...][(tokens,)]
        return x * jnp.sqrt(self.input_embedding.shape[-1]).astype(x.dtype)

    @at.typecheck
    def decode(self, x: at.Float[at.Array, "b t d"]) -> at.Float[at.Array, "b t v"]:
        """x: [B, T, D] -> logits [B, T, V]."""
        return jnp.dot(x, self.input_embedding[...].T.astype(x.dtype))


KVCache = tuple[jax.Array, jax.Array]  # ([L, B, S, K, H], [L, B, S, K, H])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AdaModulation:
    """Every adaptive norm's (scale | shift | gate) of one expert, computed from its condition ahead of time
    (``Transformer.ada_modulation``): ``layers`` [L, *E, 2, 3·D] (axis -2: pre-attention, pre-MLP norm) and
    ``final`` [*E, 3·D] (the final norm), where *E are the condition's leading axes ([B], or [steps, B]).
    """

    layers: jax.Array
    final: jax.Array

    def index(self, i: jax.Array | int) -> AdaModulation:
        """Entry ``i`` of the first of the *E axes (e.g. one sampler step of [steps, B]): layers [L, ..., 2, 3·D]."""
        return AdaModulation(self.layers[:, i], self.final[i])


class Transformer(nnx.Module):
    """Multi-expert Gemma: embedder (expert 0), ``depth`` stacked layers (leading axis L), one final norm per expert.

    Call with one embedded stream per expert (``None`` skips it), positions [B, T], a boolean mask [B, T, S], per-expert
    adaRMS conditions and an optional KV cache of earlier tokens; returns per-expert outputs and the KV cache of
    everything attended to in this call.
    """

    def __init__(
        self,
        experts: Sequence[ExpertSpec],
        *,
        vocab_size: int = PALIGEMMA_VOCAB_SIZE,
        dtype: str = "float32",
        remat_policy: str = "nothing_saveable",
        attention_impl: str = "einsum",
        rngs: nnx.Rngs,
    ):
        if not experts:
            raise ValueError("Transformer needs at least one expert")
        first = experts[0].config
        for e in experts:
            c = e.config
            if (c.depth, c.num_heads, c.num_kv_heads, c.head_dim) != (
                first.depth,
                first.num_heads,
                first.num_kv_heads,
                first.head_dim,
            ):
                raise ValueError(
                    f"expert {e.name!r} has depth/heads/kv_heads/head_dim "
                    f"{(c.depth, c.num_heads, c.num_kv_heads, c.head_dim)}, but experts sharing attention must match "
                    f"expert {experts[0].name!r}: {(first.depth, first.num_heads, first.num_kv_heads, first.head_dim)}"
                )
        if len({e.name for e in experts}) != len(experts):
            raise ValueError(f"expert names must be unique: {[e.name for e in experts]}")
        self.specs = tuple(experts)
        self.dtype = dtype
        self.remat_policy = remat_policy
        self.embedder = Embedder(vocab_size, first.width, rngs=rngs)
        self.layers = make_stacked(
            lambda r: Block(experts, attention_impl=attention_impl, rngs=r), first.depth, rngs
        )
        self.final_norms = nnx.Dict(
            {e.name: RMSNorm(e.config.width, e.adarms_cond_dim, rngs=rngs) for e in experts}
        )

    @property
    def expert_names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.specs)

    @at.typecheck
    def embed(self, tokens: at.Int[at.Array, "b t"]) -> at.Float[at.Array, "b t d"]:
        """tokens: [B, T] int32 -> [B, T, D0] in the compute dtype."""
        return self.embedder.encode(tokens).astype(self.dtype)

    @at.typecheck
    def ada_modulation(self, name: str, cond: at.Float[at.Array, "*e c"]) -> AdaModulation:
        """Expert ``name``'s adaRMS modulations for condition(s) cond [*E, C], in the compute dtype: one matmul per
        norm kind over all layers (what every norm would compute from ``cond``, see ``RMSNorm.modulate``)."""
        spec = next((e for e in self.specs if e.name == name), None)
        if spec is None or spec.adarms_cond_dim is None:
            raise ValueError(
                f"ada_modulation: expert {name!r} has no adaptive norms; adaptive experts: "
                f"{[e.name for e in self.specs if e.adarms_cond_dim is not None]}"
            )
        if cond.shape[-1] != spec.adarms_cond_dim:
            raise ValueError(
                f"ada_modulation: expert {name!r} takes conditions of width {spec.adarms_cond_dim}, found shape "
                f"{cond.shape}"
            )
        c = cond.astype(self.dtype)
        per_layer = []
        for norm in (self.layers.experts[name].pre_attention_norm, self.layers.experts[name].pre_ffw_norm):
            kernel = norm.modulation.kernel[...].astype(self.dtype)  # [L, C, 3D]
            bias = norm.modulation.bias[...].astype(self.dtype)  # [L, 3D]
            bias = bias.reshape(bias.shape[:1] + (1,) * (c.ndim - 1) + bias.shape[1:])
            per_layer.append(jnp.einsum("...c,lcd->l...d", c, kernel) + bias)
        final = self.final_norms[name].modulate(cond, self.dtype)
        return AdaModulation(jnp.stack(per_layer, axis=-2), final)

    @at.typecheck
    def __call__(
        self,
        embedded: Sequence[at.Float[at.Array, "b _ _"] | None],
        positions: at.Int[at.Array, "b t"],
        mask: at.Bool[at.Array, "b t s"],
        adarms_cond: Sequence[at.Float[at.Array, "b _"] | None] | None = None,
        *,
        kv_cache: tuple[at.Float[at.Array, "l b c k hd"], at.Float[at.Array, "l b c k hd"]] | None = None,
        modulations: Sequence[AdaModulation | None] | None = None,
    ) -> tuple[
        list[at.Float[at.Array, "b _ _"] | None],
        tuple[at.Float[at.Array, "l b s k hd"], at.Float[at.Array, "l b s k hd"]],
    ]:
        """embedded: per expert [B, T_i, D_i] or None; positions: [B, T]; mask: [B, T, S] with S = cache + T;
        modulations: per expert None or its ``ada_modulation`` (layers [L, B, 2, 3·D], final [B, 3·D]), which
        replaces that expert's ``adarms_cond``.

        Returns (per-expert outputs after the final norm, KV cache ([L, B, S, K, H], [L, B, S, K, H])).
        """
        if len(embedded) != len(self.specs):
            raise ValueError(
                f"got {len(embedded)} token streams for {len(self.specs)} experts {self.expert_names}"
            )
        conds = list(adarms_cond) if adarms_cond is not None else [None] * len(self.specs)
        mods = list(modulations) if modulations is not None else [None] * len(self.specs)
        if len(mods) != len(self.specs):
            raise ValueError(f"got {len(mods)} modulations for {len(self.specs)} experts {self.expert_names}")
        layer_mods = [None if m is None else m.layers for m in mods]
        xs = [None if e is None else e.astype(self.dtype) for e in embedded]
        xs, new_cache = scan_stacked(
            self.layers,
            lambda block, carry, per_layer: block(carry, positions, mask, conds, per_layer[0], per_layer[1]),
            xs,
            (kv_cache, layer_mods),
            remat_policy=self.remat_policy,
        )
        outs = [
            None
            if x is None
            else self.final_norms[spec.name](x, cond, modulation=None if m is None else m.final)[0]
            for spec, x, cond, m in zip(self.specs, xs, conds, mods)
        ]
        return outs, new_cache
