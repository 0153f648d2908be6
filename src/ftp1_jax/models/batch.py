"""Host-side work on the data pipeline's batch dict: the prompt tokenisation and the batch-against-model check
(the batch -> ``Observation`` functions are ``models/observation.py``'s).

The trainer's batch (``docs/data.md``, "the trainer's form") is a flat dict of arrays with R rows: ``state``
(R, T, 120), ``actions`` / ``action_mask`` (R, H, 120), ``images/<cam>`` (R, h, w, 3) uint8 + ``image_masks/<cam>``,
``tactile/<K>`` (R, T, N_K, *D) + ``tactile_area/<K>`` (R, N_K, -1 = padding) + ``tactile_present/<K>`` (R,) per
tokenizer key K, and the prompt as ``tokenized_prompt`` / ``tokenized_prompt_mask`` (R, L), which
``tokenize_batch`` adds on the host from the ``prompt`` strings.

Image tactile may arrive as raw uint8 (the loader's ``tactile_images_on_device`` mode, the default for
training) with ``tactile_affine/<K>`` (R, 2, C) and ``tactile_clip/<K>`` (R,): the normalisation
``clip(x * scale + offset, -clip, clip)`` then runs here, inside the jitted step, and padded area slots
stay zero exactly as the host-normalised batch has them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ftp1_jax.embodiment.schema import TactileSensor
from ftp1_jax.models.config import ModelConfig


def check_batch_fits_model(batch: Mapping[str, Any], cfg: ModelConfig) -> None:
    """Host-side check of a trainer batch against the model, before anything is compiled.

    The action layout (``actions`` (R, H, A) with A = ``model.action_dim``, H = ``model.action_horizon``) and the
    tactile encoders: every ``tactile/<K>`` of the batch needs an encoder with key K in ``model.tactile_sensors``,
    and every encoder needs ``tactile_present/<K>`` in the batch. Raises ValueError naming the field to change."""
    actions = np.shape(batch["actions"]) if "actions" in batch else None
    if actions is None or len(actions) != 3:
        raise ValueError(f"batch 'actions': expected (rows, horizon, action_dim), found {actions}")
    if actions[2] != cfg.action_dim:
        raise ValueError(
            f"wrong action layout: the data's actions are {actions[2]}-D (batch 'actions' {actions}), the model's "
            f"model.action_dim is {cfg.action_dim}. FTP-1's data is in the unified 120-D action space "
            "(docs/data.md): set model.action_dim = 120; a checkpoint with another width (pi0.5's 32) needs "
            'init.reinit = ["^action_in_proj/", "^action_out_proj/"] as configs/train/pi05.toml has'
        )
    if actions[1] != cfg.action_horizon:
        raise ValueError(
            f"the data's action chunks are {actions[1]} steps (data.action_horizon), the model predicts "
            f"{cfg.action_horizon} (model.action_horizon); set both to the same value"
        )
    if not cfg.has_tactile:
        return
    model_keys = {s.key: s for s in cfg.tactile_sensors}
    problems = []
    for name in sorted(k for k in batch if k.startswith("tactile/")):
        key = name.split("/", 1)[1]
        if key in model_keys:
            continue
        shape = tuple(int(d) for d in np.shape(batch[name])[3:])  # (R, T, N, *D)
        try:
            found = TactileSensor.from_key(key, shape)
        except ValueError as err:
            problems.append(f"the data's {name} names no sensor: {err}")
            continue
        sensor, ttype = found.sensor, found.type
        same = [s for s in cfg.tactile_sensors if s.sensor == sensor]
        entry = f'{{ sensor = "{sensor}", type = "{ttype}", shape = {list(shape)} }}'
        if same:
            have = ", ".join(f"type {s.type!r} shape {list(s.shape)}" for s in same)
            problems.append(
                f"sensor shape mismatch for {sensor}: the data has type {ttype!r} with per-area shape "
                f"{list(shape)} (tokenizer key {key}), model.tactile_sensors has {have}; use {entry}"
            )
        else:
            problems.append(
                f"the data has sensor {sensor} ({ttype}, per-area shape {list(shape)}, tokenizer key {key}) but "
                f"the model has no encoder for it; add {entry} to model.tactile_sensors"
            )
    for key in sorted(model_keys):
        if f"tactile_present/{key}" not in batch:
            s = model_keys[key]
            problems.append(
                f"model.tactile_sensors lists {s.sensor} ({s.type}, shape {list(s.shape)}, key {key}) but no "
                "domain of the data has it; remove it from model.tactile_sensors or fix its shape"
            )
    if problems:
        raise ValueError(
            "the data's tactile sensors do not match the model's encoders:\n  "
            + "\n  ".join(problems)
            + f"\nmodel encoders: {sorted(model_keys) or 'none'}"
        )


class ByteTokenizer:
    """A dependency-free tokenizer for toy configs: BOS, then UTF-8 bytes shifted past the specials, modulo vocab.

    Real runs use ``PaligemmaTokenizer`` with PaliGemma's sentencepiece model; this one only needs to be
    deterministic and injective enough for a small vocabulary.
    """

    def __init__(self, vocab_size: int, max_len: int):
        if vocab_size < 8:
            raise ValueError(f"ByteTokenizer needs a vocabulary of at least 8 ids, got {vocab_size}")
        self.vocab_size = vocab_size
        self.max_len = max_len

    def tokenize(self, prompt: str, state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(ids [max_len] int32, mask [max_len] bool); ``state`` is ignored (no discrete-state prompt)."""
        del state
        ids = [2] + [3 + (b % (self.vocab_size - 3)) for b in prompt.strip().encode("utf-8")]
        ids = ids[: self.max_len]
        out = np.zeros(self.max_len, np.int32)
        out[: len(ids)] = ids
        return out, np.arange(self.max_len) < len(ids)


