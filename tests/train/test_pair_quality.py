"""cpn_train/pair_quality.py and graded targets: the clean TSDF's antipodal quality of a pair."""
import math

import numpy as np
import pytest
import torch

from cpn_train.dataset import SceneVolumes, scene_files
from cpn_train.pair_quality import clean_pair_quality
from cpn_train.train import step_loss

from tests.train.train_fixtures import TINY_MODEL, box_tsdf

SHAPE = (40, 40, 30)
CENTRE, HALF = np.array([20.0, 20.0, 12.0]), np.array([5.0, 9.0, 9.0])  # a box 10 x 18 voxels, on the table


def _tilted(angle_deg: float) -> np.ndarray:
    """A pair across the box in x whose contact line is turned ``angle_deg`` about z (both contacts on faces)."""
    t = math.tan(math.radians(angle_deg))
    p1 = CENTRE + [-HALF[0], -HALF[0] * t, 0.0]
    p2 = CENTRE + [HALF[0], HALF[0] * t, 0.0]
    return np.stack([p1, p2]).astype(np.float32)


def test_quality_is_one_minus_the_larger_normal_angle_over_90_degrees():
    tsdf = box_tsdf(SHAPE, [(CENTRE, HALF)], trunc=3.0)
    pairs = np.stack([_tilted(0.0), _tilted(20.0), _tilted(40.0)])
    q = clean_pair_quality(tsdf, pairs, kernel=3, sigma2=0.7)
    assert q.shape == (3,) and q.dtype == np.float32
    assert q[0] > 0.98
    assert q[1] == pytest.approx(1 - 20 / 90, abs=0.03) and q[2] == pytest.approx(1 - 40 / 90, abs=0.03)
    # the pair's order does not matter; a contact far from any surface (flat TSDF, no normal) gets 0
    assert clean_pair_quality(tsdf, pairs[:, ::-1].copy(), 3, 0.7) == pytest.approx(q, abs=1e-5)
    away = np.array([[CENTRE + [-HALF[0], 0, 0], [3.0, 3.0, 27.0]]], dtype=np.float32)
    assert clean_pair_quality(tsdf, away, 3, 0.7)[0] == 0.0
    assert clean_pair_quality(tsdf, np.zeros((0, 2, 3), np.float32), 3, 0.7).shape == (0,)


def test_graded_training_samples_carry_the_positives_quality_as_targets(scenes):
    files = scene_files(scenes)[:1]
    plain = SceneVolumes(files, 48, augment=False, seed=0)
    graded = SceneVolumes(files, 48, augment=False, seed=0, graded=1.0)
    squared = SceneVolumes(files, 48, augment=True, seed=0, graded=2.0)
    a, b, c = plain[0], graded[0], squared[0]
    assert "targets" not in a
    assert torch.equal(a["pairs"], b["pairs"]) and torch.equal(a["labels"], b["labels"])  # labels stay 0/1
    pos = b["labels"] > 0.5
    assert 0 < int(pos.sum()) < len(pos)
    assert torch.all(b["targets"][~pos] == 0)
    from cpn_data.store import read_clean_tsdf
    want = clean_pair_quality(read_clean_tsdf(files[0]), b["pairs"][pos].numpy(), 3, 0.7)
    assert np.allclose(b["targets"][pos].numpy(), want) and want.min() < 0.99  # graded, not all 1
    assert want.max() > 0.9  # the fixture's positives go straight across their box
    # the power, and augmentation does not change a pair's quality (taken before the turn)
    assert torch.equal(c["labels"], b["labels"]) and torch.allclose(c["targets"], b["targets"] ** 2, atol=1e-6)
    # validation draws every pair with its label, not a target
    assert "targets" not in SceneVolumes(files, None, seed=0, graded=1.0)[0]


def test_the_loss_reads_graded_targets():
    from cpn_train.model import CPN

    torch.manual_seed(0)
    net = CPN(TINY_MODEL)
    tsdf = torch.rand(1, 1, 16, 16, 12) * 2 - 1
    pairs = torch.rand(1, 8, 2, 3) * 10 + 2
    with torch.no_grad():
        logits = net(tsdf, pairs)
    # BCE against the network's own scores is its entropy, the least loss those targets allow
    target = torch.sigmoid(logits)
    loss_self, _ = step_loss(net, tsdf, pairs, target, None, torch.tensor(1.0))
    loss_one, _ = step_loss(net, tsdf, pairs, torch.ones_like(target), None, torch.tensor(1.0))
    entropy = -(target * target.log() + (1 - target) * (1 - target).log()).mean()
    assert loss_self.item() == pytest.approx(entropy.item(), rel=1e-4) and loss_one.item() > loss_self.item()


def test_a_damaged_clean_tsdf_is_named_only_when_graded_targets_need_it(tmp_path):
    from cpn_data.errors import InputError
    from tests.train.train_fixtures import damage_dataset, write_scenes

    path = write_scenes(tmp_path, 1)[0]
    damage_dataset(path, "tsdf_clean")
    assert "targets" not in SceneVolumes([path], 16, seed=0)[0]  # 0/1 targets never read it
    with pytest.raises(InputError, match=r"scene_000\.h5: .*(corrupt|damaged) scene file"):
        SceneVolumes([path], 16, seed=0, graded=1.0)[0]
