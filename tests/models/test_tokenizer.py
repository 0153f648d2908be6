"""The PaliGemma tokenizer class on a small sentencepiece model built by the test itself."""

from __future__ import annotations

import numpy as np
import pytest
import sentencepiece as spm

from ftp1_jax.models.tokenizer import PaligemmaTokenizer
from ftp1_jax.models.tokenizer import discretize_state


@pytest.fixture(scope="module")
def sp_model(tmp_path_factory):
    d = tmp_path_factory.mktemp("sp")
    corpus = d / "corpus.txt"
    words = [
        "pick",
        "up",
        "the",
        "red",
        "cube",
        "insert",
        "the",
        "peg",
        "into",
        "the",
        "hole",
        "wipe",
        "board",
        "task",
        "state",
        "action",
    ]
    rng = np.random.default_rng(0)
    lines = [" ".join(rng.choice(words, 8)) + f" {i % 256}" for i in range(400)]
    corpus.write_text("\n".join(lines) + "\nTask: , State: ;\nAction: \n")
    spm.SentencePieceTrainer.train(
        input=str(corpus),
        model_prefix=str(d / "tok"),
        vocab_size=120,
        bos_id=2,
        eos_id=1,
        pad_id=0,
        unk_id=3,
        character_coverage=1.0,
        hard_vocab_limit=False,
        user_defined_symbols=["\n"],
        remove_extra_whitespaces=False,
    )
    return d / "tok.model"


def test_pi0_format(sp_model):
    tok = PaligemmaTokenizer(sp_model, max_len=32)
    ids, mask = tok.tokenize("pick_up the red cube\n")
    n = int(mask.sum())
    assert ids[0] == 2  # BOS
    assert np.all(ids[n:] == 0) and not mask[n:].any() and mask[:n].all()
    sp = spm.SentencePieceProcessor(model_file=str(sp_model))
    assert list(ids[:n]) == [2, *sp.encode("pick up the red cube"), *sp.encode("\n")]
    assert tok.detokenize(ids, mask).strip() == "pick up the red cube"
    assert ids.dtype == np.int32 and ids.shape == (32,)


def test_pi05_format_with_discrete_state(sp_model):
    tok = PaligemmaTokenizer(sp_model, max_len=64)
    state = np.array([-1.0, -0.5, 0.0, 0.999, 1.0])
    np.testing.assert_array_equal(discretize_state(state), [0, 64, 128, 255, 255])
    ids, mask = tok.tokenize("wipe board", state=state)
    text = tok.detokenize(ids, mask)
    assert text.rstrip() == "Task: wipe board, State: 0 64 128 255 255;\nAction:"


def test_trainer_batches_carry_the_discrete_state_like_the_policy(sp_model):
    """pi0.5 (discrete_state_input): training prompts hold each row's state, as Policy's prompts do."""
    from ftp1_jax.models.batch import TokenizingIterator
    from ftp1_jax.models.batch import tokenize_batch

    tok = PaligemmaTokenizer(sp_model, max_len=64)
    state = np.array([[[-1.0, 0.0, 0.999]], [[0.5, -0.5, 1.0]]], np.float32)  # (R, T, D)
    batch = {"prompt": np.array(["wipe board", "pick up the cube"]), "state": state}
    on = tokenize_batch(batch, tok, discrete_state=True)
    off = tokenize_batch(batch, tok)
    for r in range(2):
        want = tok.tokenize(str(batch["prompt"][r]), state[r].reshape(-1))  # Policy._prompt's call
        np.testing.assert_array_equal(on["tokenized_prompt"][r], want[0])
        np.testing.assert_array_equal(on["tokenized_prompt_mask"][r], want[1])
    assert tok.detokenize(on["tokenized_prompt"][1], on["tokenized_prompt_mask"][1]).rstrip() == (
        "Task: pick up the cube, State: 192 64 255;\nAction:"
    )
    assert not np.array_equal(on["tokenized_prompt"], off["tokenized_prompt"])
    it = TokenizingIterator(iter([batch]), tok, discrete_state=True)
    np.testing.assert_array_equal(next(it)["tokenized_prompt"], on["tokenized_prompt"])
    with pytest.raises(KeyError, match="state"):
        tokenize_batch({"prompt": batch["prompt"]}, tok, discrete_state=True)


def test_truncation_and_missing_model(sp_model, tmp_path, caplog):
    tok = PaligemmaTokenizer(sp_model, max_len=4)
    full = PaligemmaTokenizer(sp_model, max_len=64).tokenize("pick up the red cube insert the peg")[0]
    with caplog.at_level("WARNING"):
        for _ in range(3):
            ids, mask = tok.tokenize("pick up the red cube insert the peg")
    assert mask.all() and ids.shape == (4,)
    np.testing.assert_array_equal(ids, full[:4])  # the first max_len tokens are kept
    assert tok.truncated == 3 and sum("truncated" in r.message for r in caplog.records) == 1
    with pytest.raises(FileNotFoundError, match=r"paligemma_tokenizer\.model"):
        PaligemmaTokenizer(tmp_path / "nope.model")
