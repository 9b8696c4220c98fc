"""cpn_train/checkpoint.py: save <-> load round trip, self-contained settings, bad files."""
import dataclasses

import pytest
import torch

from cpn_data.config import TsdfConfig
from cpn_data.errors import InputError
from cpn_train.checkpoint import add_inputs, load_checkpoint, load_model, save_checkpoint
from cpn_train.model import CPN

from tests.train.train_fixtures import TINY_MODEL


def test_round_trip_gives_identical_outputs(tmp_path):
    torch.manual_seed(0)
    cfg = dataclasses.replace(TINY_MODEL, mlp=(8, 4), symmetric=False)
    model = CPN(cfg).eval()
    tsdf_cfg = TsdfConfig(shape=(12, 10, 8), voxel_size=0.004)
    save_checkpoint(tmp_path / "m.pt", model, tsdf_cfg, epoch=7, metrics={"val_ap": 0.5})
    loaded, meta = load_model(tmp_path / "m.pt")
    assert meta["model_config"] == cfg and meta["tsdf_config"] == tsdf_cfg
    assert meta["epoch"] == 7 and meta["metrics"] == {"val_ap": 0.5}
    assert not loaded.training
    tsdf = torch.rand(2, 1, 12, 10, 8) * 2 - 1
    pairs = torch.rand(2, 9, 2, 3) * 7
    with torch.no_grad():
        assert torch.equal(loaded(tsdf, pairs), model(tsdf, pairs))
    assert list(tmp_path.iterdir()) == [tmp_path / "m.pt"]  # no temporary left behind
    state = torch.load(tmp_path / "m.pt", weights_only=True)  # plain values only
    assert set(state) == {"format_version", "model", "config", "epoch", "metrics"}
    assert set(state["config"]) == {"model", "tsdf"}


def test_a_checkpoint_from_before_the_extra_inputs_loads_without_them_and_gains_them_unchanged(tmp_path):
    torch.manual_seed(0)
    old_cfg = TINY_MODEL
    assert not old_cfg.pair_geometry
    old = CPN(old_cfg).eval()
    save_checkpoint(tmp_path / "old.pt", old, TsdfConfig(shape=(12, 10, 8)), epoch=3, metrics={})
    state = torch.load(tmp_path / "old.pt", weights_only=True)
    for key in ("pair_geometry", "hand_fit", "pair_normals"):
        del state["config"]["model"][key]  # as before the settings
    torch.save(state, tmp_path / "old.pt")
    loaded, meta = load_model(tmp_path / "old.pt")
    assert meta["model_config"] == old_cfg
    weights, cfg = add_inputs(state["model"], meta["model_config"], pair_geometry=True, hand_fit=0)
    assert cfg == dataclasses.replace(TINY_MODEL, pair_geometry=True) and weights["mlp.0.fc.weight"].shape[1] == state["model"]["mlp.0.fc.weight"].shape[1] + 4
    new = CPN(cfg).eval()
    new.load_state_dict(weights)
    tsdf, pairs = torch.rand(2, 1, 12, 10, 8) * 2 - 1, torch.rand(2, 9, 2, 3) * 7
    fit = torch.rand(2, 9, 3)
    with torch.no_grad():
        torch.testing.assert_close(new(tsdf, pairs), old(tsdf, pairs), atol=1e-6, rtol=0)  # zero weights: same scores
        assert add_inputs(weights, cfg, pair_geometry=True, hand_fit=0)[0] is weights  # has it already
        # then the hand-fit input, after the geometry: still the same scores, whatever the numbers
        both, both_cfg = add_inputs(weights, cfg, pair_geometry=True, hand_fit=8)
        assert both_cfg == dataclasses.replace(cfg, hand_fit=8) and both["mlp.0.fc.weight"].shape[1] == weights["mlp.0.fc.weight"].shape[1] + 3
        fitted = CPN(both_cfg).eval()
        fitted.load_state_dict(both)
        torch.testing.assert_close(fitted(tsdf, pairs, fit), old(tsdf, pairs), atol=1e-6, rtol=0)
        # the geometry added to a model that has the hand fit goes before the hand-fit columns
        fit_only, fit_cfg = add_inputs(state["model"], old_cfg, pair_geometry=False, hand_fit=8)
        fit_model = CPN(fit_cfg).eval()
        fit_model.load_state_dict(fit_only)
        fit_only["mlp.0.fc.weight"][:, -3:] = torch.randn(fit_only["mlp.0.fc.weight"].shape[0], 3)
        fit_model.load_state_dict(fit_only)
        geo, geo_cfg = add_inputs(fit_only, fit_cfg, pair_geometry=True, hand_fit=8)
        assert geo_cfg == dataclasses.replace(TINY_MODEL, pair_geometry=True, hand_fit=8)
        geo_model = CPN(geo_cfg).eval()
        geo_model.load_state_dict(geo)
        torch.testing.assert_close(geo_model(tsdf, pairs, fit), fit_model(tsdf, pairs, fit), atol=1e-6, rtol=0)
        assert (fit_model(tsdf, pairs, fit) - old(tsdf, pairs)).abs().max() > 1e-4  # the hand-fit weights count
        # the normals go after the geometry and before the hand fit, again with the same scores
        normals, normals_cfg = add_inputs(geo, geo_cfg, pair_geometry=True, hand_fit=8, pair_normals=True)
        assert normals_cfg == dataclasses.replace(geo_cfg, pair_normals=True)
        w, w_geo = normals["mlp.0.fc.weight"], geo["mlp.0.fc.weight"]
        assert w.shape[1] == w_geo.shape[1] + 3 and w[:, -6:-3].abs().max() == 0 and torch.equal(w[:, -3:], w_geo[:, -3:])
        normals_model = CPN(normals_cfg).eval()
        normals_model.load_state_dict(normals)
        torch.testing.assert_close(normals_model(tsdf, pairs, fit), fit_model(tsdf, pairs, fit), atol=1e-6, rtol=0)


