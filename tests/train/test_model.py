"""cpn_train/model.py: trilinear retrieval, the level coordinate map, shapes, symmetry, gradients."""
import dataclasses
import math

import numpy as np
import pytest
import torch

from cpn_data.config import DEFAULT_CONFIG, PROJECT_ROOT, ConfigError, ModelConfig, load_config
from cpn_data.grid import trilinear
from cpn_train.model import CPN, Blur3D, ConvBlock3D, level_coordinate, pair_geometry, pair_normals, sample_features, upsample_to

from tests.train.train_fixtures import TINY_MODEL


def _volume(shape=(5, 6, 7), channels=3, seed=0):
    return torch.randn(1, channels, *shape, generator=torch.Generator().manual_seed(seed))


def test_sample_features_integer_coordinates_give_the_voxel_exactly():
    feat = _volume()
    ijk = torch.tensor([[0, 0, 0], [4, 5, 6], [1, 2, 3], [3, 0, 6]], dtype=torch.float32)
    out = sample_features(feat, ijk[None])  # (1, 4, 3)
    want = torch.stack([feat[0, :, i, j, k] for i, j, k in ijk.long().tolist()])
    torch.testing.assert_close(out[0], want, rtol=0, atol=1e-6)


def test_sample_features_fractional_coordinates_blend_linearly():
    feat = _volume()
    # halfway along k between (1, 2, 3) and (1, 2, 4); a quarter along i between (2, 0, 0) and (3, 0, 0)
    u = torch.tensor([[[1, 2, 3.5], [2.25, 0, 0]]])
    out = sample_features(feat, u)[0]
    torch.testing.assert_close(out[0], 0.5 * feat[0, :, 1, 2, 3] + 0.5 * feat[0, :, 1, 2, 4], rtol=0, atol=1e-6)
    torch.testing.assert_close(out[1], 0.75 * feat[0, :, 2, 0, 0] + 0.25 * feat[0, :, 3, 0, 0], rtol=0, atol=1e-6)
    # random points: the numpy trilinear of cpn_data.grid, channel by channel
    u = torch.rand(1, 50, 3) * torch.tensor([4.0, 5.0, 6.0])
    out = sample_features(feat, u)[0]
    for c in range(3):
        want = trilinear(feat[0, c].numpy(), u[0].numpy())
        np.testing.assert_allclose(out[:, c].numpy(), want, atol=1e-5)


def test_sample_features_stays_exact_under_bfloat16_autocast():
    feat = _volume((128, 4, 96))
    u = torch.tensor([[[127.0, 3.0, 95.0], [101.0, 1.0, 77.0]]])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = sample_features(feat.to(torch.bfloat16), u)[0]
    assert out.dtype == torch.float32
    want = torch.stack([feat[0, :, 127, 3, 95], feat[0, :, 101, 1, 77]]).to(torch.bfloat16).float()
    torch.testing.assert_close(out, want, rtol=0, atol=1e-6)


def test_sample_features_at_a_coarse_level_reads_voxel_j_at_u_equal_stride_times_j():
    feat = _volume((4, 4, 3))  # a level of stride 4 over a 16 x 16 x 12 grid
    u = torch.tensor([[[4.0, 8.0, 0.0], [12.0, 0.0, 8.0], [6.0, 8.0, 0.0]]])
    out = sample_features(feat, u, stride=4)[0]
    torch.testing.assert_close(out[0], feat[0, :, 1, 2, 0], rtol=0, atol=1e-6)
    torch.testing.assert_close(out[1], feat[0, :, 3, 0, 2], rtol=0, atol=1e-6)
    torch.testing.assert_close(out[2], 0.5 * (feat[0, :, 1, 2, 0] + feat[0, :, 2, 2, 0]), rtol=0, atol=1e-6)
    assert level_coordinate(torch.tensor(10.0), 4).item() == 2.5


