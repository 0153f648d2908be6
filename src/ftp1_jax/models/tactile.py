"""FTP-1's 48-slot tactile token assembly (Flax NNX): the bank of per-sensor encoders (``models/tactile_encoders.py``).

One encoder per tokenizer key ``f"{sensor}_{type}_{'_'.join(per_area_shape)}"`` (types ``image``,
``matrix``, ``state``, ``binary``), shared by every area, hand and domain with that key; image encoders
feed one shared T3 trunk + ``image_proj``. :class:`TactileEncoderBank` scatters the per-area tokens into
the 48 function-area slots (0-23 right hand, 24-47 left hand), adds the area embedding on valid slots,
applies ``unified_proj`` and re-zeroes invalid slots. See docs/tactile.md.

Pure-dict param tree of the bank (``nnx.to_pure_dict(nnx.state(bank, nnx.Param))``):

    encoders/<tokenizer key>/...            one subtree per key (layouts in each encoder's docstring)
    area_embedding/embedding                (48, D_t)
    unified_proj/norm/{scale,bias}          (D_t,)
    unified_proj/fc1/{kernel (D_t,D_t),bias}, unified_proj/fc2/{kernel,bias}
    shared_image_trunk/blocks/<i>/...       T3 trunk (see models/vit.py), only if some key is an image
    shared_image_trunk/norm/{scale,bias}
    shared_image_trunk/image_proj/{kernel (E,D_t),bias}
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ftp1_jax.embodiment.schema import TactileGroupSpec
from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.embodiment.schema import image_hwc
from ftp1_jax.embodiment.schema import parse_tactile_input_config
from ftp1_jax.embodiment.schema import unique_sensors
from ftp1_jax.embodiment.unified import NUM_TACTILE_SLOTS  # 2 hands x 24 areas; left ids +24
from ftp1_jax.models.tactile_encoders import ArrayEncoder
from ftp1_jax.models.tactile_encoders import BinaryEncoder
from ftp1_jax.models.tactile_encoders import SharedImageTrunk
from ftp1_jax.models.tactile_encoders import StateEncoder
from ftp1_jax.models.tactile_encoders import UnifiedProj
from ftp1_jax.models.vit import ViTGeometry

# --------------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TactileBankConfig:
    """Everything needed to build a :class:`TactileEncoderBank`.

    Defaults are FTP-1's released sizes (T3 medium: E 768, encoder depth 3, trunk depth 9, 12 heads).
    ``domains`` optionally keeps the ``tactile_input_config_file.json`` groups for key resolution.
    """

    token_dim: int
    specs: tuple[TactileSensor, ...]
    num_slots: int = NUM_TACTILE_SLOTS
    fourier_dim: int = 8
    fourier_min_period: float = 1e-3
    fourier_max_period: float = 1.0
    cnn_num_layers: int = 3
    patch_size: int = 16
    image_encoder: ViTGeometry = ViTGeometry(768, 3, 12, 3072)  # noqa: RUF009 (frozen)
    trunk: ViTGeometry = ViTGeometry(768, 9, 12, 3072)  # noqa: RUF009 (frozen)
    shared_trunk: bool = False  # build the shared image trunk even when no key is an image
    domains: Mapping[str, Mapping[str, TactileGroupSpec]] = dataclasses.field(
        default_factory=dict, hash=False, compare=False
    )

    def __post_init__(self):
        keys = [s.key for s in self.specs]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        if dup:
            raise ValueError(f"TactileBankConfig: duplicate tokenizer keys {dup}")

    @property
    def has_image(self) -> bool:
        return any(s.type == "image" for s in self.specs)

    @property
    def has_shared_trunk(self) -> bool:
        """Whether the bank holds ``shared_image_trunk`` (some image key, or ``shared_trunk=True``)."""
        return self.has_image or self.shared_trunk

    def spec(self, key: str) -> TactileSensor:
        """The sensor of tokenizer key ``key``."""
        for s in self.specs:
            if s.key == key:
                return s
        raise KeyError(f"unknown tactile tokenizer key {key!r}; this bank has {[s.key for s in self.specs]}")

    def resolve(self, domain: str, tactile_key: str, sensor: str | None = None) -> TactileGroupSpec:
        """The group ``tactile_key`` (e.g. ``right_tactile_gripper``) of ``domain``."""
        if domain not in self.domains:
            raise KeyError(f"unknown tactile domain {domain!r}; known: {sorted(self.domains)}")
        entries = self.domains[domain]
        if tactile_key not in entries:
            raise KeyError(f"domain {domain!r} has no tactile key {tactile_key!r}; it has {sorted(entries)}")
        entry = entries[tactile_key]
        if sensor is not None and entry.sensor.sensor != sensor:
            raise KeyError(
                f"domain {domain!r} tactile key {tactile_key!r}: config sensor {entry.sensor.sensor!r}, "
                f"batch names {sensor!r}"
            )
        return entry


def bank_config_from_tactile_input_config(
    config: Mapping[str, Any], *, token_dim: int, **overrides: Any
) -> TactileBankConfig:
    """Build a :class:`TactileBankConfig` from FTP-1's ``tactile_input_config_file.json`` content."""
    domains = parse_tactile_input_config(config)
    specs = unique_sensors(g.sensor for d in domains.values() for g in d.values())
    return TactileBankConfig(token_dim=token_dim, specs=specs, domains=domains, **overrides)


