"""label-meshes as a batch: determinism, shards, workers, bad input, resume, atomic outputs."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from cpn_data.config import Config, LabelsConfig, override
from cpn_data.errors import InputError
from cpn_data.labels import label_meshes
from cpn_data.store import read_labels
from tests import meshes

CFG = override(Config(), **{"labels.max_pairs": 200, "labels.png": False})
DATASETS = ["vertices", "faces", "normals", "pairs/p1", "pairs/p2", "pairs/n1", "pairs/n2", "pairs/label",
            "pairs/quality", "pairs/free_angles", "pairs/free_mask"]


def _datasets(path):
    with h5py.File(path, "r") as f:
        return {k: f[k][()] for k in DATASETS}


def _same_files(a: Path, b: Path):
    names = sorted(p.name for p in a.glob("*.h5"))
    assert names == sorted(p.name for p in b.glob("*.h5")) and names
    for n in names:
        da, db = _datasets(a / n), _datasets(b / n)
        for k in DATASETS:
            assert da[k].tobytes() == db[k].tobytes(), (n, k)


def test_schema_and_attributes(tmp_path):
    label_meshes(CFG, "primitives", tmp_path, limit=1)
    path = tmp_path / "labels" / "sphere_020.h5"
    with h5py.File(path, "r") as f:
        assert f.attrs["format_version"] == 1
        for key in ("object", "source", "scale", "friction", "max_width"):
            assert key in f.attrs
        assert f.attrs["max_width"] == pytest.approx(0.08)
        json.loads(f.attrs["config"])
        assert f["vertices"].dtype == np.float32 and f["faces"].dtype == np.int32
        assert f["pairs/label"].dtype == np.uint8 and f["pairs/free_angles"].dtype == np.uint8
    lab = read_labels(path)
    assert lab.p1.shape == lab.p2.shape == (lab.num_pairs, 3)
    np.testing.assert_array_equal(lab.free().sum(axis=1), lab.free_angles)
    assert lab.vertices.max(0) - lab.vertices.min(0) == pytest.approx(np.full(3, 0.02), abs=1e-3)


def test_same_seed_same_datasets_and_shards_match(tmp_path):
    label_meshes(CFG, "primitives", tmp_path / "a", limit=4, seed=3)
    label_meshes(CFG, "primitives", tmp_path / "b", limit=4, seed=3)
    _same_files(tmp_path / "a" / "labels", tmp_path / "b" / "labels")
    for i in range(2):
        label_meshes(CFG, "primitives", tmp_path / "s", limit=4, seed=3, shard=(i, 2))
    _same_files(tmp_path / "a" / "labels", tmp_path / "s" / "labels")
    label_meshes(CFG, "primitives", tmp_path / "c", limit=4, seed=4)
    a = read_labels(tmp_path / "a" / "labels" / "sphere_030.h5")
    c = read_labels(tmp_path / "c" / "labels" / "sphere_030.h5")
    assert not np.array_equal(a.p1, c.p1)


def test_workers_match_single_process(tmp_path):
    label_meshes(CFG, "primitives", tmp_path / "one", limit=3, seed=1)
    label_meshes(CFG, "primitives", tmp_path / "two", limit=3, seed=1, workers=2)
    _same_files(tmp_path / "one" / "labels", tmp_path / "two" / "labels")


def test_bad_inputs_are_recorded_and_batch_goes_on(tmp_path):
    src = tmp_path / "meshes"
    src.mkdir()
    meshes.write_obj(meshes.soup(meshes.box((0.04, 0.04, 0.05)), drop_faces=1), src / "a_soup.obj")
    (src / "b_empty.obj").write_text("")
    nan_box = meshes.box((0.04, 0.04, 0.04))
    v = nan_box.vertices.copy()
    v[0, 0] = np.nan
    meshes.write_obj(type(nan_box)(v, nan_box.faces, process=False), src / "c_nan.obj")
    meshes.write_obj(meshes.box((40.0, 40.0, 50.0)), src / "d_millimetres.obj")
    meshes.write_obj(meshes.sphere(0.04), src / "e_sphere.obj")
    summary = label_meshes(CFG, str(src), tmp_path / "out")
    assert summary["labelled"] == 2
    failed = summary["failed"]
    assert set(failed) == {"b_empty", "c_nan", "d_millimetres"}
    assert "empty" in failed["b_empty"] and "non-finite" in failed["c_nan"]
    assert "millimetres" in failed["d_millimetres"] and "--scale 0.001" in failed["d_millimetres"]
    on_disk = json.loads((tmp_path / "out" / "labels" / "summary.json").read_text())
    assert on_disk["counts"]["failed"] == 3 and on_disk["counts"]["ok"] == 2
    assert read_labels(tmp_path / "out" / "labels" / "a_soup.h5").label.sum() > 0
    assert not list((tmp_path / "out" / "labels").glob("*.tmp"))


def test_urdf_folder_with_scale(tmp_path):
    src = tmp_path / "urdfs"
    src.mkdir()
    meshes.write_obj(meshes.box((40.0, 30.0, 20.0)), src / "blockmm.obj")
    meshes.write_urdf(src / "block.urdf", "blockmm.obj", 0.001)
    summary = label_meshes(CFG, str(src), tmp_path / "out")
    assert summary["labelled"] == 1
    lab = read_labels(tmp_path / "out" / "labels" / "block.h5")
    np.testing.assert_allclose(np.ptp(lab.vertices, axis=0), [0.04, 0.03, 0.02], atol=1e-5)


def test_rerun_skips_finished_objects(tmp_path):
    label_meshes(CFG, "primitives", tmp_path, limit=2)
    first = {p: p.stat().st_mtime_ns for p in (tmp_path / "labels").glob("*.h5")}
    summary = label_meshes(CFG, "primitives", tmp_path, limit=3)
    assert summary["skipped"] == 2 and summary["labelled"] == 1
    for p, t in first.items():
        assert p.stat().st_mtime_ns == t


def test_killed_run_leaves_no_partial_h5_and_resumes(tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-c",
           "import sys; from cli import app; sys.argv=['cpn','label-meshes','--objects','primitives','--out',"
           f"'{out}','--limit','40','--max-pairs','300','--no-png']; app()"]
    proc = subprocess.Popen(cmd, cwd=Path(__file__).resolve().parents[2], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    labels = out / "labels"
    deadline = time.time() + 60
    while time.time() < deadline and len(list(labels.glob("*.h5"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(labels.glob("*.h5"))
    assert 3 <= len(done) < 40
    for p in done:
        read_labels(p)  # every file under its final name is complete
    summary = label_meshes(override(CFG, **{"labels.max_pairs": 300}), "primitives", out, limit=40)
    assert summary["skipped"] >= len(done) - 1 and summary["labelled"] + summary["skipped"] == 40
    assert not list(labels.glob("*.h5.tmp"))


def test_damaged_summary_is_kept_aside(tmp_path):
    labels = tmp_path / "labels"
    labels.mkdir()
    (labels / "summary.json").write_text("{not json")
    summary = label_meshes(CFG, "primitives", tmp_path, limit=1)
    assert summary["labelled"] == 1
    assert (labels / "summary.json.bad").read_text() == "{not json"
    assert json.loads((labels / "summary.json").read_text())["counts"]["ok"] == 1


def test_a_rerun_with_other_settings_is_refused_or_redone_with_overwrite(tmp_path):
    from typer.testing import CliRunner

    from cli import app

    runner = CliRunner()
    args = ["label-meshes", "--objects", "primitives", "--out", str(tmp_path), "--limit", "2", "--no-png"]
    assert runner.invoke(app, args + ["--max-pairs", "60"]).exit_code == 0
    assert runner.invoke(app, args + ["--max-pairs", "60", "--png"]).exit_code == 0  # pictures change no label
    res = runner.invoke(app, args + ["--max-pairs", "40"])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "made with other settings: labels.max_pairs (60 before, 40 now) (2 finished item(s) differ)" in res.output
    assert "--overwrite" in res.output
    assert json.loads((tmp_path / "labels" / "config.json").read_text())["labels"]["max_pairs"] == 60
    res = runner.invoke(app, args + ["--max-pairs", "40", "--overwrite"])
    assert res.exit_code == 0 and json.loads(res.stdout[res.stdout.index("{"):])["labelled"] == 2
    assert all(read_labels(p).config["labels"]["max_pairs"] == 40 for p in (tmp_path / "labels").glob("*.h5"))


def test_a_finished_file_that_cannot_be_read_is_named_and_redone_with_overwrite(tmp_path):
    from typer.testing import CliRunner

    from cli import app

    runner = CliRunner()
    args = ["label-meshes", "--objects", "primitives", "--out", str(tmp_path), "--limit", "2", "--no-png"]
    assert runner.invoke(app, args).exit_code == 0
    done = sorted((tmp_path / "labels").glob("*.h5"))
    done[0].write_bytes(done[0].read_bytes()[:300])  # cut short
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert done[0].name in res.output and "(1 finished item(s) cannot be read)" in res.output
    assert "other settings" not in res.output and "--overwrite" in res.output
    res = runner.invoke(app, args + ["--overwrite"])
    assert res.exit_code == 0 and json.loads(res.stdout[res.stdout.index("{"):])["labelled"] == 1
    assert read_labels(done[0]).config["labels"] == read_labels(done[1]).config["labels"]


def test_a_batch_where_every_item_fails_exits_non_zero(tmp_path):
    from typer.testing import CliRunner

    from cli import app

    src = tmp_path / "meshes"
    src.mkdir()
    (src / "junk.stl").write_bytes(np.random.default_rng(0).bytes(3000))
    (src / "noise.obj").write_bytes(b"\xff\xfe\x00" * 100)
    res = CliRunner().invoke(app, ["label-meshes", "--objects", str(src), "--out", str(tmp_path / "out")])
    assert res.exit_code == 1
    assert "error: all 2 item(s) failed, nothing was made" in res.stderr
    failed = json.loads(res.stdout)["failed"]  # stdout is the summary alone; per-item failures go to stderr
    assert "junk: " in res.stderr
    assert "junk.stl: not an STL mesh (neither a binary STL" in failed["junk"]
    assert "noise.obj: not an OBJ mesh (not text)" in failed["noise"]


def test_labels_made_before_the_merge_gap_read_as_gap_0(tmp_path):
    label_meshes(CFG, "primitives", tmp_path, limit=1)
    path = tmp_path / "labels" / "sphere_020.h5"
    with h5py.File(path, "r+") as f:  # as a file written before objects.merge_gap existed
        config = json.loads(f.attrs["config"])
        del config["objects"]["merge_gap"]
        f.attrs["config"] = json.dumps(config)
    with pytest.raises(InputError, match=r"objects\.merge_gap \(0\.0 before, 2e-05 now\)"):
        label_meshes(CFG, "primitives", tmp_path, limit=1)
    assert label_meshes(override(CFG, **{"objects.merge_gap": 0.0}), "primitives", tmp_path, limit=1)["skipped"] == 1


def test_unreadable_and_other_settings_items_are_named_together(tmp_path):
    from typer.testing import CliRunner

    from cli import app

    runner = CliRunner()
    args = ["label-meshes", "--objects", "primitives", "--out", str(tmp_path), "--limit", "2", "--no-png"]
    assert runner.invoke(app, args + ["--max-pairs", "60"]).exit_code == 0
    done = sorted((tmp_path / "labels").glob("*.h5"))
    with h5py.File(done[0], "a") as f:
        f.attrs["config"] = "{not json"  # damaged settings
    res = runner.invoke(app, args + ["--max-pairs", "40"])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "settings are not JSON" in res.output and "(1 finished item(s) cannot be read)" in res.output
    assert "made with other settings: labels.max_pairs (60 before, 40 now) (1 finished item(s) differ)" in res.output
