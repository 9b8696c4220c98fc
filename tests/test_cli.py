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


def test_object_counts_past_the_bound_give_one_line(tmp_path):
    for cmd in (["make-scenes", "--objects", "primitives", "--labels", str(tmp_path), "--out", str(tmp_path / "s"),
                 "--num-scenes", "1"],
                ["eval-clutter", "--objects", "primitives", "--out", str(tmp_path / "e"), "--scorer", "antipodal"]):
        res = runner.invoke(app, cmd + ["--num-objects", "5,500"])
        assert res.exit_code == 2 and "Traceback" not in res.output
        assert "num_objects must be" in res.output and "from 1 to 100, got [5, 500]" in res.output
    assert not (tmp_path / "s").exists() and not (tmp_path / "e").exists()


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


def test_usage_mistakes_are_one_line_from_the_entry_point(tmp_path, capsys):
    import pytest

    from cli import main

    for args, message in ([["label-meshes", "--objects", "primitives", "--out", str(tmp_path), "--workers", "0"],
                           "error: cpn label-meshes: Invalid value for '--workers'"],
                          [["label-meshes", "--objects", "primitives", "--out", str(tmp_path), "--seed", "-1"],
                           "error: cpn label-meshes: Invalid value for '--seed'"],
                          [["label-meshes", "--objects", "primitives"], "error: cpn label-meshes: Missing option '--out'"],
                          [["detect", "x.h5", "--no-such"], "error: cpn detect: No such option: --no-such"]):
        with pytest.raises(SystemExit) as stop:
            main(args)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.startswith(message) and len(err.strip().splitlines()) == 1, err
    with pytest.raises(SystemExit) as stop:  # a command's own errors keep their line and exit code
        main(["objects", str(tmp_path / "none")])
    assert stop.value.code == 2 and "not a built-in set" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main(["objects", "--help"])
    assert stop.value.code == 0 and "Usage" in capsys.readouterr().out


def test_a_binary_config_file_is_one_line(tmp_path):
    binary = tmp_path / "model.pt"
    binary.write_bytes(b"\x80\x02\xff\xfe" * 64)  # e.g. a checkpoint given as --config
    res = runner.invoke(app, ["label-meshes", "--objects", "primitives", "--out", str(tmp_path / "o"), "--config",
                              str(binary)])
    assert res.exit_code == 2 and f"{binary}: not a TOML file (not UTF-8 text)" in res.output, res.output
