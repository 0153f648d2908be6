"""Attention layouts as data.

A sequence is a concatenation of *segments* (image tokens, prompt, tactile slots, state token, action chunk, ...).
Every token carries a static block id and a per-example validity flag. A small boolean *block table*
``allow[q_block, k_block]`` says which blocks may attend to which; a token attends to another when its block may
attend to the other's block and both are valid. RoPE positions are the cumulative count of valid tokens.

openpi's ``make_attn_mask(input_mask, ar_mask)`` is the special case ``block = cumsum(ar_mask)`` with a
lower-triangular table (a block sees itself and every earlier block). FTP-1's layout adds a tactile block that only
sees itself, and the prefix never sees it:

    query \\ key | prefix | tactile | suffix
    prefix       |  yes   |   no    |   no
    tactile      |  no    |   yes   |   no
    suffix       |  yes   |   yes   |  block-causal
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ftp1_jax.shared import array_typing as at


@struct.dataclass
class Segment:
    """Tokens of one or more blocks: tokens [B, T, D], valid [B, T] bool, block ids [T] (static ints, a tuple)."""

    tokens: jax.Array
    valid: jax.Array
    blocks: tuple[int, ...] = struct.field(pytree_node=False)

    @classmethod
    @at.typecheck
    def create(
        cls, tokens: at.Float[at.Array, "b t d"], valid: at.Bool[at.Array, "b t"], blocks: Any
    ) -> Segment:
        """Build a segment, checking that tokens [B, T, D], valid [B, T] and blocks [T] agree."""
        blocks = tuple(int(b) for b in np.asarray(blocks).reshape(-1))
        if tokens.shape[:2] != valid.shape or len(blocks) != tokens.shape[1]:
            raise ValueError(
                f"segment shapes disagree: tokens {tokens.shape}, valid {valid.shape}, blocks of length {len(blocks)}"
            )
        return cls(tokens, valid, blocks)


def concat_layouts(segments: list[Segment]) -> Segment:
    """The layout (validity and blocks) of segments concatenated along the sequence axis.

    Segments of different experts have different widths, so the result carries no tokens (width 0).
    """
    valid = jnp.concatenate([s.valid for s in segments], axis=1)
    return Segment.create(
        jnp.zeros((*valid.shape, 0)),
        valid,
        np.concatenate([np.asarray(s.blocks, np.int32) for s in segments]),
    )


def blocks_from_ar_mask(ar_mask: np.ndarray | list[bool]) -> np.ndarray:
    """openpi's autoregressive flags -> block ids (a True starts a new block). [T] bool -> [T] int32."""
    return np.cumsum(np.asarray(ar_mask, dtype=np.int32)).astype(np.int32)


def causal_block_table(num_blocks: int) -> np.ndarray:
    """Lower-triangular table: block i sees blocks 0..i (openpi's cumsum rule). [nb, nb] bool."""
    return np.tril(np.ones((num_blocks, num_blocks), dtype=bool))


@at.typecheck
def make_attention_mask(
    q_blocks: Any,
    k_blocks: Any,
    q_valid: at.Bool[at.Array, "b t"],
    k_valid: at.Bool[at.Array, "b s"],
    table: at.Bool[np.ndarray, "nb nb2"],
) -> at.Bool[at.Array, "b t s"]:
    """Boolean attention mask [B, T, S] from block ids (q [T], k [S]), validity (q [B, T], k [B, S]) and a table."""
    q_blocks = np.asarray(q_blocks)
    k_blocks = np.asarray(k_blocks)
    needed = int(max(q_blocks.max(initial=0), k_blocks.max(initial=0))) + 1
    if table.shape[0] < needed or table.shape[1] < needed:
        raise ValueError(f"block table {table.shape} is too small for block ids up to {needed - 1}")
    allowed = jnp.asarray(table[q_blocks[:, None], k_blocks[None, :]])
    return allowed[None] & q_valid[:, :, None] & k_valid[:, None, :]


@at.typecheck
def positions_from_valid(
    valid: at.Bool[at.Array, "b t"], offset: at.Int[at.Array, " b"] | int = 0
) -> at.Int[at.Array, "b t"]:
    """RoPE positions: cumulative count of valid tokens minus one (plus ``offset`` [B] or scalar). [B, T] int32."""
    offset = jnp.asarray(offset)
    if offset.ndim == 1:
        offset = offset[:, None]
    return (jnp.cumsum(valid.astype(jnp.int32), axis=1) - 1 + offset).astype(jnp.int32)
