"""cpn_eval.scorers: the three scorers on hand-made contacts."""
import math

import numpy as np
import pytest
import torch

from cpn_data.config import ModelConfig, TsdfConfig
from cpn_data.errors import ConfigError, InputError
from cpn_eval.contacts import Contacts
from cpn_eval.scorers import AntipodalScorer, CpnScorer, RandomScorer, make_scorer


def _network_only():
    """The default profile with detect.quality_weight = 0: the cpn scorer's score is the network's alone."""
    import dataclasses

    from cpn_data.config import load_config

    cfg = load_config(None)
    return dataclasses.replace(cfg, detect=dataclasses.replace(cfg.detect, quality_weight=0.0))


def _contacts(n1, n2, p1=None, p2=None) -> Contacts:
    n = len(n1)
    p1 = torch.zeros(n, 3) if p1 is None else torch.as_tensor(p1, dtype=torch.float32)
    p2 = torch.tensor([[0.04, 0.0, 0.0]]).expand(n, 3) if p2 is None else torch.as_tensor(p2, dtype=torch.float32)
    z = torch.zeros((4, 4, 4))
    return Contacts(p1=p1, p2=p2, u1=p1 / 0.01, u2=p2 / 0.01, n1=torch.as_tensor(n1, dtype=torch.float32),
                    n2=torch.as_tensor(n2, dtype=torch.float32), vertices=np.zeros((0, 3)), faces=np.zeros((0, 3)),
                    tsdf=z, smoothed=z)


def test_antipodal_known_answers():
    t = math.radians(60)
    c = _contacts(n1=[[-1, 0, 0], [-1, 0, 0], [-1, 0, 0], [0, 0, 1]],
                  n2=[[1, 0, 0], [math.cos(t), math.sin(t), 0], [-1, 0, 0], [1, 0, 0]])
    s = AntipodalScorer().score(c.tsdf, c).numpy()
    np.testing.assert_allclose(s, [1.0, 1.0 / 3.0, 0.0, 0.0], atol=1e-6)  # 1 - 60/90


def test_random_scores_are_seeded_and_in_range():
    c = _contacts(n1=np.tile([-1.0, 0, 0], (500, 1)), n2=np.tile([1.0, 0, 0], (500, 1)))
    a, b = RandomScorer(3).score(c.tsdf, c), RandomScorer(3).score(c.tsdf, c)
    assert torch.equal(a, b) and 0 <= a.min() and a.max() <= 1 and a.std() > 0.2


def test_make_scorer_errors(tmp_path):
    with pytest.raises(ConfigError, match="needs a checkpoint"):
        make_scorer("cpn")
    with pytest.raises(ConfigError, match="unknown scorer 'x'"):
        make_scorer("x")
    with pytest.raises(InputError, match="checkpoint not found"):
        make_scorer("cpn", tmp_path / "none.pt")


def test_cpn_scorer_is_the_sigmoid_of_the_network(tmp_path):
    from cpn_train.checkpoint import save_checkpoint
    from cpn_train.model import CPN

    torch.manual_seed(0)
    model = CPN(ModelConfig(encoder=(4, 8), decoder=(8, 4), feature_levels=2, mlp=(16,), groups=2, hand_fit=0)).eval()
    save_checkpoint(tmp_path / "c.pt", model, TsdfConfig(), epoch=1, metrics={})
    tsdf = torch.rand(16, 12, 10) * 2 - 1
    u1 = torch.rand(30, 3) * torch.tensor([15.0, 11, 9])
    u2 = torch.rand(30, 3) * torch.tensor([15.0, 11, 9])
    c = _contacts(n1=torch.zeros(30, 3), n2=torch.zeros(30, 3))
    c.u1, c.u2 = u1, u2
    got = CpnScorer(tmp_path / "c.pt", cfg=_network_only()).score(tsdf, c)
    with torch.no_grad():
        want = torch.sigmoid(model(tsdf[None, None], torch.stack([u1, u2], 1)[None]))[0]
    np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-5)
    assert CpnScorer(tmp_path / "c.pt").score(tsdf, _contacts(np.zeros((0, 3)), np.zeros((0, 3)))).shape == (0,)


