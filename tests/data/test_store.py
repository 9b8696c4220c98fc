"""HDF5 store round trips."""
import h5py
import numpy as np
import pytest

from cpn_data.errors import InputError
from cpn_data.store import ObjectLabels, SceneData, read_labels, read_scene, read_scene_volume, scene_stats, \
    write_labels, write_scene


def _labels(rng):
    m = 20
    free = rng.random((m, 64)) > 0.5
    return ObjectLabels(object="x", source="src", scale=1.0, friction=0.3, max_width=0.08, approach_angles=64,
                        vertices=rng.random((10, 3)), faces=rng.integers(0, 10, (5, 3)), normals=rng.random((10, 3)),
                        p1=rng.random((m, 3)), p2=rng.random((m, 3)), n1=rng.random((m, 3)), n2=rng.random((m, 3)),
                        label=rng.integers(0, 2, m), quality=rng.random(m), free_angles=free.sum(1),
                        free_mask=np.packbits(free, axis=1), config={"a": 1})


def test_labels_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    lab = _labels(rng)
    write_labels(tmp_path / "x.h5", lab)
    back = read_labels(tmp_path / "x.h5")
    np.testing.assert_allclose(back.p1, lab.p1.astype(np.float32))
    np.testing.assert_array_equal(back.free(), np.unpackbits(lab.free_mask, axis=1).astype(bool))
    assert back.config == {"a": 1} and back.object == "x"
    assert not list(tmp_path.glob("*.tmp"))


def test_scene_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    sc = SceneData(voxel_size=0.003, origin=np.zeros(3), truncation=0.005, seed=1, num_objects=2,
                   tsdf={6: rng.random((4, 5, 6)) * 2 - 1}, tsdf_clean=rng.random((4, 5, 6)),
                   names=["a", "b"], poses=np.tile(np.eye(4), (2, 1, 1)), scales=np.ones(2),
                   pos=rng.random((3, 2, 3)), neg=rng.random((4, 2, 3)), intrinsics=np.eye(3),
                   extrinsics=np.tile(np.eye(4), (6, 1, 1)), stats={"label_stats": {"positives": 3}})
    write_scene(tmp_path / "s.h5", sc)
    assert scene_stats(tmp_path / "s.h5") == {"label_stats": {"positives": 3}}
    back = read_scene(tmp_path / "s.h5")
    assert back.names == ["a", "b"] and list(back.tsdf) == [6] and back.shape == (4, 5, 6)
    np.testing.assert_allclose(back.tsdf[6], sc.tsdf[6], atol=1e-3)  # stored as float16
    np.testing.assert_allclose(back.pos, sc.pos.astype(np.float32))


def _scene(rng, by_views: bool) -> SceneData:
    pos, neg = rng.random((5, 2, 3)), rng.random((6, 2, 3))
    return SceneData(voxel_size=0.003, origin=np.zeros(3), truncation=0.005, seed=1, num_objects=2,
                     tsdf={2: rng.random((4, 5, 6)), 6: rng.random((4, 5, 6))}, tsdf_clean=rng.random((4, 5, 6)),
                     names=["a", "b"], poses=np.tile(np.eye(4), (2, 1, 1)), scales=np.ones(2), pos=pos, neg=neg,
                     intrinsics=np.eye(3), extrinsics=np.tile(np.eye(4), (6, 1, 1)),
                     pairs_by_views={2: (pos[:2], neg[3:]), 6: (pos, neg)} if by_views else {})


def test_per_volume_pairs_round_trip_and_old_files_fall_back(tmp_path):
    rng = np.random.default_rng(1)
    sc = _scene(rng, by_views=True)
    write_scene(tmp_path / "s.h5", sc)
    back = read_scene(tmp_path / "s.h5")
    assert sorted(back.pairs_by_views) == [2, 6]
    np.testing.assert_allclose(back.pairs_by_views[2][0], sc.pos[:2].astype(np.float32))
    _, pos2, neg2, _ = read_scene_volume(tmp_path / "s.h5", 2)
    assert len(pos2) == 2 and len(neg2) == 3  # tsdf/2 gets its own pairs
    _, pos6, neg6, _ = read_scene_volume(tmp_path / "s.h5", 6)
    _, pos_c, neg_c, _ = read_scene_volume(tmp_path / "s.h5", "clean")
    assert len(pos6) == len(pos_c) == 5 and len(neg6) == len(neg_c) == 6
    with h5py.File(tmp_path / "s.h5", "r") as f:  # the all-views set is stored once
        assert f.attrs["format_version"] == 2 and f["pairs/6/pos"].id == f["pairs/pos"].id
    # a version 1 file (no pairs/<n>): every volume falls back to the all-views pairs
    write_scene(tmp_path / "old.h5", _scene(rng, by_views=False))
    with h5py.File(tmp_path / "old.h5", "r+") as f:
        f.attrs["format_version"] = 1
    assert read_scene(tmp_path / "old.h5").pairs_by_views == {}
    _, pos_old, neg_old, _ = read_scene_volume(tmp_path / "old.h5", 2)
    assert len(pos_old) == 5 and len(neg_old) == 6


def test_unreadable_files_name_the_file(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    with pytest.raises(InputError, match="bad.h5"):
        read_labels(bad)
    with pytest.raises(InputError, match="not found"):
        read_scene(tmp_path / "missing.h5")


def test_a_file_of_the_other_kind_or_with_damaged_data_is_named(tmp_path):
    from tests.train.train_fixtures import damage_dataset, write_scenes

    write_labels(tmp_path / "x.h5", _labels(np.random.default_rng(0)))
    with pytest.raises(InputError, match=r"x.h5: not a scene file \(it is a labels file\)"):
        read_scene(tmp_path / "x.h5")
    scene = write_scenes(tmp_path, 1)[0]
    with pytest.raises(InputError, match=r"scene_000.h5: not a labels file \(it is a scene file\)"):
        read_labels(scene)
    damage_dataset(scene, "tsdf_clean")
    with pytest.raises(InputError, match=r"scene_000.h5: damaged scene file \(Can't synchronously read data"):
        read_scene(scene)


def test_commands_given_a_labels_file_for_a_scene_say_so(tmp_path):
    from typer.testing import CliRunner

    from cli import app

    write_labels(tmp_path / "x.h5", _labels(np.random.default_rng(0)))
    runner = CliRunner()
    for args in (["detect", str(tmp_path / "x.h5"), "--out", str(tmp_path / "g.json"), "--scorer", "random"],
                 ["show-scene", str(tmp_path / "x.h5"), "--out", str(tmp_path / "png")]):
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and "Traceback" not in res.output
        assert f"error: {tmp_path / 'x.h5'}: not a scene file (it is a labels file)" in res.output, res.output
