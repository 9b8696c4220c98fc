"""cpn_eval.detect and ``cpn detect``: scene file in, grasps JSON (+ PNG) out."""
import dataclasses
import json
import re

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from cli import app
from cpn_data.config import Config, ModelConfig, TsdfConfig
from cpn_data.errors import ConfigError, InputError
from cpn_data.store import SceneData, write_scene
from cpn_eval.detect import detect_file
from cpn_eval.detector import PHASES
from tests.eval.synthetic import cube_on_table, grid_for

GRID = grid_for((64, 64, 48))
runner = CliRunner()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    vol = cube_on_table(0.04, GRID, (0.096, 0.096), yaw=0.3)
    clean = vol.tsdf
    path = tmp_path_factory.mktemp("scenes") / "cube.h5"
    write_scene(path, SceneData(
        voxel_size=GRID.voxel_size, origin=np.asarray(GRID.origin), truncation=vol.truncation, seed=0,
        num_objects=1, tsdf={2: np.clip(clean + 0.02, -1, 1), 4: clean}, tsdf_clean=clean, names=["cube"],
        poses=np.eye(4, dtype=np.float32)[None], scales=np.ones(1, np.float32),
        pos=np.zeros((0, 2, 3), np.float32), neg=np.zeros((0, 2, 3), np.float32),
        intrinsics=np.eye(3, dtype=np.float32), extrinsics=np.tile(np.eye(4, dtype=np.float32), (4, 1, 1))))
    return path


def test_detect_file_writes_the_grasps_json(scene, tmp_path):
    out, png = tmp_path / "g.json", tmp_path / "g.png"
    summary = detect_file(Config(), scene, out, scorer="antipodal", png=png, device="cpu")
    data = json.loads(out.read_text())
    assert summary["volume"] == data["volume"] == "tsdf/4" and summary["grasps"] == len(data["grasps"]) > 0
    g = data["grasps"][0]
    assert set(g) == {"position", "quaternion", "width", "score", "contacts"}
    assert abs(np.linalg.norm(np.subtract(*g["contacts"])) - g["width"]) < 1e-6
    assert abs(g["width"] - 0.04) < 0.005 and abs(np.linalg.norm(g["quaternion"]) - 1) < 1e-6
    assert all(data["timing_ms"][p] > 0 for p in PHASES) and data["timing_ms"]["total"] > 0
    assert data["config"]["detect"]["approaches"] == 32
    assert png.stat().st_size > 10_000
    assert not list(tmp_path.glob("*.tmp*"))


def test_volume_choice_and_errors(scene, tmp_path):
    out = tmp_path / "g.json"
    assert detect_file(Config(), scene, out, volume="tsdf/2", scorer="random")["volume"] == "tsdf/2"
    assert detect_file(Config(), scene, out, volume="tsdf_clean", scorer="random")["volume"] == "tsdf_clean"
    with pytest.raises(InputError, match=r"no volume 'tsdf/7' \(has tsdf/2, tsdf/4, tsdf_clean\)"):
        detect_file(Config(), scene, out, volume="tsdf/7", scorer="antipodal")
    with pytest.raises(ConfigError, match="unknown scorer 'best'"):
        detect_file(Config(), scene, out, scorer="best")
    with pytest.raises(InputError, match="scene file not found"):
        detect_file(Config(), tmp_path / "none.h5", out, scorer="antipodal")


def _checkpoint(path, voxel_size=0.003):
    from cpn_train.checkpoint import save_checkpoint
    from cpn_train.model import CPN

    torch.manual_seed(0)
    model = CPN(ModelConfig(encoder=(4, 8), decoder=(8, 4), feature_levels=2, mlp=(16,), groups=2))
    save_checkpoint(path, model, dataclasses.replace(TsdfConfig(), voxel_size=voxel_size), epoch=0, metrics={})
    return path


def test_cpn_scorer_from_a_checkpoint(scene, tmp_path):
    pytest.importorskip("cpn_train.checkpoint")
    ckpt = _checkpoint(tmp_path / "cpn.pt")
    out = tmp_path / "g.json"
    summary = detect_file(Config(), scene, out, scorer="cpn", checkpoint=ckpt, device="cpu")
    data = json.loads(out.read_text())
    assert summary["pairs"] > 50 and data["checkpoint"] == str(ckpt)
    assert all(data["timing_ms"][p] > 0 for p in PHASES)
    assert all(0 <= g["score"] <= 1 for g in data["grasps"])
    with pytest.raises(InputError, match="voxel_size"):
        detect_file(Config(), scene, out, scorer="cpn", checkpoint=_checkpoint(tmp_path / "b.pt", 0.004))


def test_bad_checkpoints_and_outputs_give_one_line(scene, tmp_path):
    pytest.importorskip("cpn_train.checkpoint")
    out = tmp_path / "g.json"
    not_weights = tmp_path / "list.pt"
    torch.save({"model": [1, 2], "config": {}, "epoch": 0}, not_weights)
    nan = _checkpoint(tmp_path / "nan.pt")
    state = torch.load(nan, weights_only=True)
    name = next(k for k, v in state["model"].items() if v.is_floating_point())
    state["model"][name] = torch.full_like(state["model"][name], float("nan"))
    torch.save(state, nan)
    for args, message in ([["--checkpoint", str(not_weights)], "list.pt: not a cpn checkpoint (its 'model' entry "
                                                                "is not a state dict of tensors)"],
                          [["--checkpoint", str(nan)], f"nan.pt: weights hold non-finite values (NaN or inf) in "
                                                       f"'{name}'"]):
        res = runner.invoke(app, ["detect", str(scene), "--out", str(out), "--scorer", "cpn", "--device", "cpu"]
                            + args)
        assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output, res.output
        assert not out.exists()
    res = runner.invoke(app, ["detect", str(scene), "--out", str(tmp_path), "--scorer", "random"])
    assert res.exit_code == 2 and f"--out {tmp_path}: is a folder" in res.output
    # outputs that would overwrite the scene or cannot be made are refused before anything is written
    before = scene.read_bytes()
    res = runner.invoke(app, ["detect", str(scene), "--out", str(scene), "--scorer", "random"])
    assert res.exit_code == 2 and f"--out {scene}: is the scene file itself" in res.output
    assert scene.read_bytes() == before
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    res = runner.invoke(app, ["detect", str(scene), "--out", str(out), "--png", str(a_file / "g.png"),
                              "--scorer", "random"])
    assert res.exit_code == 2 and f"--png {a_file / 'g.png'}: a folder on its path is a file" in res.output
    assert not out.exists()


