"""cpn_train/hand_fit.py: the hand-fit numbers on a synthetic TSDF of a box on the table."""
import numpy as np
import pytest
import torch

from cpn_data.config import load_config
from cpn_data.grid import Grid
from cpn_train.hand_fit import HandFit

GRID = Grid((-0.096, -0.096, -0.012), (64, 64, 48), 0.003)


def _tsdf(ring: bool) -> torch.Tensor:
    """+1 free; -0.5 (observed inside) below the table top and in a 4 x 4 x 6 cm box at the centre; with
    ``ring``, also a 2 cm thick wall 1 cm around the box, 12 cm tall."""
    c = GRID.centres()
    x, y, z = np.abs(c[..., 0]), np.abs(c[..., 1]), c[..., 2]
    inside = (z < 0) | ((np.maximum(x, y) < 0.02) & (z < 0.06))
    if ring:
        inside |= (np.maximum(x, y) > 0.03) & (np.maximum(x, y) < 0.05) & (z < 0.12)
    return torch.as_tensor(np.where(inside, -0.5, 1.0), dtype=torch.float32)


def _pair() -> torch.Tensor:
    """(1, 2, 3) voxel coordinates of contacts on the box's -x and +x faces, 3 cm up."""
    return torch.as_tensor(GRID.world_to_voxel(np.array([[[-0.02, 0.0, 0.03], [0.02, 0.0, 0.03]]])),
                           dtype=torch.float32)


def test_the_hand_fits_a_lone_box_and_not_one_walled_in():
    fit = HandFit(8, load_config(None))
    alone = fit(_tsdf(ring=False), GRID, _pair())
    walled = fit(_tsdf(ring=True), GRID, _pair())
    assert alone.shape == (1, 3) and alone.dtype == torch.float32
    free, strict, doubt = alone[0].tolist()
    assert free >= 0.5 and strict == free and doubt == 0.0  # from above and the sides; nothing unseen
    torch.testing.assert_close(walled[0], torch.tensor([0.0, 0.0, 1.0]))  # the fingers hit the wall everywhere
    torch.testing.assert_close(fit(_tsdf(ring=False), GRID, _pair().flip(1)), alone)  # either contact order


def test_unseen_space_around_the_box_is_doubtful_not_free():
    """Never-observed voxels (-1) far from any seen surface are doubtful: the approaches through them count
    as free, but not strictly free, and some of the hand's points are doubtful."""
    tsdf = _tsdf(ring=False)
    z = torch.as_tensor(GRID.centres()[..., 2])
    tsdf[z > 0.09] = -1.0  # the space above 9 cm was never seen
    free, strict, doubt = HandFit(8, load_config(None))(tsdf, GRID, _pair())[0].tolist()
    assert free >= 0.5 and strict < free and 0.0 < doubt < 1.0


def test_clear_shares_keep_the_three_numbers_and_shrink_with_the_clearance():
    """The clear shares come after the three numbers, which do not change; an approach is clear at c when
    it is free and no hand point lies within c of a blocked voxel, so the shares fall as c grows: under a
    voxel (nothing is within it but blocked voxels themselves) every free approach is clear, at 3 mm fewer
    but some (the hand opens 1 cm wider than the box on each side), at 12 mm (beyond the fingers' 1 cm gap
    to the box) none. An approach that is not free is not clear."""
    cfg = load_config(None)
    plain = HandFit(8, cfg)(_tsdf(ring=False), GRID, _pair())
    fit = HandFit(8, cfg, (0.001, 0.003, 0.012))(_tsdf(ring=False), GRID, _pair())
    assert fit.shape == (1, 6)
    torch.testing.assert_close(fit[:, :3], plain)
    free, under, at3, at12 = fit[0, 0].item(), fit[0, 3].item(), fit[0, 4].item(), fit[0, 5].item()
    assert free >= 0.5 and under == free and 0.0 < at3 <= free and at12 == 0.0
    walled = HandFit(8, cfg, (0.003,))(_tsdf(ring=True), GRID, _pair())
    torch.testing.assert_close(walled[0], torch.tensor([0.0, 0.0, 1.0, 0.0]))  # not free, so not clear
    with pytest.raises(ValueError, match="clearances must be positive"):
        HandFit(8, cfg, (0.0,))


def test_bench_quality_clearance_report_known_answers():
    """bench_quality --clearances: shares with a clear approach, and a logistic gain only from a share that
    tells the collisions apart."""
    import argparse
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_quality", Path(__file__).resolve().parents[2] / "bench" / "bench_quality.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rng = np.random.default_rng(0)
    n = 20000
    kinds = rng.choice([0, 1, 2], size=n, p=[0.1, 0.5, 0.4])  # positives, collisions, labelled 0
    labels = (kinds == 0).astype(np.uint8)
    cpn = 1 / (1 + np.exp(-(2.0 * labels - 1.5 + rng.normal(scale=1.5, size=n))))
    telling = np.where(kinds == 1, 0.0, rng.choice([0.25, 0.5], size=n))  # no collision has a clear approach
    blind = rng.choice([0.0, 0.5], size=n)
    out = bench.clearance_report((0.003, 0.0045), cpn, labels, kinds, np.c_[telling, blind], np.arange(n) // 50)
    assert out["positives_with_clear_approach"] == {"3_mm": 1.0, "4.5_mm": pytest.approx(0.5, abs=0.05)}
    assert out["with_clear_approach"]["collision"]["3_mm"] == 0.0
    assert out["with_clear_approach"]["label"]["3_mm"] == 1.0
    fitted = out["cross_fitted_ap"]
    assert min(fitted["with_3_mm"]) > max(fitted["cpn_logit"]) + 0.05
    assert max(abs(a - b) for a, b in zip(fitted["with_4.5_mm"], fitted["cpn_logit"])) < 0.02
    assert min(fitted["with_all"]) > max(fitted["cpn_logit"]) + 0.05
    with pytest.raises(argparse.ArgumentTypeError, match="clearances must lie in"):
        bench._clearances("0.003,0")
