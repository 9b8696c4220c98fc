"""The quality head (model.quality_head, train.quality_loss): a second logit per pair that learns the pair's
antipodal quality on the clean TSDF, beside the graspability logit that keeps the 0/1 labels."""
import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cpn_data.config import TsdfConfig
from cpn_data.errors import ConfigError
from cpn_data.store import read_clean_tsdf
from cpn_train.checkpoint import add_quality_head, load_checkpoint, load_model, save_checkpoint
from cpn_train.dataset import SceneVolumes, scene_files
from cpn_train.model import CPN
from cpn_train.pair_quality import clean_pair_quality
from cpn_train.train import step_loss, train

from tests.train.train_fixtures import TINY_MODEL, tiny_config

HEADED = dataclasses.replace(TINY_MODEL, quality_head=True)


def _inputs(seed=0, pairs=12):
    g = torch.Generator().manual_seed(seed)
    tsdf = torch.rand(2, 1, 16, 16, 12, generator=g) * 2 - 1
    return tsdf, torch.rand(2, pairs, 2, 3, generator=g) * 10 + 2


def test_the_quality_head_is_a_second_logit_on_the_same_features():
    torch.manual_seed(0)
    net = CPN(HEADED).eval()
    tsdf, pairs = _inputs()
    with torch.no_grad():
        logits = net(tsdf, pairs)
        both = net(tsdf, pairs, with_quality=True)
        swapped = net(tsdf, pairs.flip(2), with_quality=True)
    assert isinstance(both, tuple) and both[0].shape == both[1].shape == (2, 12)
    assert torch.equal(both[0], logits)  # the graspability logit is the same either way
    assert not torch.allclose(both[1], logits)  # its own weights
    torch.testing.assert_close(swapped[1], both[1])  # symmetric in the contacts, like the score
    with pytest.raises(ValueError, match="no quality head"):
        CPN(TINY_MODEL)(tsdf, pairs, with_quality=True)


def test_a_model_without_the_head_gains_it_as_a_copy_of_the_graspability_head():
    torch.manual_seed(0)
    plain = CPN(TINY_MODEL).eval()
    weights, cfg = add_quality_head(plain.state_dict(), TINY_MODEL, True)
    assert cfg == HEADED and set(weights) - set(plain.state_dict()) == {"quality.weight", "quality.bias"}
    headed = CPN(cfg).eval()
    headed.load_state_dict(weights)
    tsdf, pairs = _inputs(1)
    with torch.no_grad():
        logits, quality = headed(tsdf, pairs, with_quality=True)
        torch.testing.assert_close(logits, plain(tsdf, pairs))  # scores as before
    torch.testing.assert_close(quality, logits)  # the quality starts at the score
    # not asked for, or there already: unchanged
    assert add_quality_head(plain.state_dict(), TINY_MODEL, False)[1] == TINY_MODEL
    assert add_quality_head(weights, HEADED, True)[0] is weights


def test_training_samples_carry_every_pair_s_clean_quality(scenes):
    files = scene_files(scenes)[:1]
    plain = SceneVolumes(files, 48, augment=False, seed=0)[0]
    s = SceneVolumes(files, 48, augment=True, seed=0, quality=True)[0]
    both = SceneVolumes(files, 48, augment=True, seed=0, quality=True, graded=2.0)[0]
    assert "quality" not in plain and "targets" not in s
    unturned = plain["pairs"].numpy()  # the same draw before augmentation: the quality is taken before turning
    want = clean_pair_quality(read_clean_tsdf(files[0]), unturned, 3, 0.7)
    np.testing.assert_allclose(s["quality"].numpy(), want, atol=1e-6)
    pos = s["labels"] > 0.5
    assert want[pos.numpy()].mean() > want[~pos.numpy()].mean()  # positives are more antipodal than negatives
    assert 0 <= want.min() and want.max() <= 1 and (want[~pos.numpy()] > 0.05).any()  # negatives get one too
    # with graded targets too, a positive's target is that quality to the power
    torch.testing.assert_close(both["targets"][pos], both["quality"][pos] ** 2)
    assert "quality" not in SceneVolumes(files, None, seed=0, quality=True)[0]  # validation: labels only


