"""FTP-1 tactile importer: reproduce the fixture's tactile tokens, completeness errors, fallbacks."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from flax import nnx
from flax.traverse_util import flatten_dict
from safetensors.numpy import save_file

from ftp1_jax.conversion import ftp1_tactile as F
from ftp1_jax.conversion import tree_map
from ftp1_jax.conversion.safetensors_io import load_safetensors
from ftp1_jax.conversion.tree_map import ConversionError
from ftp1_jax.models.loading import abstract_params
from ftp1_jax.models.loading import module_from_params
from ftp1_jax.models.tactile_encoders import StateEncoder

HEADS = dict(encoder_heads=2, trunk_heads=2)  # tiny_overrides.json t3.encoder_heads / trunk_heads


@pytest.fixture(scope="module")
def fixture(shared_reference):
    return shared_reference / "ftp1_fixtures" / "tiny_a"


@pytest.fixture(scope="module")
def loaded(fixture):
    return F.load_ftp1_tactile_bank(fixture / "checkpoint", **HEADS)


@pytest.fixture(scope="module")
def reference_params(fixture, loaded):
    return F.convert_ftp1_tactile(fixture / "checkpoint", loaded[0].config)[0]


def _tol(ref: np.ndarray) -> float:
    return 1e-4 * max(1.0, float(np.abs(ref).max()))


# tiny_overrides.json t3 heads per fixture; tiny_c's encoder (2 heads, MLP ratio 2) and trunk (4, 4) differ.
FIXTURE_HEADS = {"tiny_a": HEADS, "tiny_c": dict(encoder_heads=2, trunk_heads=4)}


@pytest.mark.parametrize("name", sorted(FIXTURE_HEADS))
def test_tactile_tokens_match_fixture_every_batch(shared_reference, name):
    fixture = shared_reference / "ftp1_fixtures" / name
    bank = F.load_ftp1_tactile_bank(fixture / "checkpoint", **FIXTURE_HEADS[name])[0]
    with np.load(fixture / "inputs.npz") as inp, np.load(fixture / "outputs.npz") as out:
        inputs = {k: inp[k] for k in inp.files}
        ref = {k: out[k] for k in out.files}
    batches = sorted({k.split("/")[0] for k in inputs if "/tactile/" in k})
    assert batches == (["b0"] if name == "tiny_a" else ["b0", "b1"])
    errors = {}
    for name in batches:
        ours = F.tactile_tokens_for_fixture_batch(bank, inputs, name)
        expected = {k for k in ref if k.startswith(f"{name}/tactile/")}
        assert set(ours) == expected
        mask = ref[f"{name}/tactile/pad_mask"]
        np.testing.assert_array_equal(ours[f"{name}/tactile/pad_mask"], mask)
        for key in sorted(expected - {f"{name}/tactile/pad_mask"}):
            assert ours[key].shape == ref[key].shape, key
            diff = np.abs(ours[key] - ref[key])
            err = float(diff[mask].max() if key.endswith(("/tokens", "/pre_unified")) else diff.max())
            errors[key] = err
            assert err <= _tol(ref[key]), (key, err)
        tokens = ours[f"{name}/tactile/tokens"]
        assert np.all(tokens[~mask] == 0.0)
    print(f"FTP-1 {name} tactile max abs errors:", errors)


def test_t3_encoder_and_trunk_geometry_may_differ(shared_reference):
    """tiny_c: FTP-1's t3 sizes with encoder heads 2 / MLP ratio 2 and trunk heads 4 / MLP ratio 4 reach the model
    config and the bank; only a width mismatch (FTP-1 feeds encoder tokens to the trunk unprojected) is refused."""
    from ftp1_jax.conversion.ftp1 import model_config_from_ftp1
    from ftp1_jax.conversion.ftp1 import t3_config_from_ftp1
    from ftp1_jax.models import ftp1_parts
    from ftp1_jax.models.config import ModelConfig
    from ftp1_jax.models.vit import ViTGeometry

    fixture = shared_reference / "ftp1_fixtures" / "tiny_c"
    sizes = json.loads((fixture / "tiny_overrides.json").read_text())
    cfg = model_config_from_ftp1(fixture / "checkpoint", sizes=sizes)
    assert cfg.t3 == dict(
        width=24,
        num_heads=2,
        mlp_dim=48,
        encoder_depth=1,
        trunk_depth=2,
        patch=16,
        trunk_num_heads=4,
        trunk_mlp_dim=96,
    )
    bank = ftp1_parts.bank_config(cfg)
    assert bank.image_encoder == ViTGeometry(24, 1, 2, 48)
    assert bank.trunk == ViTGeometry(24, 2, 4, 96)
    # The same geometry as the one read from the checkpoint's tensor shapes.
    from_shapes = F.bank_config_from_ftp1_checkpoint(fixture / "checkpoint", encoder_heads=2, trunk_heads=4)
    assert (from_shapes.image_encoder, from_shapes.trunk) == (bank.image_encoder, bank.trunk)
    # Without trunk keys the trunk takes the encoder's heads and MLP width (every preset in configs/models/).
    plain = {k: v for k, v in cfg.t3.items() if not k.startswith("trunk_") or k == "trunk_depth"}
    assert ftp1_parts.bank_config(cfg.replace(t3=plain)).trunk == ViTGeometry(24, 2, 2, 48)

    with pytest.raises(ConversionError, match=r"encoder_embed_dim 24 != trunk_embed_dim 32"):
        t3_config_from_ftp1(dict(sizes["t3"], trunk_embed_dim=32))
    with pytest.raises(ConversionError, match=r"missing fields \['trunk_mlp_ratio'\]"):
        t3_config_from_ftp1({k: v for k, v in sizes["t3"].items() if k != "trunk_mlp_ratio"})
    with pytest.raises(
        ValueError, match=r"ModelConfig.t3: missing keys \[\], unknown keys \['trunk_heads'\]"
    ):
        ModelConfig(t3=dict(cfg.t3, trunk_heads=4))
    with pytest.raises(
        ValueError, match=r"ModelConfig.t3: values must be positive integers, found \{'mlp_dim': 0\}"
    ):
        ModelConfig(t3=dict(cfg.t3, mlp_dim=0))


def test_used_keys_cover_every_tactile_key(fixture, loaded):
    _, used, report = loaded
    header = load_safetensors(fixture / "checkpoint" / "model.safetensors")
    tactile_keys = {k for k in header if k.startswith("hpt_tactile_encoder.")}
    assert used == tactile_keys and len(used) == 35
    assert any("superseded" in n and "identical" in n for n in report.notes)
    files = {p.split("/")[-1] for p in report.files}
    assert {"WristFT6_state_6.safetensors", "shared_image_chunk_encoder.safetensors"} <= files


def test_state_encoder_matches_fixture(fixture):
    tensors = load_safetensors(fixture / "checkpoint" / "model.safetensors")
    params, used = F.convert_state_encoder(tensors)
    assert len(used) == 6
    enc = module_from_params(lambda: StateEncoder(120, 48, rngs=nnx.Rngs(0)), params)
    with np.load(fixture / "inputs.npz") as inp, np.load(fixture / "outputs.npz") as out:
        got = np.asarray(enc(inp["b0/state"]))
        ref = out["b0/velocity/state_encoder_out"]
    assert got.shape == ref.shape == (2, 1, 48)
    assert float(np.abs(got - ref).max()) <= _tol(ref)


def _copy_checkpoint(fixture, tmp_path):
    dst = tmp_path / "ckpt"
    shutil.copytree(fixture / "checkpoint", dst)
    for p in dst.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)
    dst.chmod(0o755)
    return dst


def test_mismatched_tokenizer_shape_is_named(fixture, loaded, tmp_path):
    ckpt = _copy_checkpoint(fixture, tmp_path)
    path = ckpt / "hpt_tokenizer" / "TinyTaxel3D_matrix_4_4_3.safetensors"
    tensors = load_safetensors(path)
    tensors["cnn_encoder.proj.1.weight"] = np.zeros((64, 1000), np.float32)
    save_file(tensors, path)
    with pytest.raises(
        ConversionError,
        match=r"'cnn_encoder\.proj\.1\.weight': expected shape \(64, 1024\), found \(64, 1000\)",
    ):
        F.convert_ftp1_tactile(ckpt, loaded[0].config)


def test_extra_and_missing_keys_are_named(fixture, loaded):
    config = loaded[0].config
    tensors = load_safetensors(fixture / "checkpoint" / "model.safetensors")
    extra = dict(tensors, **{"hpt_tactile_encoder.unified_proj.5.weight": np.zeros((32, 32), np.float32)})
    with pytest.raises(
        ConversionError, match=r"unexpected keys .*'hpt_tactile_encoder\.unified_proj\.5\.weight'"
    ):
        F.convert_ftp1_tactile(fixture / "checkpoint", config, model_tensors=extra)
    missing = {k: v for k, v in tensors.items() if k != "hpt_tactile_encoder.func_area_idx_embedding.weight"}
    with pytest.raises(
        ConversionError, match=r"missing key 'hpt_tactile_encoder\.func_area_idx_embedding\.weight'"
    ):
        F.convert_ftp1_tactile(fixture / "checkpoint", config, model_tensors=missing)


def test_missing_tokenizer_file_and_legacy_name(fixture, loaded, reference_params, tmp_path):
    ckpt = _copy_checkpoint(fixture, tmp_path)
    tok = ckpt / "hpt_tokenizer"
    (tok / "WristFT6_state_6.safetensors").rename(tok / "WristFT6_wrist_ft.safetensors")  # older naming
    params, _, report = F.convert_ftp1_tactile(ckpt, loaded[0].config)
    assert any("legacy file WristFT6_wrist_ft.safetensors" in n for n in report.notes)
    _assert_same_tree(params, reference_params)
    (tok / "WristFT6_wrist_ft.safetensors").unlink()
    with pytest.raises(ConversionError, match=r"no tokenizer file WristFT6_state_6\.safetensors"):
        F.convert_ftp1_tactile(ckpt, loaded[0].config)


def test_tokenizers_inside_model_safetensors_fallback(fixture, loaded, reference_params, tmp_path):
    """Without hpt_tokenizer/, tokenizers and the trunk come from model.safetensors."""
    config = loaded[0].config
    tensors = load_safetensors(fixture / "checkpoint" / "model.safetensors")
    for spec in config.specs:
        for k, v in load_safetensors(
            fixture / "checkpoint" / "hpt_tokenizer" / f"{spec.key}.safetensors"
        ).items():
            tensors[f"hpt_tactile_encoder.tokenizers.{spec.key}.{k}"] = v
    ckpt = tmp_path / "no_tok"
    ckpt.mkdir()
    params, used, report = F.convert_ftp1_tactile(ckpt, config, model_tensors=tensors)
    _assert_same_tree(params, reference_params)
    assert {k for k in tensors if k.startswith("hpt_tactile_encoder.")} == used
    assert any("no hpt_tokenizer/" in n for n in report.notes)


def _assert_same_tree(a, b):
    fa, fb = flatten_dict(a), flatten_dict(b)
    assert set(fa) == set(fb)
    for p in fa:
        np.testing.assert_array_equal(fa[p], fb[p], err_msg=str(p))


def test_full_size_release_key_sets_are_exactly_covered(shared_reference):
    """Rules + the abstract full-size bank reproduce every tactile key/shape FTP-1's release writes."""
    from ftp1_jax.embodiment.schema import TactileSensor
    from ftp1_jax.models.tactile import TactileBankConfig
    from ftp1_jax.models.tactile import TactileEncoderBank

    listing = json.loads((shared_reference / "FTP1_FULL_SIZE_KEYS_bf16.json").read_text())
    specs = []
    for key in listing["hpt_tokenizer"]:
        sensor, typ, *shape = key.split("_")
        specs.append(TactileSensor(sensor, typ, tuple(int(s) for s in shape)))
    config = TactileBankConfig(token_dim=512, specs=tuple(specs))
    target = flatten_dict(abstract_params(lambda: TactileEncoderBank(config, rngs=nnx.Rngs(0))))
    by_str = {tree_map.path_str(p): v for p, v in target.items()}

    def expected(rules):
        return {
            r.src: tree_map.source_shape(r.kind, tuple(by_str[tree_map.path_str(r.dst)].shape)) for r in rules
        }

    def listed(d):
        return {k: tuple(v[0]) for k, v in d.items()}

    n_rules = 0
    for spec in specs:
        rules = F.tokenizer_rules(config, spec, "")
        n_rules += len(rules)
        assert expected(rules) == listed(listing["hpt_tokenizer"][spec.key]), spec.key
    shared = F.shared_trunk_rules(config, "")
    assert expected(shared) == listed(listing["hpt_tokenizer/shared_image_chunk_encoder.safetensors"])
    model_tac = {
        k: v for k, v in listing["model.safetensors"].items() if k.startswith("hpt_tactile_encoder.")
    }
    model_rules = F.assembly_rules(config) + F.shared_trunk_rules(config, F.SHARED_PREFIX)
    assert expected(model_rules) == listed(model_tac)
    assert n_rules + len(shared) + len(F.assembly_rules(config)) == len(target)


def test_shared_trunk_without_image_keys(fixture, loaded, reference_params):
    import dataclasses

    config = loaded[0].config
    no_image = tuple(s for s in config.specs if s.type != "image")
    with pytest.raises(ConversionError, match=r"bank has no shared image trunk .*shared_trunk=True"):
        F.convert_ftp1_tactile(fixture / "checkpoint", dataclasses.replace(config, specs=no_image))
    kept = dataclasses.replace(config, specs=no_image, shared_trunk=True)
    params, _, _ = F.convert_ftp1_tactile(fixture / "checkpoint", kept)
    assert "GelSightMini_image_32_32_3" not in params["encoders"]
    _assert_same_tree(params["shared_image_trunk"], reference_params["shared_image_trunk"])