# --------------------------------------------------------------------------------------------------
# Bank
# --------------------------------------------------------------------------------------------------


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["values", "areas", "present"], meta_fields=["key"]
)
@dataclasses.dataclass(frozen=True)
class TactileGroup:
    """One tactile key of a batch: tokenizer key (static), values (B, N, *shape), areas (B, N) int32
    (left hand already +24), present (B,) bool. A pytree whose only leaves are the three arrays, so a
    ``{name: TactileGroup}`` dict can be passed straight through ``jax.jit``. The batch's values, not a
    description of a group (that is ``embodiment.schema.TactileGroupSpec``)."""

    key: str
    values: jax.Array
    areas: jax.Array
    present: jax.Array

    def __iter__(self):
        return iter((self.key, self.values, self.areas, self.present))


class TactileEncoderBank(nnx.Module):
    """All tactile tokenizers + area embedding + ``unified_proj`` + shared image trunk."""

    def __init__(self, config: TactileBankConfig, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs):
        self.config = config
        self.dtype = dtype
        d = config.token_dim
        fourier = dict(
            fourier_dim=config.fourier_dim,
            min_period=config.fourier_min_period,
            max_period=config.fourier_max_period,
        )
        encoders: dict[str, nnx.Module] = {}
        for spec in config.specs:
            if spec.type == "image":
                hw, chans, _ = image_hwc(spec.shape)
                geometry = config.image_encoder.with_image(hw, chans, config.patch_size)
                encoders[spec.key] = geometry.build_encoder(dtype=dtype, rngs=rngs)
            elif spec.type == "matrix":
                encoders[spec.key] = ArrayEncoder(
                    spec.shape, d, num_layers=config.cnn_num_layers, dtype=dtype, rngs=rngs, **fourier
                )
            elif spec.type == "state":
                if len(spec.shape) != 1:
                    raise ValueError(
                        f"state tactile key {spec.key}: per-area shape must be (D,), found {spec.shape}"
                    )
                encoders[spec.key] = StateEncoder(spec.shape[0], d, dtype=dtype, rngs=rngs, **fourier)
            else:
                if spec.shape != (1,):
                    raise ValueError(
                        f"binary tactile key {spec.key}: per-area shape must be (1,), found {spec.shape}"
                    )
                encoders[spec.key] = BinaryEncoder(d, dtype=dtype, rngs=rngs)
        self.encoders = nnx.Dict(encoders)
        self.area_embedding = nnx.Embed(config.num_slots, d, param_dtype=jnp.float32, rngs=rngs)
        self.unified_proj = UnifiedProj(d, dtype=dtype, rngs=rngs)
        if config.has_shared_trunk:
            g = config.trunk
            if g.width != config.image_encoder.width:
                raise ValueError(
                    f"TactileBankConfig: image encoder width {config.image_encoder.width} != trunk width {g.width}"
                )
            self.shared_image_trunk = SharedImageTrunk(
                width=g.width,
                depth=g.depth,
                num_heads=g.num_heads,
                mlp_dim=g.mlp_dim,
                token_dim=d,
                dtype=dtype,
                rngs=rngs,
            )
        else:
            self.shared_image_trunk = None

    # ---- per-key encoding -------------------------------------------------------------------------

    def _encoder(self, key: str, where: str) -> nnx.Module:
        if key not in self.encoders:
            raise KeyError(
                f"{where}: unknown tactile tokenizer key {key!r}; this bank has {sorted(self.encoders.keys())}"
            )
        return self.encoders[key]

    def vit_tokens(self, key: str, values: jax.Array) -> jax.Array:
        """Image key: values (B, N, *shape) -> per-sensor T3 ViT tokens (B, N, 1+P, E)."""
        spec = self.config.spec(key)
        _, _, layout = image_hwc(spec.shape)
        b, n = values.shape[:2]
        x = values.reshape(b * n, *spec.shape)
        if layout == "chw":
            x = jnp.transpose(x, (0, 2, 3, 1))
        elif layout == "hw":
            x = x[..., None]
        tokens = self._encoder(key, "vit_tokens")(x)
        return tokens.reshape(b, n, *tokens.shape[1:])

    def encode(self, key: str, values: jax.Array) -> jax.Array:
        """values (B, N, *per_area_shape) -> per-area tokens (B, N, D_t) (image: after trunk + proj)."""
        spec = self.config.spec(key)
        if tuple(values.shape[2:]) != spec.shape:
            raise ValueError(
                f"tactile key {key}: expected values (B, N, {', '.join(map(str, spec.shape))}), "
                f"found {tuple(values.shape)}"
            )
        b, n = values.shape[:2]
        if spec.type == "image":
            vit = self.vit_tokens(key, values)
            out = self.shared_image_trunk.project(vit.reshape(b * n, *vit.shape[2:]))
        else:
            out = self._encoder(key, "encode")(values.reshape(b * n, *spec.shape))
        return out.reshape(b, n, -1).astype(self.dtype)

    # ---- assembly ---------------------------------------------------------------------------------

    def scatter(self, groups: Mapping[str, TactileGroup | tuple]) -> tuple[jax.Array, jax.Array]:
        """Per-key tokens -> (slot tokens (B, S, D_t) before area embedding, valid (B, S) bool).

        Each encoder runs under ``lax.cond(any(present))``: a batch pays only for the sensors in it.
        Absent examples' tokens are replaced by zeros (``where``, so NaN garbage never leaks).
        """
        if not groups:
            raise ValueError("TactileEncoderBank: groups is empty (need at least one tactile group)")
        items = [(name, g if isinstance(g, TactileGroup) else TactileGroup(*g)) for name, g in groups.items()]
        b = items[0][1].values.shape[0]
        s, d = self.config.num_slots, self.config.token_dim
        tokens = jnp.zeros((b, s, d), self.dtype)
        valid = jnp.zeros((b, s), bool)
        for name, g in items:  # validate everything before any encoder runs
            self._encoder(g.key, f"group {name!r}")
            where = f"group {name!r} (key {g.key})"
            if g.values.shape[0] != b or g.areas.shape[0] != b or tuple(g.present.shape) != (b,):
                raise ValueError(
                    f"{where}: batch mismatch: values {tuple(g.values.shape)}, areas {tuple(g.areas.shape)}, "
                    f"present {tuple(g.present.shape)}; expected leading B={b} and present (B,)"
                )
            n = g.values.shape[1]
            if tuple(g.areas.shape) != (b, n):
                raise ValueError(f"{where}: areas must be (B, N)=({b}, {n}), found {tuple(g.areas.shape)}")
            spec = self.config.spec(g.key)
            if tuple(g.values.shape[2:]) != spec.shape:
                raise ValueError(
                    f"{where}: expected values (B, N, {', '.join(map(str, spec.shape))}), found {tuple(g.values.shape)}"
                )
            if not isinstance(g.areas, jax.core.Tracer):  # concrete ids: check the range eagerly
                a = np.asarray(g.areas)
                if a.size and (a.min() < 0 or a.max() >= s):
                    raise ValueError(
                        f"{where}: area ids must be in [0, {s}), found {sorted(set(a.ravel().tolist()))}"
                    )
        for _, g in items:
            n = g.values.shape[1]
            present = jnp.asarray(g.present, bool)
            zeros = jnp.zeros((b, n, d), self.dtype)
            encoded = jax.lax.cond(
                jnp.any(present),
                lambda v, key=g.key: self.encode(key, v),
                lambda v, z=zeros: z,
                g.values,
            )
            encoded = jnp.where(present[:, None, None], encoded, 0)
            # absent examples (and, under jit, ids outside [0, S), which are checked eagerly otherwise)
            # scatter to the out-of-range slot S, which mode="drop" discards
            areas = jnp.asarray(g.areas, jnp.int32)
            areas = jnp.where(present[:, None] & (areas >= 0) & (areas < s), areas, s)
            rows = jnp.broadcast_to(jnp.arange(b)[:, None], (b, n))
            tokens = tokens.at[rows, areas].set(encoded, mode="drop")
            valid = valid.at[rows, areas].set(True, mode="drop")
        return tokens, valid

    def assemble(self, tokens: jax.Array, valid: jax.Array) -> jax.Array:
        """(B, S, D_t) scattered tokens -> + area embedding on valid slots (the ``pre_unified`` input)."""
        emb = self.area_embedding.embedding[...].astype(self.dtype)
        return tokens + jnp.where(valid[..., None], emb[None], 0)

    def __call__(self, groups: Mapping[str, TactileGroup | tuple]) -> tuple[jax.Array, jax.Array]:
        """groups {name: (key, values (B,N,*shape), areas (B,N) int, present (B,) bool)} ->
        (tokens (B, 48, D_t), valid (B, 48) bool); invalid slots are exactly 0."""
        tokens, valid = self.scatter(groups)
        out = self.unified_proj(self.assemble(tokens, valid))
        return jnp.where(valid[..., None], out, 0).astype(self.dtype), valid


