"""Config loading and validation."""
import dataclasses
import re

import pytest

from cpn_data.config import DEFAULT_CONFIG, PROJECT_ROOT, Config, load_config, override, parse_setting
from cpn_data.errors import ConfigError


@pytest.mark.parametrize("name", ["default.toml", "paper.toml", "wrist_views.toml", "stress.toml"])
def test_profiles_load(name):
    cfg = load_config(PROJECT_ROOT / "configs" / name)
    assert cfg.tsdf.shape == (128, 128, 96)
    assert cfg.tsdf.size == pytest.approx((0.384, 0.384, 0.288))


def test_paper_profile_values():
    cfg = load_config(PROJECT_ROOT / "configs" / "paper.toml")
    assert cfg.tsdf.truncation == 0.005 and cfg.scene.views == 20
    assert cfg.train.batch_size == 24 and cfg.train.epochs == 50 and cfg.train.lr == 5e-4
    assert cfg.detect.ray_steps == 50 and cfg.detect.approaches == 32


def test_stress_profile_grips_procedural_objects_at_the_labels_friction():
    """PyBullet multiplies the two bodies' frictions (tests/data/test_simulation.py): the pads' times the 1.0 that
    every procedural-test URDF gives is the labels' friction cone."""
    from cpn_data.objects import resolve_objects
    from cpn_eval.clutter_scene import _urdf_friction
    cfg, default = load_config(PROJECT_ROOT / "configs" / "stress.toml"), load_config(DEFAULT_CONFIG)
    frictions = {_urdf_friction(spec.path) for spec in resolve_objects(cfg, "procedural-test")}
    assert frictions == {1.0}
    assert cfg.eval.finger_friction * frictions.pop() == pytest.approx(cfg.labels.friction)
    assert cfg.labels.friction == default.labels.friction == 0.3
    assert cfg.scene.density == 5 * default.scene.density and cfg.scene.min_mass == 0.1
    assert cfg.eval.pile_scale == (1.3, 1.6) and cfg.eval.packed_scale == default.eval.packed_scale
    assert cfg.detect == default.detect and cfg.model == default.model


def test_thin_search_is_on_in_both_profiles_after_the_papers_start():
    """The thin objects' fallback (README "Thin objects") is on in the dataclass and both profiles; the paper's own
    search, which starts every ray at 1 cm, is thin_height 0."""
    default, paper = load_config(DEFAULT_CONFIG), load_config(PROJECT_ROOT / "configs" / "paper.toml")
    for cfg in (Config(), default, paper):
        assert (cfg.detect.thin_height, cfg.detect.thin_ray_min, cfg.detect.ray_min) == (0.008, 0.004, 0.01)


def test_unknown_key_names_file_and_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[labels]\nmax_pair = 3\n")
    with pytest.raises(ConfigError, match=r"bad.toml: unknown key 'labels.max_pair'"):
        load_config(p)


def test_moved_key_names_its_new_name(tmp_path):
    p = tmp_path / "old.toml"
    p.write_text("[labels]\nwidth_margin = 0.01\n")
    with pytest.raises(ConfigError, match=r"'labels.width_margin' is now 'gripper.width_margin'"):
        load_config(p)


def test_one_opening_margin_for_labels_and_detection():
    for name in ("default.toml", "paper.toml"):
        cfg = load_config(PROJECT_ROOT / "configs" / name)
        assert cfg.gripper.width_margin == 0.02 and not hasattr(cfg.detect, "width_margin")


def test_detect_width_margin_moved(tmp_path):
    p = tmp_path / "old.toml"
    p.write_text("[detect]\nwidth_margin = 0.02\n")
    with pytest.raises(ConfigError, match="'detect.width_margin' is now 'gripper.width_margin'"):
        load_config(p)