def test_stride2_block_centres_output_voxel_j_on_input_voxel_2j():
    # the derivation of level_coordinate: a centred delta kernel copies input voxel 2j to output voxel j
    block = ConvBlock3D(1, 1, stride=2, groups=0, slope=None)
    with torch.no_grad():
        block.conv.weight.zero_()
        block.conv.weight[0, 0, 1, 1, 1] = 1.0
        block.conv.bias.zero_()
    x = _volume((8, 6, 5), channels=1)
    y = block(x)
    assert y.shape == (1, 1, 4, 3, 3)
    torch.testing.assert_close(y, x[:, :, ::2, ::2, ::2])
    u = torch.tensor([[[2.0, 4.0, 2.0], [6.0, 0.0, 4.0]]])  # input voxels (2j)
    torch.testing.assert_close(sample_features(y, u, stride=2)[0, :, 0], x[0, 0, [2, 6], [4, 0], [2, 4]])


def test_upsample_keeps_coarse_voxel_j_on_fine_voxel_2j():
    x = _volume((3, 4, 2))
    y = upsample_to(x, (6, 7, 4))
    assert y.shape == (1, 3, 6, 7, 4)
    torch.testing.assert_close(y[:, :, ::2, ::2, ::2], x, rtol=0, atol=1e-6)
    torch.testing.assert_close(y[:, :, 1, 0, 0], 0.5 * (x[:, :, 0, 0, 0] + x[:, :, 1, 0, 0]), rtol=0, atol=1e-6)
    torch.testing.assert_close(y[:, :, 5], y[:, :, 4])  # the voxel past the last coarse centre repeats it


def _pass_through(model: CPN) -> CPN:
    """Set every conv to average its input channels at the kernel centre: a linear field goes through unchanged."""
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.Conv3d):
                m.weight.zero_()
                m.weight[:, :, 1, 1, 1] = 1.0 / m.in_channels
                m.bias.zero_()
    return model


def test_every_level_reads_a_linear_field_exactly_where_the_contact_is():
    # end to end over encoder, upsampling and retrieval: with pass-through convolutions (no norm,
    # identity activation) every decoder level holds the input's linear field, so the feature read at
    # u must be f(u) at every level; a wrong level coordinate (e.g. (u + 0.5) / s - 0.5) shifts it
    cfg = ModelConfig(encoder=(2, 2, 2), decoder=(2, 2, 2), feature_levels=3, mlp=(4,), groups=0, slope=1.0,
                      pair_normals=False, hand_fit=0)  # encode returns the feature levels only
    model = _pass_through(CPN(cfg))
    shape = (32, 24, 16)
    a, b = torch.tensor([0.3, -0.2, 0.5]), 1.0
    grid = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in shape], indexing="ij"), -1)
    tsdf = (grid @ a + b)[None, None]  # (1, 1, nx, ny, nz)
    feats = model.encode(tsdf)
    assert [f.shape[2:] for f in feats] == [(8, 6, 4), (16, 12, 8), (32, 24, 16)]
    assert model.strides == [4, 2, 1]
    # contacts within the span of the coarsest level's centres (8 (n - 1) in each axis)
    u = torch.rand(1, 200, 3, generator=torch.Generator().manual_seed(1)) * torch.tensor([24.0, 16.0, 8.0])
    for f, s in zip(feats, model.strides):
        got = sample_features(f, u, s)[0, :, 0]
        torch.testing.assert_close(got, u[0] @ a + b, rtol=0, atol=1e-4)
    # the cell-centred map of a pooled grid would be off here by (s - 1) / 2 input voxels
    wrong = sample_features(feats[0], (u + 0.5) / 4 - 0.5, stride=1)[0, :, 0]  # read at c = (u + 0.5) / 4 - 0.5
    assert (wrong - (u[0] @ a + b)).abs().mean() > 0.3