def test_missing_or_bad_checkpoint_names_the_file(tmp_path):
    with pytest.raises(InputError, match="nothing.pt: checkpoint file not found"):
        load_model(tmp_path / "nothing.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00garbage" * 50)
    with pytest.raises(InputError, match="junk.pt: not a readable checkpoint"):
        load_model(tmp_path / "junk.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="other.pt: not a cpn checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    model = CPN(TINY_MODEL)
    save_checkpoint(tmp_path / "m.pt", model, TsdfConfig(), 1, {})
    state = torch.load(tmp_path / "m.pt", weights_only=True)
    state["config"]["model"]["mlp"] = [99]
    torch.save(state, tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="mismatch.pt: weights do not match"):
        load_model(tmp_path / "mismatch.pt")


def test_the_clear_shares_go_after_the_hand_fit_with_zero_weights(tmp_path):
    """``hand_fit_clearances`` asked of a model with the hand fit: one zero column per clearance after the
    three hand-fit columns, the same scores whatever the new numbers; asked of a model without the hand fit,
    with it: both inputs, in that order; a model that has them keeps its own."""
    torch.manual_seed(0)
    fit_cfg = dataclasses.replace(TINY_MODEL, hand_fit=8)
    fitted = CPN(fit_cfg).eval()
    weights = {k: v.clone() for k, v in fitted.state_dict().items()}
    tsdf, pairs = torch.rand(2, 1, 12, 10, 8) * 2 - 1, torch.rand(2, 9, 2, 3) * 7
    fit = torch.rand(2, 9, 3)
    clear, clear_cfg = add_inputs(weights, fit_cfg, pair_geometry=False, hand_fit=8, hand_fit_clearances=[0.003, 0.006])
    assert clear_cfg == dataclasses.replace(fit_cfg, hand_fit_clearances=(0.003, 0.006))
    w, w0 = clear["mlp.0.fc.weight"], weights["mlp.0.fc.weight"]
    assert w.shape[1] == w0.shape[1] + 2 and w[:, -2:].abs().max() == 0 and torch.equal(w[:, :-2], w0)
    model = CPN(clear_cfg).eval()
    model.load_state_dict(clear)
    with torch.no_grad():
        five = torch.cat([fit, torch.rand(2, 9, 2)], dim=-1)
        torch.testing.assert_close(model(tsdf, pairs, five), fitted(tsdf, pairs, fit), atol=1e-6, rtol=0)
        with pytest.raises(ValueError, match=r"hand_fit must be \(2, 9, 5\)"):
            model(tsdf, pairs, fit)  # the three numbers alone are not enough
    assert add_inputs(clear, clear_cfg, False, 8, hand_fit_clearances=[0.01])[0] is clear  # has its own
    plain = CPN(TINY_MODEL).state_dict()
    both, both_cfg = add_inputs(plain, TINY_MODEL, False, 8, hand_fit_clearances=[0.004])
    assert both_cfg == dataclasses.replace(TINY_MODEL, hand_fit=8, hand_fit_clearances=(0.004,))
    assert both["mlp.0.fc.weight"].shape[1] == plain["mlp.0.fc.weight"].shape[1] + 4
    assert add_inputs(plain, TINY_MODEL, False, 0, hand_fit_clearances=[0.004])[0] is plain  # needs the hand fit