def test_wrong_type_and_bad_value(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[labels]\nmax_pairs = "many"\n')
    with pytest.raises(ConfigError, match="labels.max_pairs must be an integer"):
        load_config(p)
    for section, key, value, message in [("labels", "friction", -1, "must be positive"),
                                         ("labels", "torque_ratio", -1, "must be"),
                                         ("detect", "quality_weight", -0.5, "must be"),
                                         ("train", "graded_positives", -1.0, "must be"),
                                         ("train", "quality_loss", -1.0, "must be"),
                                         ("detect", "quality_source", '"normals"', "must be 'tsdf' or 'network'")]:
        p.write_text(f"[{section}]\n{key} = {value}\n")
        with pytest.raises(ConfigError, match=f"{section}.{key} {message}"):
            load_config(p)
    p.write_text("[scene]\nhard_mismatch_angle = 10.0\n")  # below scene.mismatch_angle: an empty band
    with pytest.raises(ConfigError, match=r"scene.hard_mismatch_angle must lie in \(scene.mismatch_angle, 90\]"):
        load_config(p)
    p.write_text("[scene]\nhard_mismatch_angle = 10.0\nhard_mismatch_ratio = 0\n")  # off: not checked
    assert load_config(p).scene.hard_mismatch_ratio == 0
    for text in ("[model]\nhand_fit_clearances = [0.003, 0.0]\n", "[model]\nhand_fit = 0\nhand_fit_clearances = [0.003]\n"):
        p.write_text(text)  # a clearance of nothing, or clear shares without the hand fit
        with pytest.raises(ConfigError, match="model.hand_fit_clearances must be positive distances"):
            load_config(p)
    p.write_text("[model]\nhand_fit_clearances = [0.003, 0.0045]\n")
    assert load_config(p).model.hand_fit_clearances == (0.003, 0.0045)
    p.write_text("[labels\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_override_wins_and_skips_none():
    cfg = load_config(DEFAULT_CONFIG)
    new = override(cfg, **{"labels.max_pairs": 7, "labels.friction": None})
    assert new.labels.max_pairs == 7 and new.labels.friction == cfg.labels.friction
    assert cfg.labels.max_pairs != 7  # the original is untouched


def test_parse_setting_reads_toml_values_and_names_the_bad_item():
    assert parse_setting("detect.ray_min=0.004") == ("detect.ray_min", 0.004)
    assert parse_setting(" detect.max_checked_pairs = 0") == ("detect.max_checked_pairs", 0)
    assert parse_setting('scene.decomposition="coacd"') == ("scene.decomposition", "coacd")
    assert parse_setting("eval.num_objects=[5, 10]") == ("eval.num_objects", [5, 10])
    cfg = override(Config(), **dict([parse_setting("detect.ray_min=0.004")]))
    assert cfg.detect.ray_min == 0.004 and cfg.detect.ray_max == Config().detect.ray_max
    for item, message in [("detect.ray_min", "SECTION.KEY=VALUE"), ("ray_min=0.004", "SECTION.KEY=VALUE"),
                          ("detect.nope=1", "no setting detect.nope"), ("nope.ray_min=1", "no setting nope.ray_min"),
                          ("detect.ray_min=abc", "not a TOML value"),
                          ("detect.max_checked_pairs=0.5", "must be an integer"),
                          ("detect.approaches=true", "must be an integer")]:
        with pytest.raises(ConfigError, match=re.escape(message)) as err:
            parse_setting(item)
        assert repr(item) in str(err.value)
    # a check across settings is the config's: ray_min 0.1 is fine beside a ray_max of 0.2, not beside 0.08
    wide = override(Config(), **{"detect.ray_max": 0.2})
    assert override(wide, **dict([parse_setting("detect.ray_min=0.1")])).detect.ray_min == 0.1
    with pytest.raises(ConfigError, match=re.escape("ray_min < ray_max")):
        override(Config(), **dict([parse_setting("detect.ray_min=0.1")]))
    # a thin objects' start at or past ray_min adds nothing, and is no error (a 4 mm ray_min everywhere)
    assert override(Config(), **{"detect.thin_ray_min": 0.1, "detect.thin_height": 0.008}).detect.thin_ray_min == 0.1
    assert override(Config(), **{"detect.ray_min": 0.004, "detect.thin_height": 0.008}).detect.ray_min == 0.004


def test_the_dataclass_defaults_are_the_default_profile():
    assert load_config(DEFAULT_CONFIG) == Config()
    assert load_config() == Config()


def test_a_partial_file_is_the_default_profile_except_its_keys(tmp_path):
    p = tmp_path / "part.toml"
    p.write_text("[tsdf]\nshape = [64, 64, 48]\n")
    cfg = load_config(p)
    default = load_config(DEFAULT_CONFIG)
    assert cfg.tsdf.shape == (64, 64, 48)
    assert cfg.scene == default.scene and cfg.train == default.train and cfg.labels == default.labels
    assert (cfg.scene.views, cfg.train.batch_size, cfg.train.epochs, cfg.labels.max_pairs) == (6, 4, 10, 1000)


@pytest.mark.parametrize("text, message", [
    ("[tsdf]\nvoxel_size = inf\n", "tsdf.voxel_size must be a finite number, got inf"),
    ("[detect]\nnms_radius = nan\n", "detect.nms_radius must be a finite number, got nan"),
    ("[tsdf]\nshape = [100000, 100000, 100000]\n", "tsdf.shape [100000, 100000, 100000] is 1e+15 voxels"),
])
def test_non_finite_numbers_and_huge_grids_are_refused(tmp_path, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=re.escape(f"bad.toml: {message}")):
        load_config(p)
    with pytest.raises(ConfigError, match="finite"):
        override(Config(), **{"labels.friction": float("inf")})


def test_added_settings_name_real_settings_and_fill_only_what_is_missing():
    from cpn_data.config import ADDED_SETTINGS, fill_added

    current = Config().to_dict()
    for dotted, value in ADDED_SETTINGS.items():
        section, key = dotted.split(".")
        assert key in current[section] and type(value) is type(current[section][key]), dotted
    # OUTs from before the thin objects' keys ran the paper's search, which the default now adds the fallback to
    assert override(Config(), **ADDED_SETTINGS).detect == dataclasses.replace(Config().detect, thin_height=0.0)
    stored = {"detect": {"ray_min": 0.01, "thin_height": 0.008}, "eval": {"rounds": 3}}
    filled = fill_added(stored)
    assert filled["detect"] == {"ray_min": 0.01, "thin_height": 0.008, "thin_ray_min": 0.004}
    assert filled["eval"] == {"rounds": 3} and "model" not in filled and "thin_ray_min" not in stored["detect"]
