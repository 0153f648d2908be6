"""PaliGemma prompt tokenizer (sentencepiece), in openpi's pi0 and pi0.5 prompt formats.

The sentencepiece ``.model`` file is loaded from a local path (PaliGemma's is ``paligemma_tokenizer.model``); nothing
is downloaded.
"""

from __future__ import annotations

import logging
import pathlib

import numpy as np
import sentencepiece

logger = logging.getLogger(__name__)


def discretize_state(state: np.ndarray, bins: int = 256) -> np.ndarray:
    """Normalised state in [-1, 1] -> bin ids 0..bins-1 (openpi's pi0.5 rule; values below -1 give -1). [S] -> [S]."""
    return np.digitize(state, bins=np.linspace(-1, 1, bins + 1)[:-1]) - 1


class PaligemmaTokenizer:
    """Tokenises prompts to fixed-length ids [max_len] int32 plus a validity mask [max_len] bool (right-padded 0)."""

    def __init__(self, model_path: str | pathlib.Path, max_len: int = 48):
        path = pathlib.Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(
                f"sentencepiece model not found at {path}; PaliGemma's tokenizer is 'paligemma_tokenizer.model' "
                "(big_vision); copy it to a local path and pass that path"
            )
        self._sp = sentencepiece.SentencePieceProcessor(model_proto=path.read_bytes())
        self.max_len = max_len
        self.truncated = 0  # prompts cut to max_len so far (the warning is logged for the first only)

    @property
    def vocab_size(self) -> int:
        return self._sp.vocab_size()

    def tokenize(self, prompt: str, state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """pi0 format without ``state`` (BOS + text + "\\n"); pi0.5 format with a discretised state:
        ``"Task: {text}, State: {bins};\\nAction: "``. Returns (ids [max_len] int32, mask [max_len] bool).
        """
        clean = prompt.strip().replace("_", " ").replace("\n", " ")
        if state is not None:
            state_str = " ".join(map(str, discretize_state(np.asarray(state))))
            tokens = self._sp.encode(f"Task: {clean}, State: {state_str};\nAction: ", add_bos=True)
        else:
            tokens = self._sp.encode(clean, add_bos=True) + self._sp.encode("\n")
        if len(tokens) > self.max_len:
            if not self.truncated:
                logger.warning(
                    "prompt of %d tokens truncated to max_len=%d (warned once; count in .truncated)",
                    len(tokens),
                    self.max_len,
                )
            self.truncated += 1
            tokens = tokens[: self.max_len]
        n = len(tokens)
        ids = np.zeros(self.max_len, np.int32)
        ids[:n] = tokens
        mask = np.arange(self.max_len) < n
        return ids, mask

    def detokenize(self, ids: np.ndarray, mask: np.ndarray | None = None) -> str:
        """Inverse of the text part of ``tokenize`` (ids [L], optional mask [L])."""
        ids = np.asarray(ids)
        if mask is not None:
            ids = ids[np.asarray(mask, bool)]
        return self._sp.decode([int(i) for i in ids])