def test_the_loss_adds_the_quality_head_s_bce_times_its_weight():
    torch.manual_seed(0)
    net = CPN(HEADED)
    tsdf, pairs = _inputs(2, pairs=8)
    labels = (torch.arange(16).view(2, 8) % 2).float()
    quality = torch.linspace(0.1, 0.9, 16).view(2, 8)
    with torch.no_grad():
        logits, q_logits = net(tsdf, pairs, with_quality=True)
    bce = F.binary_cross_entropy_with_logits(logits, labels)
    bce_q = F.binary_cross_entropy_with_logits(q_logits, quality)
    one = torch.tensor(1.0)
    assert step_loss(net, tsdf, pairs, labels, None, one)[0].item() == pytest.approx(bce.item(), rel=1e-5)
    loss, out = step_loss(net, tsdf, pairs, labels, None, one, quality=quality, quality_loss=0.5)
    assert loss.item() == pytest.approx((bce + 0.5 * bce_q).item(), rel=1e-5)
    torch.testing.assert_close(out, logits)
    with pytest.raises(ValueError, match="needs the pairs' quality"):
        step_loss(net, tsdf, pairs, labels, None, one, quality_loss=0.5)


def test_training_teaches_the_head_the_clean_quality_and_init_adds_it(scenes, tmp_path):
    """From a model without the head (--init), training with quality_loss adds the head (a copy of the
    graspability head) and moves it towards the clean quality of the training pairs."""
    plain = tmp_path / "plain.pt"
    torch.manual_seed(0)
    save_checkpoint(plain, CPN(TINY_MODEL), TsdfConfig(), 1, {})
    plain_cfg = tiny_config(epochs=3, graded_positives=0.0)
    cfg = dataclasses.replace(plain_cfg, model=HEADED, train=dataclasses.replace(plain_cfg.train, quality_loss=1.0))
    train(cfg, scenes, tmp_path / "run", init=plain, device="cpu")
    trained, _ = load_model(tmp_path / "run" / "checkpoints" / "last.pt")
    assert trained.cfg.quality_head and load_checkpoint(plain)["config"]["model"]["quality_head"] is False
    start, _ = load_model(plain)
    files = scene_files(scenes)
    losses = {"start": [], "trained": []}
    for f in files:
        volumes = SceneVolumes([f], 64, seed=5, quality=True)
        for i in range(len(volumes)):
            s = volumes[i]
            with torch.no_grad():
                before = start(s["tsdf"][None], s["pairs"][None])[0]  # the copied head's logits
                after = trained(s["tsdf"][None], s["pairs"][None], with_quality=True)[1][0]
            losses["start"].append(F.binary_cross_entropy_with_logits(before, s["quality"]).item())
            losses["trained"].append(F.binary_cross_entropy_with_logits(after, s["quality"]).item())
    assert np.mean(losses["trained"]) < np.mean(losses["start"]) - 0.05, losses


def test_quality_loss_needs_the_head():
    with pytest.raises(ConfigError, match="train.quality_loss .* needs model.quality_head = true"):
        tiny_config(quality_loss=1.0)


def test_bench_quality_ranking_report_known_answers():
    """bench_quality's ranking report: Spearman among the positives, and each volume's best-ranked pairs."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_quality", Path(__file__).resolve().parents[2] / "bench" / "bench_quality.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    bench.TOP = 2
    clean = np.array([0.9, 0.5, 0.7, 0.1, 0.8, 0.6, 0.2])
    labels = np.array([1, 1, 1, 0, 1, 1, 0])
    volume = np.array([0, 0, 0, 0, 1, 1, 1])
    same = clean.copy()  # ranks exactly by the clean quality
    reverse = -clean
    out = bench.ranking_report({"same": same, "reverse": reverse}, clean, labels, volume)
    assert out["same"]["spearman_positives"] == 1.0 and out["reverse"]["spearman_positives"] == -1.0
    # best two per volume: (0.9, 0.7) and (0.8, 0.6) by the clean order; (0.1, 0.5) and (0.2, 0.6) reversed
    assert out["same"]["top2_clean_quality"] == pytest.approx(0.75)
    assert out["reverse"]["top2_clean_quality"] == pytest.approx(0.35)
    assert out["same"]["top2_positive_share"] == 1.0 and out["reverse"]["top2_positive_share"] == 0.5


def test_bench_quality_height_groups_known_answers():
    """bench_quality's by_height: the pair midpoint's height over the table, in groups from HEIGHTS."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_quality", Path(__file__).resolve().parents[2] / "bench" / "bench_quality.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    z = np.array([-0.001, 0.0, 0.0149, 0.015, 0.0299, 0.03, 0.2])
    assert bench.height_groups(z).tolist() == [-1, 0, 0, 1, 1, 2, 3]
    assert [bench._height_name(i) for i in range(4)] == ["0-15", "15-30", "30-60", "60+"]
    kinds = np.array([0, 1, 1, 2, 4, -1, -1])  # a positive, two collisions, a label 0, a hard one, two unknown
    assert bench.kind_shares(kinds) == {"negative_kinds": {"collision": 0.5, "label": 0.25, "mismatched": 0.0,
                                                           "hard": 0.25}}
    assert bench.kind_shares(np.array([0, -1])) == {}
