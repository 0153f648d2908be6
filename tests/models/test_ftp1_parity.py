"""FTP-1 (three experts, tactile bank, adaRMS proprioception) against FTP-1's own PyTorch outputs.

Every array of each fixture's ``outputs.npz`` (the arrays its README names) is compared, for every batch:
tiny_a (one gripper domain) and tiny_c (two domains sharing the group name ``right_tactile_fingertips`` with other
sensors and types, a 48x32 DIGIT palm image, GQA, head_dim 12, a masked camera, and a T3 encoder with 2 heads / MLP
ratio 2 beside a trunk with 4 heads / MLP ratio 4). Tolerance 1e-4 * max(1, max|ref|); masks exact; tactile tokens
compared on valid slots (invalid slots must be exact zeros), prefix embeddings on valid tokens.
"""

from __future__ import annotations

import numpy as np
import pytest

from ftp1_jax.tools import parity

FIXTURES = ("tiny_a", "tiny_c")
# Arrays compared on the valid entries of a mask: {array suffix: mask suffix}.
MASKED = {
    "tactile/tokens": "tactile/pad_mask",
    "tactile/pre_unified": "tactile/pad_mask",
    "prefix/embs": "prefix/pad_mask",
}


@pytest.fixture(scope="module", params=FIXTURES)
def ftp1_prediction(request, shared_reference, tmp_path_factory):
    fixture = shared_reference / "ftp1_fixtures" / request.param
    out = tmp_path_factory.mktemp(f"ftp1_{request.param}") / "pred.npz"
    assert parity.main(["ftp1", "--fixture", str(fixture), "--out", str(out)]) == 0
    with np.load(fixture / "outputs.npz") as ref, np.load(out) as pred:
        return request.param, {k: pred[k] for k in pred}, {k: ref[k] for k in ref}


def _tol(ref: np.ndarray) -> float:
    return 1e-4 * max(1.0, float(np.abs(ref).max()))


def test_every_array_of_every_batch_matches(ftp1_prediction):
    name, pred, ref = ftp1_prediction
    assert set(pred) == set(ref), (sorted(set(ref) - set(pred)), sorted(set(pred) - set(ref)))
    batches = sorted({k.split("/")[0] for k in ref if k.startswith("b")})
    assert batches == (["b0"] if name == "tiny_a" else ["b0", "b1"])
    errors = {}
    for key in sorted(ref):
        ours, theirs = pred[key], ref[key]
        assert ours.shape == theirs.shape, (key, ours.shape, theirs.shape)
        if theirs.dtype == bool:
            np.testing.assert_array_equal(ours, theirs, err_msg=key)
            continue
        b, _, field = key.partition("/")
        if field in MASKED:
            mask = ref[f"{b}/{MASKED[field]}"]
            if field.startswith("tactile/"):
                assert np.all(ours[~mask] == 0), f"{key}: invalid tactile slots must be exact zeros"
            ours, theirs = ours[mask], theirs[mask]
        err = float(np.abs(ours.astype(np.float64) - theirs).max())
        errors[key] = err
        assert err <= _tol(theirs), f"{name} {key}: max abs error {err:.3e} > {_tol(theirs):.3e}"
    print(f"FTP-1 {name} max abs errors:", {k: f"{v:.1e}" for k, v in errors.items()})


def test_cached_and_joint_velocity_agree(ftp1_prediction):
    _, pred, _ = ftp1_prediction
    for b in sorted({k.split("/")[0] for k in pred if k.startswith("b")}):
        np.testing.assert_allclose(pred[f"{b}/velocity/v_cached"], pred[f"{b}/velocity/v_joint"], atol=2e-5)
        # The step-by-step sampler ends where the model's sampler (VLA.sample_actions) ends.
        np.testing.assert_allclose(pred[f"{b}/sample/x_steps"][-1], pred[f"{b}/sample/actions"], atol=1e-5)


def test_masked_camera_changes_the_sample_but_not_the_wrapper_path(ftp1_prediction, shared_reference):
    """An example with a masked camera (tiny_c b0 example 0): the model-level sample honours the mask, the
    raw-observation (wrapper) path sees every camera, as FTP-1's wrapper does. Other examples: both paths agree."""
    name, pred, ref = ftp1_prediction
    with np.load(shared_reference / "ftp1_fixtures" / name / "inputs.npz") as inputs:
        masks = {k: inputs[k] for k in inputs if "/image_masks/" in k}
    masked_examples = 0
    for b in sorted({k.split("/")[0] for k in ref if k.startswith("b")}):
        masked = ~np.all([m for k, m in masks.items() if k.startswith(f"{b}/")], axis=0)
        gap = np.abs(pred[f"{b}/sample/actions"] - pred[f"{b}/wrapper/actions_norm"]).max(axis=(1, 2))
        ref_gap = np.abs(ref[f"{b}/sample/actions"] - ref[f"{b}/wrapper/actions_norm"]).max(axis=(1, 2))
        np.testing.assert_array_less(np.where(masked, 0.1, gap), np.where(masked, gap, 1e-4))
        np.testing.assert_allclose(gap, ref_gap, atol=1e-3)
        masked_examples += int(masked.sum())
    assert masked_examples == (1 if name == "tiny_c" else 0)
