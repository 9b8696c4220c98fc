"""cpn eval-clutter end to end on a tiny object set: results.json, resume, shards, CLI."""
import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from cpn_data.config import load_config, override
from cpn_eval.clutter import evaluate, read_records
from tests.meshes import box, write_obj


@pytest.fixture(scope="module")
def objects(tmp_path_factory):
    folder = tmp_path_factory.mktemp("objects")
    write_obj(box([0.04, 0.04, 0.04]), folder / "cube.obj")
    write_obj(box([0.03, 0.05, 0.06]), folder / "block.obj")
    return folder


def _cfg(rounds=2):
    # the VGN protocol at half the image size, 2 objects per round: a few seconds per round
    return override(load_config(), **{"eval.robot": "hand", "eval.rounds": rounds, "eval.num_objects": [2],
                                      "eval.hand_width": 320, "eval.hand_height": 240, "eval.hand_focal": 270.0,
                                      "eval.png_attempts": 1})


def _outcomes(records):
    return [(r["index"], r["objects"], r["removed"], r["end"],
             [(a["reason"], a["grasp"]["position"]) for a in r["attempts"]]) for r in records]


@pytest.fixture(scope="module")
def full_run(objects, tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    return out, evaluate(_cfg(), str(objects), out, scorer="antipodal")


def test_results_json(full_run):
    out, results = full_run
    on_disk = json.loads((out / "results.json").read_text())
    s = on_disk["summary"]
    assert set(on_disk) >= {"summary", "by_count", "rounds", "config"}
    assert s["rounds"] == 2 and s["objects"] == sum(r["objects"] for r in on_disk["rounds"])
    assert s["attempts"] == sum(len(r["attempts"]) for r in on_disk["rounds"]) > 0
    assert s["gsr"] == round(s["successes"] / s["attempts"], 4) and s["dr"] == round(s["removed"] / s["objects"], 4)
    assert s["successes"] >= 1  # two plain boxes: the antipodal baseline lifts at least one
    for r in on_disk["rounds"]:
        assert r["end"] in ("cleared", "two_failures", "no_grasp", "max_attempts")
        for a in r["attempts"]:
            assert set(a["grasp"]) >= {"position", "quaternion", "width", "score"}
            assert a["timing_ms"]["detect"] > 0 and a["reason"] in ("success", "slipped", "collision")
    # every record names its environment, and results.json counts them and describes this one
    fp = on_disk["environment"]["fingerprint"]
    assert [r["environment"] for r in on_disk["rounds"]] == [fp, fp] and on_disk["environments"] == {fp: 2}
    assert on_disk["environment"]["packages"]["pybullet"]
    assert (out / "png" / "round_000000_scene.png").is_file()
    assert list((out / "png").glob("round_000000_attempt_0*.png"))


HALF_SIZES = {"cube": np.array([0.02, 0.02, 0.02]), "block": np.array([0.015, 0.025, 0.03])}  # the boxes above


def _gap(obj: dict, c) -> float:
    """Distance (m, world) of world point c from the surface of the recorded box ``obj`` as posed and scaled."""
    T, s = np.asarray(obj["pose"]), obj["scale"]
    p = (np.linalg.inv(T) @ np.r_[c, 1.0])[:3] / s
    q = np.abs(p) - HALF_SIZES[obj["name"]]
    return s * abs(np.linalg.norm(np.maximum(q, 0)) + min(q.max(), 0))


def test_each_attempt_records_the_objects_it_found(full_run):
    _, results = full_run
    on_surface = 0
    for r in results["rounds"]:
        for k, a in enumerate(r["attempts"]):
            before = a["objects_before"]
            assert len(before) == (r["objects"] if k == 0 else r["attempts"][k - 1]["objects_left"])
            for obj in before:
                T = np.asarray(obj["pose"])
                assert obj["name"] in HALF_SIZES and 0.5 < obj["scale"] < 2  # eval.pile_scale about 1
                assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-4) and T[2, 3] > 0  # resting, above
            assert 0.0 <= a["grasp"]["quality"] <= 1.0  # the pair's normal quality, logged beside the grasp
            # a lifted grasp held an object: its contacts lie on one of the boxes as posed and scaled
            if a["success"]:
                best = min(max(_gap(obj, c) for c in a["grasp"]["contacts"]) for obj in before)
                assert best < 0.004, best  # within about a voxel of the true surface
                on_surface += 1
    assert on_surface >= 1


