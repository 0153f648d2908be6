"""FTP-1 (three experts, tactile bank, adaRMS proprioception) against FTP-1's own PyTorch outputs."""

from __future__ import annotations

import numpy as np
import pytest

from ftp1_jax.tools import parity

ARRAYS = (
    "tactile/tokens",
    "prefix/embs",
    "loss/value",
    "velocity/v_cached",
    "velocity/v_joint",
    "sample/actions",
    "wrapper/actions_denorm",
)


@pytest.fixture(scope="module")
def ftp1_prediction(shared_reference, tmp_path_factory):
    fixture = shared_reference / "ftp1_fixtures" / "tiny_a"
    out = tmp_path_factory.mktemp("ftp1") / "pred.npz"
    assert parity.main(["ftp1", "--fixture", str(fixture), "--out", str(out)]) == 0
    with np.load(fixture / "outputs.npz") as ref:
        return dict(np.load(out)), {k: ref[k] for k in ref}


def test_every_batch_matches_within_tolerance(ftp1_prediction):
    pred, ref = ftp1_prediction
    batches = sorted({k.split("/")[0] for k in ref if k.startswith("b")})
    assert batches
    for b in batches:
        for key in ARRAYS:
            ours, theirs = pred[f"{b}/{key}"], ref[f"{b}/{key}"]
            assert ours.shape == theirs.shape, (b, key)
            if key.startswith("tactile/"):
                mask = ref[f"{b}/tactile/pad_mask"]
                np.testing.assert_array_equal(pred[f"{b}/tactile/pad_mask"], mask)
                ours, theirs = ours[mask], theirs[mask]
                # Invalid slots are exact zeros.
                assert np.all(pred[f"{b}/{key}"][~mask] == 0)
            elif key.startswith("prefix/"):
                mask = ref[f"{b}/prefix/pad_mask"]
                ours, theirs = ours[mask], theirs[mask]
            tol = 1e-4 * max(1.0, float(np.abs(theirs).max()))
            err = float(np.abs(ours - theirs).max())
            assert err <= tol, f"{b}/{key}: max abs error {err:.3e} > {tol:.3e}"


def test_cached_and_joint_velocity_agree(ftp1_prediction):
    pred, _ = ftp1_prediction
    np.testing.assert_allclose(pred["b0/velocity/v_cached"], pred["b0/velocity/v_joint"], atol=2e-5)