def test_blur_keeps_a_linear_field_and_its_alignment():
    """Blur3D is symmetric about each voxel: a linear field passes unchanged away from the borders, so
    the anti-aliased encoder still reads f(u) where the contact is (the test above, with the blur)."""
    shape = (32, 24, 16)
    a, b = torch.tensor([0.3, -0.2, 0.5]), 1.0
    grid = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in shape], indexing="ij"), -1)
    tsdf = (grid @ a + b)[None, None]
    blurred = Blur3D()(tsdf)
    torch.testing.assert_close(blurred[..., 1:-1, 1:-1, 1:-1], tsdf[..., 1:-1, 1:-1, 1:-1], rtol=0, atol=1e-5)
    spike = torch.zeros(1, 2, 5, 5, 5)
    spike[0, 1, 2, 2, 2] = 1.0
    out = Blur3D()(spike)
    assert out[0, 0].abs().max() == 0 and abs(out[0, 1].sum().item() - 1.0) < 1e-6  # per channel, sum kept
    assert abs(out[0, 1, 2, 2, 2].item() - 0.5 ** 3) < 1e-6 and abs(out[0, 1, 1, 2, 2].item() - 0.5 ** 2 * 0.25) < 1e-6
    cfg = ModelConfig(encoder=(2, 2, 2), decoder=(2, 2, 2), feature_levels=3, mlp=(4,), groups=0, slope=1.0,
                      antialias=True, pair_normals=False, hand_fit=0)
    model = _pass_through(CPN(cfg))
    shape = (64, 48, 40)  # the borders, where replicating differs from the field, reach a coarse voxel inwards
    grid = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in shape], indexing="ij"), -1)
    tsdf = (grid @ a + b)[None, None]
    u = torch.tensor([20.0, 18.0, 16.0]) + torch.rand(1, 200, 3, generator=torch.Generator().manual_seed(1)) * 6
    for f, s in zip(model.encode(tsdf), model.strides):
        torch.testing.assert_close(sample_features(f, u, s)[0, :, 0], u[0] @ a + b, rtol=0, atol=1e-4)