def test_cpn_scorer_multiplies_the_network_by_the_normals_quality(tmp_path):
    """detect.quality_weight w: the score is the network's times the antipodal quality to the power w
    (1 in the default profile, 0 in the paper's)."""
    import dataclasses

    from cpn_data.config import load_config
    from cpn_data.resources import shipped
    from cpn_train.checkpoint import save_checkpoint
    from cpn_train.model import CPN

    torch.manual_seed(0)
    model = CPN(ModelConfig(encoder=(4, 8), decoder=(8, 4), feature_levels=2, mlp=(16,), groups=2, hand_fit=0)).eval()
    save_checkpoint(tmp_path / "c.pt", model, TsdfConfig(), epoch=1, metrics={})
    tsdf = torch.rand(16, 12, 10) * 2 - 1
    t = math.radians(60)
    c = _contacts(n1=[[-1, 0, 0], [-1, 0, 0], [-1, 0, 0], [0, 0, 1]],
                  n2=[[1, 0, 0], [math.cos(t), math.sin(t), 0], [-1, 0, 0], [1, 0, 0]])
    c.u1, c.u2 = torch.rand(4, 3) * 9, torch.rand(4, 3) * 9
    quality = np.array([1.0, 1.0 / 3.0, 0.0, 0.0])  # test_antipodal_known_answers
    network = CpnScorer(tmp_path / "c.pt", cfg=_network_only()).score(tsdf, c).numpy()
    assert (network > 0.05).all()
    default = CpnScorer(tmp_path / "c.pt").score(tsdf, c).numpy()
    np.testing.assert_allclose(default, network * quality, atol=1e-6)
    cfg = load_config(None)
    squared = dataclasses.replace(cfg, detect=dataclasses.replace(cfg.detect, quality_weight=2.0))
    np.testing.assert_allclose(CpnScorer(tmp_path / "c.pt", cfg=squared).score(tsdf, c).numpy(),
                               network * quality**2, atol=1e-6)
    assert cfg.detect.quality_weight == 1.0 and load_config(shipped("configs/paper.toml")).detect.quality_weight == 0.0
    # the baselines are left as they are
    np.testing.assert_allclose(AntipodalScorer().score(c.tsdf, c).numpy(), quality, atol=1e-6)


def test_cpn_scorer_can_rank_by_the_model_s_own_quality_head(tmp_path):
    """detect.quality_source = "network": the score is the network's times its quality head's sigmoid to the
    power quality_weight, not the TSDF normals' quality; a model without the head is refused, naming the file."""
    import dataclasses

    from cpn_data.config import load_config
    from cpn_train.checkpoint import save_checkpoint
    from cpn_train.model import CPN

    torch.manual_seed(0)
    small = ModelConfig(encoder=(4, 8), decoder=(8, 4), feature_levels=2, mlp=(16,), groups=2, hand_fit=0)
    model = CPN(dataclasses.replace(small, quality_head=True)).eval()
    save_checkpoint(tmp_path / "q.pt", model, TsdfConfig(), epoch=1, metrics={})
    save_checkpoint(tmp_path / "plain.pt", CPN(small), TsdfConfig(), epoch=1, metrics={})
    tsdf = torch.rand(16, 12, 10) * 2 - 1
    c = _contacts(n1=[[-1, 0, 0]] * 4, n2=[[1, 0, 0]] * 4)  # the normals' quality is 1 for all four
    c.u1, c.u2 = torch.rand(4, 3) * 9, torch.rand(4, 3) * 9
    with torch.no_grad():
        logits, q_logits = model(tsdf[None, None], torch.stack([c.u1, c.u2], 1)[None], with_quality=True)
    cfg = load_config(None)
    for weight in (1.0, 2.0):
        learned = dataclasses.replace(cfg, detect=dataclasses.replace(cfg.detect, quality_source="network",
                                                                      quality_weight=weight))
        got = CpnScorer(tmp_path / "q.pt", cfg=learned).score(tsdf, c).numpy()
        want = torch.sigmoid(logits[0]) * torch.sigmoid(q_logits[0]) ** weight
        np.testing.assert_allclose(got, want.numpy(), atol=1e-5)
        assert got.std() > 0  # the quality head, not the normals (equal for all four), tells them apart
    # the default ranks by the TSDF normals even with a head: quality 1 leaves the network's score
    np.testing.assert_allclose(CpnScorer(tmp_path / "q.pt").score(tsdf, c).numpy(),
                               torch.sigmoid(logits[0]).numpy(), atol=1e-5)
    with pytest.raises(InputError, match=r"plain\.pt: detect.quality_source = 'network' needs a model with a "
                                         r"quality head"):
        CpnScorer(tmp_path / "plain.pt", cfg=learned)


