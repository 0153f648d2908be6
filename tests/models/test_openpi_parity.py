"""Our pi0 / pi0.5 against openpi's own outputs on the shared fixtures (float32, CPU)."""

from __future__ import annotations

import numpy as np
import pytest

from ftp1_jax.tools import parity
from ftp1_jax.tools import parity_openpi

ARRAYS = (
    "prefix_tokens",
    "prefix_out",
    "kv_cache_k",
    "kv_cache_v",
    "loss_given",
    "step_v_t",
    "sample_actions",
)


@pytest.mark.parametrize("name", ["pi05_tiny", "pi0_tiny"])
def test_parity_tool_matches_openpi(shared_reference, tmp_path, name):
    fixture = shared_reference / "openpi_fixtures" / name
    with np.load(fixture / "outputs.npz") as ref_file:
        ref = {k: ref_file[k] for k in ref_file}
    given = tmp_path / "given.npz"  # the explicit noise/time inputs, so the tool never opens outputs.npz
    np.savez(given, **{k: ref[k] for k in parity_openpi.GIVEN_KEYS})
    out = tmp_path / "pred.npz"
    assert parity.main(["openpi", "--fixture", str(fixture), "--out", str(out), "--given", str(given)]) == 0
    pred = np.load(out)
    valid = ref["prefix_mask"]
    np.testing.assert_array_equal(pred["prefix_mask"], valid)
    for key in ARRAYS:
        ours, theirs = pred[key], ref[key]
        assert ours.shape == theirs.shape, key
        if key == "prefix_out":
            ours, theirs = ours[valid], theirs[valid]
        elif key.startswith("kv_cache"):
            ours, theirs = ours[:, valid], theirs[:, valid]
        tol = 1e-4 * max(1.0, float(np.abs(theirs).max()))
        err = float(np.abs(ours - theirs).max())
        assert err <= tol, f"{name}/{key}: max abs error {err:.3e} > {tol:.3e}"


def test_parity_tool_without_given_inputs_is_self_consistent(shared_reference, tmp_path):
    """Without --given the tool draws its own noise/time and records them; the loss then follows from them."""
    fixture = shared_reference / "openpi_fixtures" / "pi05_tiny"
    pred = parity_openpi.run(fixture, tmp_path / "pred.npz")
    for key in parity_openpi.GIVEN_KEYS:
        assert key in pred
    assert pred["loss_given"].shape == (2, 10)
    assert np.all(np.isfinite(pred["sample_actions"]))
    # The prefix pass does not depend on the noise, so it still matches openpi exactly.
    with np.load(fixture / "outputs.npz") as ref:
        np.testing.assert_allclose(pred["prefix_tokens"], ref["prefix_tokens"], atol=1e-4)