def groups_from_batch(
    config: TactileBankConfig,
    domain: str,
    tactiles: Mapping[str, Any],
    areas: Mapping[str, Any],
    present: Any | None = None,
) -> dict[str, TactileGroup]:
    """FTP-1-style batch dicts -> bank groups.

    tactiles[tactile_key] (B, T=1, N, *shape) (or (B, N, *shape)), areas[tactile_key] (B, N) int;
    present (B,) bool (default all True). The tokenizer key comes from ``config.domains[domain]``.
    """
    groups: dict[str, TactileGroup] = {}
    for tactile_key, values in tactiles.items():
        entry = config.resolve(domain, tactile_key)
        values = jnp.asarray(values)
        shape = entry.sensor.shape
        if values.ndim == len(shape) + 3:
            if values.shape[1] != 1:
                raise NotImplementedError(
                    f"tactile key {tactile_key}: history T={values.shape[1]} > 1 is not supported (FTP-1 "
                    "releases T=1); see docs/tactile.md"
                )
            values = values[:, 0]
        if tuple(values.shape[2:]) != shape or values.ndim != len(shape) + 2:
            raise ValueError(
                f"tactile key {tactile_key} (domain {domain}): expected (B, [1,] N, {shape}), "
                f"found {tuple(values.shape)}"
            )
        if tactile_key not in areas:
            raise KeyError(f"tactile key {tactile_key}: no function areas given")
        a = jnp.asarray(areas[tactile_key], jnp.int32)
        b = values.shape[0]
        p = jnp.ones((b,), bool) if present is None else jnp.asarray(present, bool)
        groups[tactile_key] = TactileGroup(entry.sensor.key, values, a, p)
    return groups