def test_cpn_scorer_gives_a_hand_fit_model_its_numbers_on_the_contacts_grid(tmp_path):
    from cpn_data.config import load_config
    from cpn_data.grid import Grid
    from cpn_train.checkpoint import save_checkpoint
    from cpn_train.hand_fit import HandFit
    from cpn_train.model import CPN

    torch.manual_seed(0)
    model = CPN(ModelConfig(encoder=(4, 8), decoder=(8, 4), feature_levels=2, mlp=(16,), groups=2, hand_fit=4)).eval()
    with torch.no_grad():
        model.mlp[0].fc.weight[:, -3:] = 5.0 * torch.randn(16, 3)  # make the numbers count
    save_checkpoint(tmp_path / "c.pt", model, TsdfConfig(), epoch=1, metrics={})
    grid = Grid((0.0, 0.0, -0.012), (16, 12, 10), 0.003)
    tsdf = torch.where(torch.rand(16, 12, 10) < 0.1, -0.5, 1.0)
    u = torch.rand(30, 2, 3) * torch.tensor([15.0, 11, 9])
    c = _contacts(n1=torch.zeros(30, 3), n2=torch.zeros(30, 3))
    c.u1, c.u2 = u[:, 0], u[:, 1]
    with pytest.raises(ValueError, match="needs the contacts' grid"):
        CpnScorer(tmp_path / "c.pt").score(tsdf, c)
    c.grid = grid
    got = CpnScorer(tmp_path / "c.pt", cfg=_network_only()).score(tsdf, c)
    fit = HandFit(4, load_config(None))(tsdf, grid, u)
    assert fit[:, 0].min() < fit[:, 0].max()  # the pairs differ in how free they are
    with torch.no_grad():
        want = torch.sigmoid(model(tsdf[None, None], u[None], fit[None]))[0]
        blind = torch.sigmoid(model(tsdf[None, None], u[None], torch.zeros(1, 30, 3)))[0]
    np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-5)
    assert (got - blind).abs().max() > 1e-3


def test_cpn_scorer_averages_over_the_configured_symmetries(tmp_path):
    import dataclasses

    from cpn_data.config import load_config
    from cpn_train.checkpoint import save_checkpoint
    from cpn_train.model import CPN
    from cpn_train.symmetry import augment

    torch.manual_seed(0)
    model = CPN(ModelConfig(encoder=(4, 8), decoder=(8, 4), feature_levels=2, mlp=(16,), groups=2, hand_fit=0)).eval()
    save_checkpoint(tmp_path / "c.pt", model, TsdfConfig(), epoch=1, metrics={})
    tsdf = torch.rand(16, 16, 10) * 2 - 1
    u = torch.rand(30, 2, 3) * torch.tensor([15.0, 15, 9])
    cfg = _network_only()
    cfg8 = dataclasses.replace(cfg, detect=dataclasses.replace(cfg.detect, symmetries=8))
    plain, averaged = CpnScorer(tmp_path / "c.pt", cfg=cfg), CpnScorer(tmp_path / "c.pt", cfg=cfg8)

    def scores(scorer, volume, pairs):
        c = _contacts(n1=torch.zeros(30, 3), n2=torch.zeros(30, 3))
        c.u1, c.u2 = pairs[:, 0], pairs[:, 1]
        return scorer.score(volume, c)

    turned, moved = augment(tsdf, u, 1, True, False)  # the scene turned and mirrored, its pairs with it
    np.testing.assert_allclose(scores(averaged, turned, moved).numpy(), scores(averaged, tsdf, u).numpy(), atol=1e-5)
    assert (scores(plain, turned, moved) - scores(plain, tsdf, u)).abs().max() > 1e-3
    with pytest.raises(ConfigError, match="detect.symmetries must be 1, 2, 4 or 8"):
        dataclasses.replace(cfg.detect, symmetries=3)
    # a grid that is not square in x and y cannot be turned: a clear error before any scoring
    from cpn_data.grid import Grid
    from cpn_eval.volume import Volume

    oblong = Volume(np.ones((16, 12, 10), np.float32), Grid((0.0, 0.0, 0.0), (16, 12, 10), 0.003), 0.005)
    plain.check_volume(oblong)
    with pytest.raises(InputError, match="detect.symmetries = 8 .* 16 x 12"):
        averaged.check_volume(oblong)