def test_command(scene, tmp_path):
    out = tmp_path / "g.json"
    res = runner.invoke(app, ["detect", str(scene), "--out", str(out), "--scorer", "antipodal", "--volume", "tsdf/2",
                              "--device", "cpu"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout[res.stdout.index("{"):])["grasps"] == len(json.loads(out.read_text())["grasps"])
    assert "warning" not in res.stderr
    res = runner.invoke(app, ["detect", str(scene), "--out", str(out), "--scorer", "antipodal", "--volume", "tsdf/2",
                              "--checkpoint", str(tmp_path / "x.pt")])
    assert res.exit_code == 0 and f"--checkpoint {tmp_path / 'x.pt'} is not used" in res.stderr
    for args, message in ([["--volume", "tsdf/9"], "no volume 'tsdf/9'"],
                          [["--scorer", "cpn", "--checkpoint", str(tmp_path / "x.pt")], "checkpoint not found"],
                          [["--scorer", "nope"], "unknown scorer"],
                          [["--scorer", "antipodal", "--png", str(tmp_path)], "error:"]):
        res = runner.invoke(app, ["detect", str(scene), "--out", str(out)] + args)
        assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output, res.output


@pytest.mark.parametrize("key, value, message", [
    ("top_fraction", 2.0, "detect.top_fraction must be in (0, 1]"),
    ("approaches", 0, "detect.approaches must be positive"),
    ("ray_min", 0.09, "ray_min < ray_max"),
    ("max_occupied", -1, "detect.max_occupied must be >= 0"),
])
def test_bad_detect_settings_name_the_key(key, value, message):
    from cpn_data.config import config_from_dict

    with pytest.raises(ConfigError, match=re.escape(message)):
        config_from_dict({"detect": {key: value}})


def test_out_path_that_is_a_folder_gives_one_line(scene, tmp_path):
    res = runner.invoke(app, ["detect", str(scene), "--out", str(tmp_path), "--scorer", "random"])
    assert res.exit_code == 2 and "error:" in res.output and "Traceback" not in res.output


def test_the_scene_tray_keeps_the_hand_out_of_its_walls(tmp_path):
    from cpn_data.gripper import MAX_WIDTH
    from cpn_eval.collision import HandPoints, Obstacles
    from cpn_eval.detect import scene_walls
    from cpn_eval.detector import Grasp

    vol = cube_on_table(0.04, GRID, (0.03, 0.096))  # 1 cm from the tray's -x wall
    path = tmp_path / "edge.h5"
    write_scene(path, SceneData(
        voxel_size=GRID.voxel_size, origin=np.asarray(GRID.origin), truncation=vol.truncation, seed=0,
        num_objects=1, tsdf={4: vol.tsdf}, tsdf_clean=vol.tsdf, names=["cube"],
        poses=np.eye(4, dtype=np.float32)[None], scales=np.ones(1, np.float32),
        pos=np.zeros((0, 2, 3), np.float32), neg=np.zeros((0, 2, 3), np.float32),
        intrinsics=np.eye(3, dtype=np.float32), extrinsics=np.tile(np.eye(4, dtype=np.float32), (4, 1, 1))))
    cfg = Config()
    cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, tray_size=0.192),
                              detect=dataclasses.replace(cfg.detect, min_poses=400))
    walls = scene_walls(cfg, vol.tsdf.shape, {"origin": GRID.origin, "voxel_size": GRID.voxel_size})
    np.testing.assert_allclose(walls[0][0][:2, 3], [0.096, -0.0229], atol=1e-4)  # the -y wall, outside the grid
    obstacles, hand = Obstacles(walls), HandPoints(cfg.detect.collision_spacing)

    def in_walls(d):
        g = Grasp.from_dict(d)
        pts = hand.at_opening(min(g.width + cfg.gripper.width_margin, MAX_WIDTH)) @ g.pose[:3, :3].T + g.position
        return int(obstacles.count(torch.as_tensor(pts[None], dtype=torch.float32))[0])

    out = tmp_path / "g.json"
    detect_file(cfg, path, out, scorer="antipodal", device="cpu")
    data = json.loads(out.read_text())
    assert data["obstacles"] == "tray" and data["grasps"] and all(in_walls(g) == 0 for g in data["grasps"])
    detect_file(cfg, path, out, scorer="antipodal", device="cpu", tray=False)
    data = json.loads(out.read_text())
    assert data["obstacles"] is None and any(in_walls(g) > 0 for g in data["grasps"])


def test_command_without_the_tray(scene, tmp_path):
    out = tmp_path / "g.json"
    res = runner.invoke(app, ["detect", str(scene), "--out", str(out), "--scorer", "antipodal", "--device", "cpu",
                              "--no-tray"])
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["obstacles"] is None