def test_resume_gives_the_same_rounds(objects, full_run, tmp_path):
    evaluate(_cfg(rounds=1), str(objects), tmp_path, scorer="antipodal")  # a run stopped after round 0
    first = (tmp_path / "rounds" / "round_000000.json").stat().st_mtime_ns
    evaluate(_cfg(rounds=2), str(objects), tmp_path, scorer="antipodal")  # resumed
    assert (tmp_path / "rounds" / "round_000000.json").stat().st_mtime_ns == first  # not recomputed
    assert _outcomes(read_records(tmp_path / "rounds")) == _outcomes(full_run[1]["rounds"])


def test_shards_make_the_same_rounds(objects, full_run, tmp_path):
    evaluate(_cfg(), str(objects), tmp_path, scorer="antipodal", shard=(1, 2))
    records = read_records(tmp_path / "rounds")
    assert [r["index"] for r in records] == [1]
    assert _outcomes(records) == _outcomes(full_run[1]["rounds"][1:])


def test_cli_prints_the_table(objects, tmp_path):
    cfg_file = tmp_path / "eval.toml"
    cfg_file.write_text("[eval]\nhand_width = 320\nhand_height = 240\nhand_focal = 270.0\npng_attempts = 0\n")
    res = CliRunner().invoke(app, ["eval-clutter", "--objects", str(objects), "--out", str(tmp_path / "o"),
                                   "--robot", "hand", "--scorer", "random", "--rounds", "1", "--num-objects", "1",
                                   "--config", str(cfg_file)])
    assert res.exit_code == 0, res.output
    assert "GSR" in res.output and "all" in res.output
    results = json.loads((tmp_path / "o" / "results.json").read_text())
    assert results["config"]["scorer"] == "random" and results["summary"]["rounds"] == 1
    again = CliRunner().invoke(app, ["eval-clutter", "--objects", str(objects), "--out", str(tmp_path / "o"),
                                     "--robot", "hand", "--scorer", "random", "--rounds", "1", "--num-objects", "1",
                                     "--config", str(cfg_file)])  # resumed: nothing new to time
    assert again.exit_code == 0, again.output
    assert "no new attempt in this run" in again.output and "None" not in again.output


def test_cli_bad_option_is_one_line(objects, tmp_path):
    res = CliRunner().invoke(app, ["eval-clutter", "--objects", str(objects), "--out", str(tmp_path / "o"),
                                   "--robot", "legs"])
    assert res.exit_code == 2
    assert "eval.robot must be arm or hand" in res.output
    assert "Traceback" not in res.output
    res = CliRunner().invoke(app, ["eval-clutter", "--objects", str(objects), "--out", str(tmp_path / "o"),
                                   "--robot", "hand", "--open-loop", "--scorer", "random", "--checkpoint", "x.pt"])
    assert res.exit_code == 2 and "--open-loop is a way of running the arm" in res.output and "needs --robot arm" \
        in res.output
    assert "warning: --checkpoint x.pt is not used: only --scorer cpn reads it" in res.output
    assert not (tmp_path / "o").exists()


def test_other_settings_into_the_same_out_are_refused(objects, full_run, tmp_path):
    import shutil

    from cpn_data.errors import InputError

    out = tmp_path / "copy"
    shutil.copytree(full_run[0], out)
    # training settings never reach an evaluation: the finished rounds are reused, not refused
    before = read_records(out / "rounds")
    evaluate(override(_cfg(), **{"train.pairs_per_volume": 64}), str(objects), out, scorer="antipodal")
    assert read_records(out / "rounds") == before
    # an OUT written before detect.thin_height existed ran the paper's search, its off value: the default's thin
    # fallback is refused on it, naming the change, and the paper's search resumes it
    stored = json.loads((out / "config.json").read_text())
    for key in ("thin_height", "thin_ray_min"):
        del stored["config"]["detect"][key]
    (out / "config.json").write_text(json.dumps(stored))
    refused = "other settings: config.detect.thin_height (0.0 before, 0.008 now)"
    with pytest.raises(InputError, match=re.escape(refused)):
        evaluate(_cfg(), str(objects), out, scorer="antipodal")
    paper = override(_cfg(), **{"detect.thin_height": 0.0})
    evaluate(paper, str(objects), out, scorer="antipodal")
    assert read_records(out / "rounds") == before
    with pytest.raises(InputError, match="other settings: scorer"):
        evaluate(paper, str(objects), out, scorer="random")
    evaluate(_cfg(rounds=1), str(objects), out, scorer="random", overwrite=True)
    assert [r["index"] for r in read_records(out / "rounds")] == [0]
    assert json.loads((out / "config.json").read_text())["scorer"] == "random"


