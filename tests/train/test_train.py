"""cpn_train/train.py and `cpn train`: learning, outputs, exact resume, torchrun, errors."""
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from typer.testing import CliRunner

from cli import app
from cpn_data.config import PROJECT_ROOT, TsdfConfig, load_config
from cpn_data.errors import ConfigError, CpnError, InputError
from cpn_data.grid import trilinear
from cpn_train.checkpoint import load_checkpoint, load_model, save_checkpoint
from cpn_train.dataset import SceneVolumes, scene_files
from cpn_train.model import CPN
from cpn_train.symmetry import augment_batch, symmetric_scores
from cpn_train.train import other_symmetries, step_loss, train

from tests.train.train_fixtures import SHAPE, TINY_MODEL, VOXEL, tiny_config, write_scenes

METRIC_KEYS = {"epoch", "train_loss", "train_accuracy", "val_loss", "val_accuracy", "val_precision", "val_recall",
               "val_ap", "val_balanced_loss", "val_balanced_accuracy", "val_balanced_precision", "val_balanced_recall",
               "val_balanced_ap", "val_positive_share", "lr", "samples_per_s", "seconds"}


def _rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_the_model_overfits_a_tiny_dataset(scenes):
    torch.manual_seed(0)
    ds = SceneVolumes(scene_files(scenes)[:2], 64, augment=False, seed=0)
    batch = [ds[i] for i in range(len(ds))]  # 4 volumes, 256 pairs
    tsdf = torch.stack([b["tsdf"] for b in batch])
    pairs = torch.stack([b["pairs"] for b in batch])
    labels = torch.stack([b["labels"] for b in batch])
    model = CPN(TINY_MODEL)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    accuracy, steps = 0.0, 0
    while accuracy <= 0.95 and steps < 150:
        logits = model(tsdf, pairs)
        loss = F.binary_cross_entropy_with_logits(logits, labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps += 1
        accuracy = ((logits.detach() > 0) == (labels > 0.5)).float().mean().item()
    assert accuracy > 0.95, (steps, accuracy, loss.item())
    with torch.no_grad():
        assert ((model(tsdf, pairs) > 0) == (labels > 0.5)).float().mean() > 0.95


def test_train_writes_checkpoints_metrics_curves_and_resumes_exactly(scenes, tmp_path):
    cfg = tiny_config(epochs=2)
    full = train(cfg, scenes, tmp_path / "full")
    run = tmp_path / "full"
    assert {p.name for p in (run / "checkpoints").iterdir()} == {"last.pt", "best.pt"}
    assert (run / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((run / "config.json").read_text())["tsdf"]["shape"] == list(SHAPE)
    rows = _rows(run)
    assert [r["epoch"] for r in rows] == [1, 2] and all(set(r) == METRIC_KEYS for r in rows)
    for r in rows:
        assert 0 <= r["val_accuracy"] <= 1 and 0 <= r["val_ap"] <= 1 and r["val_loss"] > 0
    assert rows[1]["lr"] == pytest.approx(cfg.train.lr * cfg.train.lr_decay ** 2)
    assert full["epochs"] == 2 and full["train_scenes"] == 3 and full["val_scenes"] == 1
    assert full["train_samples"] == 6 and full["val_samples"] == 2
    # the checkpoint rebuilds the net and the grid from the file alone
    model, meta = load_model(run / "checkpoints" / "last.pt")
    assert meta["epoch"] == 2 and meta["model_config"] == TINY_MODEL
    assert meta["tsdf_config"].shape == SHAPE and meta["tsdf_config"].voxel_size == pytest.approx(VOXEL)
    assert meta["metrics"]["val_loss"] == pytest.approx(rows[1]["val_loss"])
    assert load_model(run / "checkpoints" / "best.pt")[1]["epoch"] in (1, 2)

    # one epoch, stop, resume to two: the same weights, optimizer state and records as the full run
    with pytest.raises(CpnError, match="holds a training run already"):
        train(cfg, scenes, run)
    part = tmp_path / "part"
    train(tiny_config(epochs=1), scenes, part)
    assert load_checkpoint(part / "checkpoints" / "last.pt")["epoch"] == 1
    resumed = train(cfg, scenes, part, resume=True)
    assert resumed["weights_sha256"] == full["weights_sha256"]
    a = load_checkpoint(run / "checkpoints" / "last.pt")
    b = load_checkpoint(part / "checkpoints" / "last.pt")
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    opt_a, opt_b = a["train_state"]["optimizer"]["state"], b["train_state"]["optimizer"]["state"]
    assert all(torch.equal(opt_a[i]["exp_avg_sq"], opt_b[i]["exp_avg_sq"]) for i in opt_a)
    assert a["train_state"]["scheduler"] == b["train_state"]["scheduler"]
    drop = ("seconds", "samples_per_s")
    assert [{k: v for k, v in r.items() if k not in drop} for r in _rows(part)] == \
           [{k: v for k, v in r.items() if k not in drop} for r in rows]
    # resuming a finished run changes nothing
    assert train(cfg, scenes, part, resume=True)["weights_sha256"] == full["weights_sha256"]
    assert len(_rows(part)) == 2


def _torchrun(scenes: Path, run: Path, toml: Path) -> list[dict]:
    """Train with two processes under torchrun (tests/train/ddp_worker.py); each rank's summary."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(PROJECT_ROOT), os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(Path(__file__).with_name("ddp_worker.py")), str(scenes), str(run), str(toml)]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    return [json.loads((run / f"rank{r}.json").read_text()) for r in (0, 1)]


def test_torchrun_two_processes_gives_one_model_and_one_set_of_files(scenes, tiny_toml, tmp_path):
    # 0/1 targets: with graded ones the first Adam steps of this tiny run follow the float summation order,
    # which differs between a one-thread rank and a two-thread process (weights 1.8e-4 apart after 2 epochs,
    # against 1.4e-7 with 0/1 targets; either way each setting repeats bit for bit)
    tiny_toml.write_text(tiny_toml.read_text() + "graded_positives = 0.0\n")
    run = tmp_path / "ddp"
    ranks = _torchrun(scenes, run, tiny_toml)
    assert [s["rank"] for s in ranks] == [0, 1] and all(s["world_size"] == 2 for s in ranks)
    assert ranks[0]["weights_sha256"] == ranks[1]["weights_sha256"]  # identical weights on both ranks
    assert {p.name for p in (run / "checkpoints").iterdir()} == {"last.pt", "best.pt"}
    assert [r["epoch"] for r in _rows(run)] == [1, 2]  # written once, not once per rank
    # DDP over 2 x 1 volumes takes the same steps as one process over batches of 2
    single = tmp_path / "single"
    train(load_config(tiny_toml), scenes, single, device="cpu")
    a = load_checkpoint(run / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(single / "checkpoints" / "last.pt")["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)
    assert _rows(run)[-1]["val_loss"] == pytest.approx(_rows(single)[-1]["val_loss"], rel=1e-4)


def test_torchrun_stops_every_rank_when_one_rank_diverges(scenes, tiny_toml, tmp_path):
    # rank 1's loss alone turns NaN: rank 0 must stop too, not wait in the gradients' all-reduce
    run = tmp_path / "ddp"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(PROJECT_ROOT), os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(Path(__file__).with_name("ddp_worker.py")), str(scenes), str(run), str(tiny_toml), "nan-on-rank-1"]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    for r in (0, 1):
        assert (run / f"rank{r}.error").read_text().startswith("training diverged: a loss that is not finite")
    assert not (run / "checkpoints" / "last.pt").exists()


def test_torchrun_trains_a_model_whose_quality_head_the_loss_leaves_alone(scenes, tiny_toml, tmp_path):
    """A model with a quality head and quality_loss = 0 (say, fine-tuning such a model with the default
    profile): DDP must be told that the head gets no gradient, or the second step fails."""
    tiny_toml.write_text(tiny_toml.read_text().replace("[model]", "[model]\nquality_head = true")
                         + "graded_positives = 0.0\n")
    run = tmp_path / "ddp"
    ranks = _torchrun(scenes, run, tiny_toml)
    assert ranks[0]["weights_sha256"] == ranks[1]["weights_sha256"]
    assert load_checkpoint(run / "checkpoints" / "last.pt")["config"]["model"]["quality_head"] is True


def test_cli_train_and_its_errors(scenes, tiny_toml, tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["train", "--data", str(scenes / "scenes"), "--run", str(tmp_path / "run"),
                              "--epochs", "1", "--config", str(tiny_toml), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)  # the summary alone: epoch lines go to stderr
    assert summary["epochs"] == 1 and (tmp_path / "run" / "checkpoints" / "best.pt").exists()
    # a second start without --resume, a folder without scenes, a corrupt scene, a bad device
    res = runner.invoke(app, ["train", "--data", str(scenes), "--run", str(tmp_path / "run"), "--config",
                              str(tiny_toml)])
    assert res.exit_code == 2 and "pass --resume" in res.output
    empty = tmp_path / "empty"
    empty.mkdir()
    res = runner.invoke(app, ["train", "--data", str(empty), "--run", str(tmp_path / "r2")])
    assert res.exit_code == 2 and "no scene files" in res.output and "Traceback" not in res.output
    bad = tmp_path / "bad"
    write_scenes(bad, 2)
    (bad / "scenes" / "scene_001.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 100)  # truncated
    res = runner.invoke(app, ["train", "--data", str(bad), "--run", str(tmp_path / "r3"), "--config", str(tiny_toml)])
    assert res.exit_code == 2 and "scene_001.h5: not a readable HDF5 scene file" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "r3").exists()
    res = runner.invoke(app, ["train", "--data", str(scenes), "--run", str(tmp_path / "r4"), "--device", "tpu"])
    assert res.exit_code == 2 and "--device must be cpu or cuda" in res.output


def test_resume_refuses_a_model_checkpoint_and_init_fine_tunes_it(scenes, tiny_toml, tmp_path):
    runner = CliRunner()
    base = ["--data", str(scenes), "--config", str(tiny_toml), "--device", "cpu", "--epochs", "1"]
    first = tmp_path / "first"
    assert runner.invoke(app, ["train", "--run", str(first), *base]).exit_code == 0
    best = first / "checkpoints" / "best.pt"
    copied = tmp_path / "copied" / "checkpoints"
    copied.mkdir(parents=True)
    (copied / "last.pt").write_bytes(best.read_bytes())
    res = runner.invoke(app, ["train", "--run", str(copied.parent), "--resume", *base])
    assert res.exit_code == 2 and "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
    assert "last.pt: holds a model but no training state" in res.output and "--init PT" in res.output
    # --init starts a new run from the model's weights and settings
    res = runner.invoke(app, ["train", "--run", str(tmp_path / "tuned"), "--init", str(best), *base])
    assert res.exit_code == 0, res.output
    tuned = load_checkpoint(tmp_path / "tuned" / "checkpoints" / "last.pt")
    assert tuned["epoch"] == 1 and tuned["config"]["model"] == load_checkpoint(best)["config"]["model"]
    res = runner.invoke(app, ["train", "--run", str(first), "--resume", "--init", str(best), *base])
    assert res.exit_code == 2 and "--init starts a new run" in res.output
    # a model without the pair-geometry (hand-fit) input gains it when the profile asks for it, all else its own;
    # the run computes the hand-fit numbers of its training and validation pairs
    plain = tmp_path / "plain.pt"
    save_checkpoint(plain, CPN(TINY_MODEL), TsdfConfig(), 1, {})
    plain_state = load_checkpoint(plain)
    for line, key, value, columns in (("pair_geometry = true", "pair_geometry", True, 4), ("hand_fit = 4", "hand_fit", 4, 3),
                                         ("pair_normals = true", "pair_normals", True, 3)):
        toml = tmp_path / f"{key}.toml"
        text = tiny_toml.read_text()  # the tiny profile sets pair_normals = false and hand_fit = 0
        off = {"pair_normals": "pair_normals = false", "hand_fit": "hand_fit = 0"}
        toml.write_text(text.replace(off[key], line) if key in off else text.replace("[model]", f"[model]\n{line}"))
        args = [str(toml) if a == str(tiny_toml) else a for a in base]
        res = runner.invoke(app, ["train", "--run", str(tmp_path / key), "--init", str(plain), *args])
        assert res.exit_code == 0, res.output
        widened = load_checkpoint(tmp_path / key / "checkpoints" / "last.pt")
        assert widened["config"]["model"] == {**plain_state["config"]["model"], key: value}
        weight = widened["model"]["mlp.0.fc.weight"]
        assert weight.shape[1] == plain_state["model"]["mlp.0.fc.weight"].shape[1] + columns
        assert weight[:, -columns:].abs().max() > 0  # trained on
    coarse = tmp_path / "coarse.pt"
    save_checkpoint(coarse, CPN(TINY_MODEL), TsdfConfig(voxel_size=0.004), 1, {})
    res = runner.invoke(app, ["train", "--run", str(tmp_path / "r5"), "--init", str(coarse), *base])
    assert res.exit_code == 2 and f"--init {coarse}: trained on 0.004 m voxels, the data has 0.003 m" in res.output


def test_resume_refuses_other_settings_and_mismatched_weights(scenes, tiny_toml, tmp_path):
    run = tmp_path / "run"
    train(tiny_config(epochs=1), scenes, run, device="cpu")
    other = tmp_path / "other.toml"
    other.write_text(tiny_toml.read_text().replace("batch_size = 2", "batch_size = 3"))
    res = CliRunner().invoke(app, ["train", "--data", str(scenes), "--run", str(run), "--resume", "--epochs", "2",
                                   "--config", str(other), "--device", "cpu"])
    assert res.exit_code == 2 and "other settings: train.batch_size (2 before, 3 now)" in res.output
    # other scene files: a folder added to --data
    extra = tmp_path / "extra"
    write_scenes(extra, 1, seed=9)
    with pytest.raises(ConfigError, match=r"last.pt: the run was trained on other scene files \(4 scenes then, 5 now\)"):
        train(tiny_config(epochs=2), [scenes, extra], run, resume=True, device="cpu")
    # stored model settings that do not fit the stored weights: the file and the tensor are named
    last = run / "checkpoints" / "last.pt"
    state = torch.load(last, weights_only=True)
    state["config"]["model"]["mlp"] = [16, 8]
    torch.save(state, last)
    cfg = tiny_config(epochs=2)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, mlp=(16, 8)))
    with pytest.raises(InputError, match=r"last.pt: weights do not match the stored model settings "
                                         r"\(size mismatch for mlp\.1\."):
        train(cfg, scenes, run, resume=True, device="cpu")


def test_a_run_from_before_natural_fraction_resumes(scenes, tmp_path):
    run = tmp_path / "run"
    train(tiny_config(epochs=1), scenes, run, device="cpu")
    # a run from before train.natural_fraction existed resumes (it drew balanced pairs: 0) and picks its best afresh;
    # so does one from before train.symmetry_views, model.antialias and model.pair_normals (one view, no blur,
    # no normals input)
    last = run / "checkpoints" / "last.pt"
    state = torch.load(last, weights_only=True)
    del state["train_state"]["train_config"]["natural_fraction"], state["train_state"]["best_metric"]
    del state["train_state"]["train_config"]["symmetry_views"], state["config"]["model"]["antialias"]
    del state["train_state"]["train_config"]["graded_positives"]  # ... and train.graded_positives (binary targets)
    del state["config"]["model"]["pair_normals"]
    state["train_state"]["best"] = 2.0  # an AP no run can beat
    torch.save(state, last)
    old = dataclasses.replace(tiny_config(epochs=2), train=dataclasses.replace(tiny_config(epochs=2).train,
                                                                               natural_fraction=0.0,
                                                                               graded_positives=0.0))
    best_before = (run / "checkpoints" / "best.pt").stat().st_mtime_ns
    train(old, scenes, run, resume=True, device="cpu")
    assert (run / "checkpoints" / "best.pt").stat().st_mtime_ns != best_before  # epoch 2 became the best


def test_a_damaged_scene_is_named(tmp_path, tiny_toml):
    from tests.train.train_fixtures import damage_dataset

    files = write_scenes(tmp_path / "data", 4)
    for path in files[1:]:  # all but the first scene, which gives the grid: the damage shows while training
        damage_dataset(path, "tsdf/2")
        damage_dataset(path, "tsdf/4")
    res = CliRunner().invoke(app, ["train", "--data", str(tmp_path / "data"), "--run", str(tmp_path / "run"),
                                   "--config", str(tiny_toml), "--device", "cpu"])
    assert res.exit_code == 2 and "Traceback" not in res.output, res.output
    assert "scene_00" in res.output and ".h5: damaged scene file (Can't synchronously read data" in res.output


def test_training_on_held_out_objects_is_warned(tmp_path, capsys):
    import numpy as np

    from cpn_data.objects import held_out_names
    from cpn_data.store import scene_object_names, write_scene
    from tests.train.train_fixtures import make_scene

    assert held_out_names(["procedural_899", "procedural_950", "box0", "procedural_950"]) == ["procedural_950"]
    data = tmp_path / "data"
    write_scenes(data, 2)
    train(tiny_config(epochs=1), data, tmp_path / "clean_run", device="cpu")
    assert "procedural-test" not in capsys.readouterr().err
    leaked = data / "scenes" / "scene_002.h5"
    write_scene(leaked, dataclasses.replace(make_scene(np.random.default_rng(2)), names=["procedural_950", "box1"]))
    assert scene_object_names(leaked) == ["procedural_950", "box1"]
    train(tiny_config(epochs=1), data, tmp_path / "run", device="cpu")
    err = capsys.readouterr().err
    assert "warning: 1 scene(s) hold procedural-test objects" in err and "scene_002.h5" in err


class _ReadsTheVolume(torch.nn.Module):
    """A stand-in network whose logit is the TSDF at the first contact (plus a bias): invariant under every
    symmetry, since a symmetry moves volume and pairs together."""

    def __init__(self):
        super().__init__()
        self.bias = torch.nn.Parameter(torch.tensor(0.3))

    def forward(self, tsdf, pairs, fit=None):
        values = [torch.from_numpy(trilinear(t[0].numpy(), p[:, 0].numpy())) for t, p in zip(tsdf, pairs)]
        return torch.stack(values) * 4 + self.bias


class _ReadsX(_ReadsTheVolume):
    """A stand-in whose logit is the first contact's x coordinate: not invariant."""

    def forward(self, tsdf, pairs, fit=None):
        return pairs[..., 0, 0] / 10 + self.bias


def test_the_consistency_term_is_the_mean_squared_score_gap_of_two_views(scenes):
    ds = SceneVolumes(scene_files(scenes)[:2], 32, augment=False, seed=0)
    batch = [ds[i] for i in range(3)]
    tsdf, pairs, labels = (torch.stack([b[k] for b in batch]) for k in ("tsdf", "pairs", "labels"))
    w = torch.tensor(1.0)
    which = other_symmetries(3, torch.Generator().manual_seed(0))
    assert which.min() >= 1 and which.max() <= 7
    for net in (_ReadsTheVolume(), _ReadsX()):
        plain, logits = step_loss(net, tsdf, pairs, labels, None, w)
        torch.testing.assert_close(plain, F.binary_cross_entropy_with_logits(net(tsdf, pairs), labels))
        torch.testing.assert_close(logits, net(tsdf, pairs))
        loss, logits2 = step_loss(net, tsdf, pairs, labels, None, w, consistency=2.0, which=which)
        torch.testing.assert_close(logits2, logits)  # the logits of the batch as given
        t2, p2 = augment_batch(tsdf, pairs, which)
        other = net(t2, p2)
        bce = (F.binary_cross_entropy_with_logits(logits, labels) + F.binary_cross_entropy_with_logits(other, labels)) / 2
        gap = (torch.sigmoid(logits) - torch.sigmoid(other)).pow(2).mean()
        torch.testing.assert_close(loss, bce + 2.0 * gap)
        torch.testing.assert_close(step_loss(net, tsdf, pairs, labels, None, w, which=which)[0], bce)  # two views
        if isinstance(net, _ReadsX):
            assert gap > 1e-3  # x moves under the turns and mirrors
        else:
            torch.testing.assert_close(loss, plain, atol=1e-5, rtol=0)  # an invariant network pays nothing


def test_training_with_consistency_narrows_the_gap_between_symmetries(scenes, tmp_path):
    """The same tiny run with two views per volume, with and without weight on their gap: with it, the
    trained model's scores differ less from one symmetry to another. (The second view alone narrows the
    gap too, so both runs have it: measured 0.0096 with weight 0, 0.0046 with 50, 0.0145 one view.)"""
    ds = SceneVolumes(scene_files(scenes), None, augment=False, seed=0)
    spreads = {}
    for weight in (0.0, 50.0):
        train(tiny_config(epochs=3, symmetry_views=2, consistency=weight), scenes, tmp_path / f"c{weight}")
        model = load_model(tmp_path / f"c{weight}" / "checkpoints" / "last.pt")[0].eval()
        gaps = []
        for i in range(len(ds)):
            s = symmetric_scores(model, ds[i]["tsdf"][0], ds[i]["pairs"], count=8, each=True)
            gaps.append((s - s.mean(0)).abs().mean())
        spreads[weight] = torch.stack(gaps).mean().item()
    assert spreads[50.0] < 0.7 * spreads[0.0], spreads


def test_two_views_need_a_square_grid_and_consistency_needs_two_views(tmp_path):
    write_scenes(tmp_path / "d", 2, shape=(24, 20, 16))
    with pytest.raises(ConfigError, match="train.symmetry_views = 2 needs a grid square"):
        train(tiny_config(epochs=1, symmetry_views=2), tmp_path / "d", tmp_path / "run")
    with pytest.raises(ConfigError, match="train.consistency .* needs train.symmetry_views = 2"):
        tiny_config(consistency=1.0)
    with pytest.raises(ConfigError, match="train.symmetry_views must be 1 or 2, got 3"):
        tiny_config(symmetry_views=3)


@pytest.mark.parametrize("workers", [0, 1])
def test_a_scene_with_nan_is_one_line_naming_it(tmp_path, workers):
    import h5py
    import numpy as np

    paths = write_scenes(tmp_path / "data", 3)
    with h5py.File(paths[2], "r+") as f:  # one voxel of one volume
        volume = f["tsdf"][sorted(f["tsdf"])[0]]
        values = volume[()]
        values[2, 2, 2] = np.nan
        volume[...] = values
    cfg = tiny_config(epochs=1, num_workers=workers, val_fraction=0.0)
    with pytest.raises(InputError) as err:  # from a DataLoader worker too, without the worker's traceback
        train(cfg, tmp_path / "data", tmp_path / "run", device="cpu")
    assert str(err.value) == f"{paths[2]}: tsdf/{sorted(h5py.File(paths[2])['tsdf'])[0]} or its contact pairs hold NaN or inf"


def test_a_scene_with_pairs_outside_its_grid_is_named(tmp_path):
    import h5py

    paths = write_scenes(tmp_path / "data", 3)
    with h5py.File(paths[0], "r+") as f:  # every pair of the file moved far out (e.g. world metres, not voxels)
        for name in [k for k in f["pairs"] if isinstance(f["pairs"][k], h5py.Dataset)]:
            f["pairs"][name][...] = f["pairs"][name][()] + 1e6
        groups = [f"pairs/{k}" for k in f["pairs"] if isinstance(f["pairs"][k], h5py.Group)]
        for group in groups:
            for name in f[group]:
                f[group][name][...] = f[group][name][()] + 1e6
    with pytest.raises(InputError, match=r"scene_000.h5: contact pairs of tsdf/\d+ lie outside its \[.*\] grid"):
        train(tiny_config(epochs=1, val_fraction=0.0), tmp_path / "data", tmp_path / "run", device="cpu")


def test_a_diverging_loss_stops_the_run_before_the_weights_take_it(scenes, tmp_path, monkeypatch):
    from cpn_train import train as train_module

    def nan_loss(*args, **kwargs):
        loss, logits = step_loss(*args, **kwargs)
        return loss * float("nan"), logits

    cfg = tiny_config(epochs=2)
    train(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=1)), scenes, tmp_path / "run",
          device="cpu")
    kept = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    monkeypatch.setattr(train_module, "step_loss", nan_loss)
    with pytest.raises(CpnError, match=r"training diverged: a loss that is not finite \(NaN or inf\) in epoch 2; "
                                       r".*run keeps the checkpoints"):
        train(cfg, scenes, tmp_path / "run", resume=True, device="cpu")
    last = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert last["epoch"] == 1 and all(torch.equal(last["model"][k], v) for k, v in kept["model"].items())


def test_resume_with_a_binary_metrics_log_is_one_line(scenes, tmp_path):
    cfg = tiny_config(epochs=1)
    train(cfg, scenes, tmp_path / "run", device="cpu")
    (tmp_path / "run" / "metrics.jsonl").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InputError, match=r"metrics.jsonl: not a metrics log \(not UTF-8 text\)"):
        train(tiny_config(epochs=2), scenes, tmp_path / "run", resume=True, device="cpu")