def test_antialiased_scores_move_less_when_the_scene_moves_by_whole_voxels():
    """The same weights with and without the blur (it has none of its own): rolling a sphere's TSDF and
    its pairs by 1-8 voxels changes the plain network's logits by about 0.7-1.2 of their spread over the
    pairs, the anti-aliased one's by 0.1-0.3 (measured at initialisation, default profile)."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(load_config(DEFAULT_CONFIG).model, hand_fit=0)  # the network alone
    plain = CPN(cfg).eval()
    blurred = CPN(dataclasses.replace(cfg, antialias=True)).eval()
    blurred.load_state_dict(plain.state_dict())
    shape = (64, 64, 48)
    grid = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in shape], indexing="ij"), -1)
    c = torch.tensor([30.3, 31.7, 10.2])
    tsdf = (((grid - c).norm(dim=-1) - 8.0) / 2).clamp(-1, 1)[None, None]
    u = c + 8.0 * torch.nn.functional.normalize(torch.randn(200, 3, generator=torch.Generator().manual_seed(2)), dim=-1)
    pairs = torch.stack([u, 2 * c - u], 1)[None]
    change = {}
    for name, model in (("plain", plain), ("blurred", blurred)):
        with torch.no_grad():
            base = model(tsdf, pairs)
            moved = [model(torch.roll(tsdf, s, dims=2), pairs + torch.tensor([float(s), 0, 0])) for s in range(1, 9)]
        change[name] = torch.stack([(m - base).abs().mean() for m in moved]).mean().item() / base.std().item()
    assert change["blurred"] < 0.5 * change["plain"], change


def test_forward_shapes_batch_independence_and_symmetry():
    torch.manual_seed(0)
    model = CPN(TINY_MODEL).eval()
    tsdf = torch.rand(2, 1, 12, 10, 8) * 2 - 1
    pairs = torch.rand(2, 7, 2, 3) * torch.tensor([11.0, 9.0, 7.0])
    with torch.no_grad():
        logits = model(tsdf, pairs)
        assert logits.shape == (2, 7) and logits.dtype == torch.float32
        torch.testing.assert_close(model(tsdf[1:], pairs[1:])[0], logits[1], atol=1e-5, rtol=1e-5)
        swapped = model(tsdf, pairs.flip(2))  # (p2, p1)
    torch.testing.assert_close(swapped, logits, atol=1e-6, rtol=0)
    assert logits.std() > 0  # not a constant


def test_stem_and_extra_blocks():
    cfg = ModelConfig(stem=4, encoder=(4, 8), blocks=1, decoder=(8, 4), feature_levels=2, mlp=(8,), groups=2, hand_fit=0)
    model = CPN(cfg)
    assert model.strides == [2, 1] and cfg.feature_dim == 12
    assert len(model.encoder.levels[0]) == 2  # stride-2 block + one stride-1 block
    out = model(torch.rand(1, 1, 9, 8, 7), torch.rand(1, 3, 2, 3) * 6)
    assert out.shape == (1, 3) and torch.isfinite(out).all()


def test_asymmetric_model_depends_on_the_contact_order():
    torch.manual_seed(0)
    model = CPN(dataclasses.replace(TINY_MODEL, symmetric=False)).eval()
    tsdf = torch.rand(1, 1, 12, 10, 8) * 2 - 1
    pairs = torch.rand(1, 7, 2, 3) * 7
    with torch.no_grad():
        assert (model(tsdf, pairs) - model(tsdf, pairs.flip(2))).abs().max() > 1e-4


def test_pair_geometry_is_the_vector_and_its_length_in_32_voxel_units():
    pairs = torch.tensor([[[[1.0, 2.0, 3.0], [1.0, 2.0 + 32.0, 3.0]], [[5.0, 5.0, 5.0], [5.0 - 12.0, 5.0, 5.0 + 16.0]]]])
    torch.testing.assert_close(pair_geometry(pairs)[0], torch.tensor([[0.0, 1.0, 0.0, 1.0], [-0.375, 0.0, 0.5, 0.625]]))


def test_pair_geometry_tells_apart_pairs_with_the_same_contact_features():
    """A flat TSDF (the same value everywhere) gives every contact the same features far from the border:
    without the geometry input two such pairs score alike whatever their width or axis; with it, not."""
    torch.manual_seed(0)
    tsdf = torch.full((1, 1, 24, 24, 24), 0.3)
    narrow = torch.tensor([[10.0, 12.0, 12.0], [14.0, 12.0, 12.0]])  # 4 voxels along x
    wide_up = torch.tensor([[12.0, 12.0, 8.0], [12.0, 12.0, 16.0]])  # 8 voxels along z (grid points of every level)
    pairs = torch.stack([narrow, wide_up])[None]
    with torch.no_grad():
        plain = CPN(TINY_MODEL).eval()(tsdf, pairs)[0]
        torch.testing.assert_close(plain[0], plain[1], atol=1e-6, rtol=0)
        geo = CPN(dataclasses.replace(TINY_MODEL, pair_geometry=True)).eval()
        scores = geo(tsdf, pairs)[0]
        assert (scores[0] - scores[1]).abs() > 1e-3
        torch.testing.assert_close(geo(tsdf, pairs.flip(2))[0], scores, atol=1e-6, rtol=0)  # still symmetric


def _slab(n: int = 32, lo: float = 10.0, hi: float = 20.0) -> torch.Tensor:
    """(1, 1, n, n, n) TSDF (voxel units, clipped at 3) of a slab lo < x < hi: two parallel faces, normals -x and +x."""
    x = torch.arange(n, dtype=torch.float32)[:, None, None].expand(n, n, n)
    return torch.maximum(lo - x, x - hi).clamp(-3, 3)[None, None]


def test_pair_normals_are_the_angles_of_the_tsdf_normals_with_the_contact_line_in_15_deg():
    tsdf = _slab()
    across = torch.tensor([[10.0, 16.0, 16.0], [20.0, 16.0, 16.0]])  # squarely across
    t = 10.0 * math.tan(math.radians(20.0))
    slanted = torch.tensor([[10.0, 16.0 - t / 2, 16.0], [20.0, 16.0 + t / 2, 16.0]])  # 20 deg off both normals
    pairs = torch.stack([across, slanted])[None]
    want = torch.tensor([[0.0, 0.0, 0.0], [20 / 15, 20 / 15, 0.0]])
    torch.testing.assert_close(pair_normals(tsdf, pairs)[0], want, atol=2e-3, rtol=0)  # acos near 1: float32
    torch.testing.assert_close(pair_normals(tsdf, pairs.flip(2))[0], want, atol=2e-3, rtol=0)
    far = torch.tensor([[[[2.0, 16.0, 16.0], [27.0, 16.0, 16.0]]]])  # where the TSDF is flat: no normal, 90 deg
    torch.testing.assert_close(pair_normals(tsdf, far)[0], torch.full((1, 3), 6.0))
    half = torch.tensor([[[[10.0, 16.0, 16.0], [15.0, 16.0, 16.0]]]])  # p2 inside the slab, 5 voxels from both faces
    assert pair_normals(tsdf, half)[0, 0].tolist() == pytest.approx([0.0, 6.0, 6.0], abs=2e-3)


def test_pair_normals_tell_a_slanted_pair_on_flat_faces_from_a_straight_one():
    """On the two faces of a slab both pairs read the same contact features (the faces are the same all along),
    so only the normals input can tell the 20-deg pair, which fails a 16.7-deg friction cone, from the straight one."""
    torch.manual_seed(0)
    tsdf = _slab()
    t = 10.0 * math.tan(math.radians(20.0))
    pairs = torch.tensor([[[[10.0, 16.0 - t / 2, 16.0], [20.0, 16.0 + t / 2, 16.0]],
                           [[10.0, 16.0, 16.0], [20.0, 16.0, 16.0]]]])
    model = CPN(TINY_MODEL).eval()
    normals = CPN(dataclasses.replace(TINY_MODEL, pair_normals=True)).eval()
    with torch.no_grad():
        plain = model(tsdf, pairs)[0]
        scores = normals(tsdf, pairs)[0]
        torch.testing.assert_close(normals(tsdf, pairs.flip(2))[0], scores, atol=1e-6, rtol=0)  # still symmetric
    assert (plain[0] - plain[1]).abs() < 1e-6 and (scores[0] - scores[1]).abs() > 1e-3


def test_hand_fit_input_is_needed_read_and_the_same_for_both_contact_orders():
    torch.manual_seed(0)
    model = CPN(dataclasses.replace(TINY_MODEL, hand_fit=8)).eval()
    tsdf, pairs = torch.rand(1, 1, 12, 10, 8) * 2 - 1, torch.rand(1, 5, 2, 3) * 7
    fits = torch.zeros(1, 5, 3), torch.ones(1, 5, 3)
    with torch.no_grad():
        fitted = [model(tsdf, pairs, f)[0] for f in fits]
        assert (fitted[0] - fitted[1]).abs().min() > 1e-4  # every pair's score moves with its numbers
        torch.testing.assert_close(model(tsdf, pairs.flip(2), fits[1])[0], fitted[1], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match=r"hand_fit must be \(1, 5, 3\) for this model, got None"):
        model(tsdf, pairs)
    with pytest.raises(ValueError, match="hand_fit must be None for this model"):
        CPN(TINY_MODEL)(tsdf, pairs, fits[0])


def test_bad_shapes_raise():
    model = CPN(TINY_MODEL)
    with pytest.raises(ValueError, match="tsdf must be"):
        model(torch.zeros(1, 12, 10, 8), torch.zeros(1, 3, 2, 3))
    with pytest.raises(ValueError, match="pairs must be"):
        model(torch.zeros(1, 1, 12, 10, 8), torch.zeros(1, 3, 3))
    with pytest.raises(ValueError, match="pairs must be"):
        model(torch.zeros(2, 1, 12, 10, 8), torch.zeros(1, 3, 2, 3))


def test_every_parameter_gets_a_finite_gradient():
    torch.manual_seed(0)
    model = CPN(TINY_MODEL)
    tsdf = torch.rand(2, 1, 12, 10, 8) * 2 - 1
    pairs = torch.rand(2, 7, 2, 3) * 7
    model(tsdf, pairs).square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_profiles():
    paper = load_config(PROJECT_ROOT / "configs" / "paper.toml").model
    assert paper.encoder == (16, 32, 64, 128, 256) and paper.output_stride == 1
    assert paper.feature_dim == 120  # 64 + 32 + 16 + 8 channels per contact
    default = load_config(DEFAULT_CONFIG).model
    assert default.output_stride == 2
    model = CPN(paper)
    assert model.strides == [8, 4, 2, 1]
    with torch.no_grad():  # the paper net on a small grid (5 stride-2 levels: 32 -> 1)
        assert model(torch.zeros(1, 1, 32, 32, 32), torch.full((1, 4, 2, 3), 10.0)).shape == (1, 4)


def test_model_config_validation():
    with pytest.raises(ConfigError, match="model.decoder"):
        ModelConfig(encoder=(4, 8), decoder=(8, 4, 4))
    with pytest.raises(ConfigError, match="model.feature_levels"):
        ModelConfig(encoder=(4, 8), decoder=(8, 4), feature_levels=3)
    with pytest.raises(ConfigError, match="model.groups"):
        ModelConfig(encoder=(6, 8), decoder=(8, 4), feature_levels=2, groups=4)