def make_tokenizer(cfg: ModelConfig, tokenizer_path: str | None = None):
    """The prompt tokenizer of a model: PaliGemma's sentencepiece model when a file is given (argument or
    ``cfg.tokenizer_path``); the toy byte tokenizer for toy vocabularies; None for a PaliGemma-sized vocabulary with
    no file (such a model needs the real tokenizer, and callers say so)."""
    from ftp1_jax.models.gemma import PALIGEMMA_VOCAB_SIZE

    tokenizer_path = tokenizer_path or cfg.tokenizer_path
    if tokenizer_path:
        from ftp1_jax.models.tokenizer import PaligemmaTokenizer

        return PaligemmaTokenizer(tokenizer_path, max_len=cfg.token_len)
    if cfg.vocab_size >= PALIGEMMA_VOCAB_SIZE:
        return None
    return ByteTokenizer(cfg.vocab_size, cfg.token_len)


def tokenize_batch(
    batch: dict[str, np.ndarray], tokenizer, *, discrete_state: bool = False
) -> dict[str, np.ndarray]:
    """Host step: ``prompt`` strings (R,) -> ``tokenized_prompt`` (R, L) int32 and ``tokenized_prompt_mask`` (R, L).

    With ``discrete_state`` (pi0.5's ``discrete_state_input``) each row's normalised ``state`` (R, T, 120),
    flattened, is discretised into the prompt exactly as ``Policy`` does at inference.
    """
    if "tokenized_prompt" in batch:
        return batch
    if "prompt" not in batch:
        raise KeyError(f"batch has neither 'prompt' nor 'tokenized_prompt'; keys: {sorted(batch)}")
    prompts = np.asarray(batch["prompt"]).reshape(-1)
    if discrete_state:
        if "state" not in batch:
            raise KeyError(f"discrete_state: batch has no 'state'; keys: {sorted(batch)}")
        states = np.asarray(batch["state"]).reshape(len(prompts), -1)
        pairs = [tokenizer.tokenize(str(p), s) for p, s in zip(prompts, states, strict=True)]
    else:
        pairs = [tokenizer.tokenize(str(p)) for p in prompts]
    out = dict(batch)
    out["tokenized_prompt"] = np.stack([p[0] for p in pairs])
    out["tokenized_prompt_mask"] = np.stack([p[1] for p in pairs])
    return out


def numeric_only(batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Drop string / object arrays (domain names, sensors, prompts) that cannot enter a jitted step."""
    return {k: v for k, v in batch.items() if np.asarray(v).dtype.kind not in "USO"}


class TokenizingIterator:
    """Wrap a trainer batch iterator so every batch also carries ``tokenized_prompt(_mask)`` (host-side).

    Passes ``get_state`` / ``set_state`` / ``domain_names`` / ``norm_stats`` through to the wrapped iterator.
    """

    def __init__(self, iterator, tokenizer, *, discrete_state: bool = False):
        self._it = iterator
        self._tokenizer = tokenizer
        self._discrete_state = discrete_state

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        return tokenize_batch(next(self._it), self._tokenizer, discrete_state=self._discrete_state)

    def get_state(self):
        return self._it.get_state()

    def set_state(self, state) -> None:
        self._it.set_state(state)

    def __getattr__(self, name: str):
        return getattr(self._it, name)