def test_cli_bad_scorer_or_checkpoint_is_one_error_before_any_round(objects, tmp_path):
    base = ["eval-clutter", "--objects", str(objects), "--robot", "hand", "--rounds", "2"]
    res = CliRunner().invoke(app, base + ["--out", str(tmp_path / "a"), "--scorer", "best"])
    assert res.exit_code == 2 and "unknown scorer 'best'" in res.output and "Traceback" not in res.output
    missing = tmp_path / "missing.pt"
    res = CliRunner().invoke(app, base + ["--out", str(tmp_path / "b"), "--checkpoint", str(missing)])
    assert res.exit_code == 2 and f"{missing}: checkpoint not found" in res.output
    broken = tmp_path / "broken.pt"
    broken.write_text("not a checkpoint")
    res = CliRunner().invoke(app, base + ["--out", str(tmp_path / "c"), "--checkpoint", str(broken)])
    assert res.exit_code == 2 and str(broken) in res.output and "Traceback" not in res.output
    # refused before the out folder is made: no round was recorded as failed
    assert not any((tmp_path / name).exists() for name in "abc")


def test_cli_exits_1_when_every_round_failed(objects, tmp_path, monkeypatch):
    from cpn_data.errors import InputError
    from cpn_eval import clutter

    def fail(*args, **kwargs):
        raise InputError("the simulation would not start")

    monkeypatch.setattr(clutter, "run_round", fail)
    res = CliRunner().invoke(app, ["eval-clutter", "--objects", str(objects), "--out", str(tmp_path / "o"),
                                   "--robot", "hand", "--scorer", "random", "--rounds", "2"])
    assert res.exit_code == 1, res.output
    assert "all 2 item(s) failed" in res.output and "the simulation would not start" in res.output
    results = json.loads((tmp_path / "o" / "results.json").read_text())
    assert results["rounds"] == [] and len(results["summary"]["failed_items"]) == 2


def test_damaged_records_and_outputs_are_named(objects, full_run, tmp_path):
    import shutil

    from cpn_data.errors import InputError

    out = tmp_path / "copy"
    shutil.copytree(full_run[0], out)
    record = out / "rounds" / "round_000001.json"
    for text, message in (("{cut sh", "round_000001.json: damaged record"),
                          ('{"x": 1}', "round_000001.json: not a record of eval-clutter")):
        record.write_text(text)
        with pytest.raises(InputError, match=re.escape(message) + ".*delete it to run that round again"):
            evaluate(_cfg(), str(objects), out, scorer="antipodal")
    (out / "config.json").write_text("[1]")
    with pytest.raises(InputError, match=r"config.json: unreadable .* pass --overwrite"):
        evaluate(_cfg(), str(objects), out, scorer="antipodal")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    res = CliRunner().invoke(app, ["eval-clutter", "--objects", str(objects), "--out", str(a_file)])
    assert res.exit_code == 2 and f"--out {a_file}: is a file; give a folder" in res.output, res.output


def test_a_mesh_label_meshes_rejects_fails_its_rounds_by_name(tmp_path):
    folder = tmp_path / "objects"
    folder.mkdir()
    mm = box([0.04, 0.04, 0.04])
    mm.apply_scale(1000.0)  # a 40 mm cube written in millimetres
    write_obj(mm, folder / "cube_mm.obj")
    res = CliRunner().invoke(app, ["eval-clutter", "--objects", str(folder), "--out", str(tmp_path / "o"),
                                   "--robot", "hand", "--scorer", "random", "--rounds", "1", "--num-objects", "1"])
    assert res.exit_code == 1, res.output
    assert "cube_mm.obj: largest extent 40.0 m looks like millimetres" in res.output
