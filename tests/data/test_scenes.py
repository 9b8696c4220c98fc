"""``make-scenes`` end to end: settled scenes, labels in them, reproducibility, resuming, errors, CLI."""
import hashlib
import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from cpn_data import gripper, scenes, store
from cpn_data.config import load_config, override
from cpn_data.errors import InputError
from cpn_data.geometry import grasp_frames, invert_transform, transform_points
from cpn_data.grid import Grid, trilinear
from cpn_data.labels import label_object
from cpn_data.objects import resolve_objects
from cpn_data.scene_labels import APPROACH_MAX_Z, DEPTH_STEP, PullBack, SceneObject, wall_points, world_pairs
from cpn_data.scenes import make_scenes, object_shape, scene_tray, settle_scene, workspace_bounds

NAMES = ["cube_040", "box_020x040x060", "cylinder_030x060", "block_channel_00", "cube_030"]
SEED = 7


@pytest.fixture(scope="module")
def cfg():
    return override(load_config(), **{"scene.views": 3, "scene.save_views": [1, 3], "scene.num_objects": [3, 4],
                                      "scene.width": 320, "scene.height": 240, "labels.max_pairs": 300})


@pytest.fixture(scope="module")
def labels_dir(cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("labels")
    specs = {s.name: s for s in resolve_objects(cfg, "primitives")}
    for k, name in enumerate(NAMES):
        store.write_labels(out / f"{name}.h5", label_object(specs[name], cfg, np.random.default_rng([0, k])))
    return out


@pytest.fixture(scope="module")
def reference(cfg, labels_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    summary = make_scenes(cfg, NAMES, labels_dir, out, 2, seed=SEED)
    return out / "scenes", summary


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_scenes_are_written_with_the_documented_contents(cfg, reference):
    folder, summary = reference
    assert summary["made"] == 2 and not summary["failed"]
    assert set(summary["phase_seconds"]) == {"settle", "render", "noise", "fuse", "label"}
    records = json.loads((folder / "summary.json").read_text())["items"]
    lo, hi = workspace_bounds(cfg)
    for k in range(2):
        sc = store.read_scene(folder / f"scene_{k:06d}.h5")
        assert sorted(sc.tsdf) == [1, 3] and sc.tsdf_clean.shape == tuple(cfg.tsdf.shape)
        assert sc.seed == SEED and sc.num_objects == len(sc.names) == len(sc.poses) <= cfg.scene.num_objects[k]
        assert set(sc.names) <= set(NAMES)
        assert len(sc.pos) >= cfg.scene.min_pairs and len(sc.neg) >= cfg.scene.min_pairs
        assert sc.extrinsics.shape == (3, 4, 4) and sc.intrinsics.shape == (3, 3)
        assert np.all(sc.poses[:, :3, 3] >= lo) and np.all(sc.poses[:, :3, 3] <= hi)
        grid = Grid.from_config(cfg.tsdf)
        assert grid.contains(sc.pos.reshape(-1, 3)).all() and grid.contains(sc.neg.reshape(-1, 3)).all()
        assert sc.config["scene"]["views"] == 3 and sc.depth_clean is None
        # every volume has its own pairs; those of all three views are the all-views set
        assert sorted(sc.pairs_by_views) == [1, 3]
        np.testing.assert_array_equal(sc.pairs_by_views[3][0], sc.pos)
        assert cfg.scene.min_pairs <= len(sc.pairs_by_views[1][0]) <= len(sc.pos)
        assert records[f"scene_{k:06d}"]["pairs_by_views"]["1"][0] == len(sc.pairs_by_views[1][0])
        assert records[f"scene_{k:06d}"]["timing"]["label"] > 0


def _exact_free(objects, i, p1, p2, tray, width_margin, pull_back) -> list[int]:
    """Approach angles of pair (p1, p2) of object i free in the scene, by the exact box test (no margin), with the
    hand moved back from the table as ``pull_back`` says (DEPTH_STEP rounding: the labels' depths)."""
    wp = world_pairs(objects[i])
    row = int(np.argmin(np.linalg.norm(wp["p1"] - p1, axis=1) + np.linalg.norm(wp["p2"] - p2, axis=1)))
    k = wp["free"].shape[1]
    t = 2 * np.pi * np.arange(k) / k
    z = np.cos(t)[:, None] * wp["e1"][row] + np.sin(t)[:, None] * wp["e2"][row]
    frames = grasp_frames(np.repeat(p1[None], k, 0), np.repeat(p2[None], k, 0), z)
    boxes = gripper.hand_boxes(min(np.linalg.norm(p2 - p1) + width_margin, gripper.MAX_WIDTH))
    corners = np.array([[b[ix, 0], b[iy, 1], b[iz, 2]] for b in boxes for ix in (0, 1) for iy in (0, 1)
                        for iz in (0, 1)])  # (8 B, 3) TCP frame
    others = np.concatenate([o.world_vertices() for j, o in enumerate(objects) if j != i]
                            + [wall_points(tray, 0.003)])
    others = others[np.linalg.norm(others - 0.5 * (p1 + p2), axis=1) < 0.2]  # the hand reaches < 0.17 m
    free = []
    for a in np.flatnonzero(wp["free"][row] & (z[:, 2] <= APPROACH_MAX_Z)):
        low, down = transform_points(frames[a], corners)[:, 2].min(), -z[a, 2]
        if pull_back is not None and low < pull_back.clearance and down > 1e-9:
            steps = np.ceil(round((pull_back.clearance - low) / down / DEPTH_STEP, 6))
            depth = min(steps * DEPTH_STEP, pull_back.max_depth)
            frames[a, :3, 3] -= depth * z[a]
            low += depth * down
        if low < 0.0:
            continue  # under the table
        if gripper.points_in_boxes(transform_points(invert_transform(frames[a]), others), boxes).any():
            continue
        free.append(int(a))
    return free


def test_saved_positives_lie_on_the_clean_surface_and_have_a_free_approach(cfg, reference, labels_dir):
    folder, _ = reference
    tray = scene_tray(cfg)
    for k in range(2):
        sc = store.read_scene(folder / f"scene_{k:06d}.h5")
        grid = Grid(tuple(sc.origin), sc.shape, sc.voxel_size)
        for end in (0, 1):  # both contacts near the noise-free surface
            assert (np.abs(trilinear(sc.tsdf_clean, sc.pos[:, end])) < cfg.scene.surface_threshold).all()
        objects = [SceneObject(scenes.load_object(labels_dir, n), T.astype(np.float64)) for n, T in
                   zip(sc.names, sc.poses)]
        pos = grid.voxel_to_world(sc.pos.astype(np.float64))
        owners = []
        for p1, p2 in pos:  # which object each positive belongs to
            d = [np.min(np.linalg.norm(world_pairs(o)["p1"] - p1, axis=1)) for o in objects]
            owners.append(int(np.argmin(d)))
        rng = np.random.default_rng(0)
        for m in rng.choice(len(pos), size=min(12, len(pos)), replace=False):
            free = _exact_free(objects, owners[m], pos[m, 0], pos[m, 1], tray, cfg.gripper.width_margin,
                               PullBack.from_config(cfg))
            assert free, f"scene {k}: positive {m} has no collision-free approach"


@pytest.mark.parametrize("mode", ["pile", "packed", "stacked"])
def test_settled_objects_are_at_rest_inside_the_workspace(cfg, labels_dir, mode):
    cfg = override(cfg, **{"scene.mode": mode})
    rng = np.random.default_rng(1)
    shapes = [object_shape(cfg, scenes.load_object(labels_dir, n), [labels_dir], (0.5, 0.5, 0.5, 1.0))
              for n in NAMES + NAMES[:3]]
    world, info = settle_scene(cfg, shapes, rng)
    try:
        assert info["at_rest"] and info["removed"] == [] and len(world.bodies) == info["placed"] >= 6
        lin, ang = world.speeds()
        assert lin.max() < cfg.scene.rest_speed and ang.max() < cfg.scene.rest_angular_speed
        lo, hi = workspace_bounds(cfg)
        com = np.array([b.centre_of_mass() for b in world.bodies])
        assert np.all(com >= lo) and np.all(com <= hi)
        if mode == "stacked":  # dropped onto each other: higher than a single layer
            assert com[:, 2].max() > 0.04
    finally:
        world.close()


def test_workers_and_shards_make_identical_files(cfg, labels_dir, reference, tmp_path):
    folder, _ = reference
    make_scenes(cfg, NAMES, labels_dir, tmp_path / "w2", 2, workers=2, seed=SEED)
    for shard in ((0, 2), (1, 2)):
        make_scenes(cfg, NAMES, labels_dir, tmp_path / "sh", 2, shard=shard, seed=SEED)
    for k in range(2):
        name = f"scene_{k:06d}.h5"
        assert _digest(tmp_path / "w2" / "scenes" / name) == _digest(folder / name)
        assert _digest(tmp_path / "sh" / "scenes" / name) == _digest(folder / name)


def test_resume_skips_finished_scenes_and_an_interrupt_leaves_no_partial_file(cfg, labels_dir, reference, tmp_path,
                                                                              monkeypatch):
    folder, _ = reference
    out = tmp_path / "resume" / "scenes"
    out.mkdir(parents=True)
    (out / "scene_000000.h5").write_bytes((folder / "scene_000000.h5").read_bytes())
    before = (out / "scene_000000.h5").stat().st_mtime_ns
    real_put, calls = store._put, []

    def failing_put(*args, **kwargs):  # killed in the middle of writing scene 1
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real_put(*args, **kwargs)

    monkeypatch.setattr(store, "_put", failing_put)
    with pytest.raises(KeyboardInterrupt):
        make_scenes(cfg, NAMES, labels_dir, tmp_path / "resume", 2, seed=SEED)
    assert sorted(p.name for p in out.glob("scene_*")) == ["scene_000000.h5"]  # no partial or .tmp file
    monkeypatch.setattr(store, "_put", real_put)
    summary = make_scenes(cfg, NAMES, labels_dir, tmp_path / "resume", 2, seed=SEED)
    assert summary["made"] == 1 and summary["skipped"] == 1
    assert (out / "scene_000000.h5").stat().st_mtime_ns == before  # not recomputed
    assert _digest(out / "scene_000001.h5") == _digest(folder / "scene_000001.h5")
    again = make_scenes(cfg, NAMES, labels_dir, tmp_path / "resume", 2, seed=SEED)
    assert again["made"] == 0 and again["skipped"] == 2


def test_missing_labels_and_an_escaping_object_are_recorded(cfg, labels_dir, tmp_path, monkeypatch):
    real_drop = scenes.drop_objects

    def drop_and_throw(world, *args, **kwargs):
        bodies = real_drop(world, *args, **kwargs)
        bodies[-1].set_velocity([0.0, 2.0, 2.0])  # over the +y wall
        return bodies

    monkeypatch.setattr(scenes, "drop_objects", drop_and_throw)
    summary = make_scenes(cfg, NAMES + ["not_labelled"], labels_dir, tmp_path, 1, seed=SEED)
    assert summary["missing_labels"] == ["not_labelled"]
    on_disk = json.loads((tmp_path / "scenes" / "summary.json").read_text())
    assert on_disk["missing_labels"] == ["not_labelled"]
    record = on_disk["items"]["scene_000000"]
    assert record["status"] == "ok" and len(record["removed"]) == 1
    assert record["objects"] == record["placed"] - 1 == 2
    sc = store.read_scene(tmp_path / "scenes" / "scene_000000.h5")
    assert sc.num_objects == 2
    with pytest.raises(InputError, match="no labels for any"):
        make_scenes(cfg, ["not_labelled"], labels_dir, tmp_path, 1)


def test_empty_depth_and_corrupt_labels_fail_their_scenes_only(cfg, labels_dir, tmp_path, monkeypatch):
    real_render = scenes.camera.render

    def blind(*args, **kwargs):
        rgb, depth, seg = real_render(*args, **kwargs)
        return rgb, np.zeros_like(depth), seg

    monkeypatch.setattr(scenes.camera, "render", blind)
    summary = make_scenes(cfg, NAMES, labels_dir, tmp_path / "blind", 2, seed=SEED)
    assert summary["made"] == 0 and len(summary["failed"]) == 2
    assert all("view 0: the clean depth image is all zero" in r for r in summary["failed"].values())
    assert not list((tmp_path / "blind" / "scenes").glob("*.h5*"))
    monkeypatch.setattr(scenes.camera, "render", real_render)
    bad = tmp_path / "bad_labels"
    bad.mkdir()
    (bad / "broken.h5").write_bytes(b"not hdf5")
    summary = make_scenes(cfg, ["broken"], bad, tmp_path / "broken", 1, seed=SEED)
    assert "broken.h5: not a readable HDF5 labels file" in summary["failed"]["scene_000000"]


def test_cli_make_scenes_and_show_scene(labels_dir, tmp_path):
    from cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["make-scenes", "--objects", "primitives", "--labels", str(labels_dir), "--out",
                              str(tmp_path), "--num-scenes", "1", "--num-objects", "3", "--views", "2",
                              "--save-depth", "--seed", "3"])
    assert res.exit_code == 0, res.output
    assert '"made": 1' in res.output and "missing_labels" in res.output
    scene = tmp_path / "scenes" / "scene_000000.h5"
    sc = store.read_scene(scene, depth=True)
    assert sc.depth_clean.shape == (2, 480, 640) and (sc.depth_noisy > 0).mean() > 0.5
    res = runner.invoke(app, ["show-scene", str(scene), "--out", str(tmp_path / "png")])
    assert res.exit_code == 0, res.output
    pngs = sorted((tmp_path / "png").glob("*.png"))
    assert [p.name for p in pngs] == ["scene_000000_pairs.png", "scene_000000_tsdf.png", "scene_000000_views.png"]
    assert all(p.stat().st_size > 10_000 for p in pngs)
    res = runner.invoke(app, ["make-scenes", "--objects", "primitives", "--labels", str(labels_dir), "--out",
                              str(tmp_path), "--num-scenes", "1", "--shard", "3/2"])
    assert res.exit_code == 2 and "error: --shard 3/2" in res.output and "Traceback" not in res.output


def test_a_scene_that_blows_up_is_retried_with_a_new_seed(cfg, labels_dir, tmp_path, monkeypatch):
    real_drop, calls = scenes.drop_objects, []

    def drop_and_kick(world, *args, **kwargs):
        bodies = real_drop(world, *args, **kwargs)
        calls.append(1)
        if len(calls) == 1:  # only the first attempt blows up
            bodies[0].set_velocity([0.0, 0.0, 50.0])
        return bodies

    monkeypatch.setattr(scenes, "drop_objects", drop_and_kick)
    summary = make_scenes(cfg, NAMES, labels_dir, tmp_path, 1, seed=SEED)
    assert summary["made"] == 1 and len(calls) == 2
    record = json.loads((tmp_path / "scenes" / "summary.json").read_text())["items"]["scene_000000"]
    assert record["attempts"] == 2 and record["retries"][0].startswith("attempt 0: simulation blew up (a body at")
    assert store.read_scene(tmp_path / "scenes" / "scene_000000.h5").stats["attempts"] == 2


def test_show_scene_finds_the_labels_from_another_folder_and_says_what_it_cannot_draw(
        cfg, labels_dir, tmp_path, monkeypatch):
    from cli import app

    runner = CliRunner()
    monkeypatch.chdir(labels_dir.parent)  # a relative --labels, as a user types it
    res = runner.invoke(app, ["make-scenes", "--objects", "primitives", "--labels", labels_dir.name, "--out",
                              str(tmp_path / "data"), "--num-scenes", "1", "--num-objects", "3", "--views", "2"])
    assert res.exit_code == 0, res.output
    scene = tmp_path / "data" / "scenes" / "scene_000000.h5"
    assert store.read_scene(scene).stats["labels_dir"] == str(labels_dir.resolve())
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["show-scene", str(scene), "--out", "png"])
    assert res.exit_code == 0 and "warning" not in res.stderr, res.output
    config = dict(store.read_scene(scene).config)  # made when the object counts had no bound
    config["scene"] = dict(config["scene"], num_objects=[150])
    with h5py.File(scene, "r+") as f:
        f.attrs["config"] = json.dumps(config)
    res = runner.invoke(app, ["show-scene", str(scene), "--out", "png"])
    assert res.exit_code == 0 and "warning" not in res.stderr, res.output
    res = runner.invoke(app, ["show-scene", str(scene), "--out", "png", "--labels", "nowhere"])
    assert res.exit_code == 2 and "error: --labels nowhere: not a folder" in res.output  # a given folder must exist
    stats = dict(store.read_scene(scene).stats, labels_dir=str(tmp_path / "moved"))  # the recorded one is gone
    with h5py.File(scene, "r+") as f:
        f.attrs["stats"] = json.dumps(stats)
    res = runner.invoke(app, ["show-scene", str(scene), "--out", "png"])
    assert res.exit_code == 0 and "moved not found (pass --labels)" in res.stderr
    assert "the colour and depth columns of scene_000000_views.png left blank" in res.stderr
    bad = tmp_path / "bad_labels"
    bad.mkdir()
    for path in labels_dir.glob("*.h5"):
        (bad / path.name).write_bytes(path.read_bytes())
    name = store.read_scene(scene).names[0]
    (bad / f"{name}.h5").write_bytes(b"not hdf5")
    res = runner.invoke(app, ["show-scene", str(scene), "--out", "png", "--labels", str(bad)])
    assert res.exit_code == 0 and f"{name}.h5: not a readable HDF5 labels file" in res.stderr


