"""The CLI: thin commands, one-line errors."""
import json

from typer.testing import CliRunner

from cli import app

runner = CliRunner()


def test_label_meshes_command(tmp_path):
    res = runner.invoke(app, ["label-meshes", "--objects", "primitives", "--out", str(tmp_path), "--limit", "2",
                              "--max-pairs", "100", "--no-png"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    assert summary["labelled"] == 2 and summary["pairs"] > 0
    assert (tmp_path / "labels" / "sphere_020.h5").exists()


def test_bad_options_give_one_line(tmp_path):
    res = runner.invoke(app, ["label-meshes", "--objects", "primitives", "--out", str(tmp_path), "--shard", "3/2"])
    assert res.exit_code == 2 and "--shard 3/2" in res.output and "Traceback" not in res.output
    res = runner.invoke(app, ["label-meshes", "--objects", str(tmp_path / "none"), "--out", str(tmp_path)])
    assert res.exit_code == 2 and "not a built-in set" in res.output
    bad = tmp_path / "c.toml"
    bad.write_text("[label]\n")
    res = runner.invoke(app, ["label-meshes", "--objects", "primitives", "--out", str(tmp_path), "--config", str(bad)])
    assert res.exit_code == 2 and "unknown key 'label'" in res.output


def test_objects_lists_sizes():
    res = runner.invoke(app, ["objects", "primitives"])
    assert res.exit_code == 0
    assert "sphere_020" in res.output and "20.0 x" in res.output and "191 objects" in res.output


def test_file_system_mistakes_give_one_line(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    res = runner.invoke(app, ["label-meshes", "--objects", "primitives", "--out", str(a_file / "sub"), "--limit", "1"])
    assert res.exit_code == 2 and "error:" in res.output and "Traceback" not in res.output


def test_an_output_folder_that_is_a_file_is_named(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for args, option in ([["label-meshes", "--objects", "primitives", "--limit", "1", "--out"], "--out"],
                         [["make-scenes", "--objects", "primitives", "--labels", str(tmp_path), "--num-scenes", "1",
                           "--out"], "--out"],
                         [["show-scene", str(a_file), "--out"], "--out"],
                         [["train", "--data", str(tmp_path), "--run"], "--run"]):
        res = runner.invoke(app, args + [str(a_file)])
        assert res.exit_code == 2 and f"error: {option} {a_file}: is a file; give a folder" in res.output, res.output


def test_non_finite_and_huge_config_values_give_one_line(tmp_path):
    bad = tmp_path / "c.toml"
    for text, message in (("[tsdf]\nvoxel_size = inf\n", "tsdf.voxel_size must be a finite number, got inf"),
                          ("[tsdf]\nshape = [100000, 100000, 100000]\n", "GiB to fuse, more than this machine")):
        bad.write_text(text)
        res = runner.invoke(app, ["label-meshes", "--objects", "primitives", "--out", str(tmp_path), "--config",
                                  str(bad)])
        assert res.exit_code == 2 and f"{bad}: " in res.output and message in res.output, res.output