def test_a_rerun_with_other_scene_settings_is_refused(cfg, labels_dir, reference, tmp_path):
    import shutil

    out = tmp_path / "again"
    shutil.copytree(reference[0], out / "scenes")
    other = override(cfg, **{"scene.mismatch_ratio": 2.0})
    with pytest.raises(InputError, match=r"scene_000000.h5: made with other settings: scene.mismatch_ratio "
                                         r"\(1.0 before, 2.0 now\) \(2 finished item\(s\) differ\); pass --overwrite"):
        make_scenes(other, NAMES, labels_dir, out, 2, seed=SEED)
    assert make_scenes(cfg, NAMES, labels_dir, out, 2, seed=SEED)["skipped"] == 2


def test_the_labels_grasp_depth_settings_count_as_scene_settings(cfg, labels_dir, reference, tmp_path):
    import shutil

    out = tmp_path / "again"
    shutil.copytree(reference[0], out / "scenes")
    deeper = override(cfg, **{"detect.pad_margin": 0.001})  # the hand check's pull-back reaches 1 mm further
    with pytest.raises(InputError, match=r"detect.pad_margin \(0.002 before, 0.001 now\)"):
        make_scenes(deeper, NAMES, labels_dir, out, 2, seed=SEED)
    off = override(cfg, **{"scene.depth_rule": False, "detect.pad_margin": 0.001})
    with pytest.raises(InputError, match=r"scene.depth_rule \(true before, false now\) \(2 finished"):
        make_scenes(off, NAMES, labels_dir, out, 2, seed=SEED)
