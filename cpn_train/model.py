"""The Contact-Point Network (CPN): a 3D encoder-decoder over the TSDF and a pair classifier.

The volume goes through stride-2 convolution blocks (the encoder) and back up
through decoder levels that join the encoder output of the same resolution
(a U-Net). For each contact of a pair, features are read from the finest
``feature_levels`` decoder levels by trilinear interpolation; the two
contacts' features are concatenated and an MLP gives one logit per pair.
With ``pair_geometry`` the MLP also reads the pair's own geometry (see
:func:`pair_geometry`): the features say what the surface looks like around
each contact, but not where the two contacts are relative to each other, i.e.
the grasp axis and the opening width. With ``pair_normals`` it reads the
three angles of :func:`pair_normals`: how the input TSDF's normals at the two
contacts line up with the line between them, what the antipodal baseline
ranks by. With ``hand_fit`` it also reads, per
pair, whether the hand fits along the pair's approaches, numbers computed from
the TSDF by :class:`cpn_train.hand_fit.HandFit` and given to :meth:`CPN.forward`.
With ``quality_head`` a second linear head on the same MLP gives a second
logit per pair: its sigmoid estimates the pair's antipodal quality on the
noise-free geometry (``train.quality_loss``), so the graspability logit can
keep the 0/1 labels while the quality ranks the pairs it calls graspable.

Coordinates. A contact is a continuous voxel coordinate u of the input grid
(DESIGN.md section 3: integer u is a voxel centre; index order (i, j, k) =
(x, y, z) of the volume array). A kernel-3, stride-2, padding-1 convolution
centres output voxel j on input voxel 2j, and the decoder's upsampling keeps
that alignment, so voxel j of a level with accumulated stride s sits on input
voxel s * j and u maps to the level coordinate ``c = u / s`` (see
:func:`level_coordinate`; the ``(u + 0.5) / s - 0.5`` of a pooled, cell-aligned
grid would be off by (s - 1) / 2 input voxels here).
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from cpn_data.config import ModelConfig

HAND_FIT_FEATURES = 3  # numbers per pair that cpn_train.hand_fit.HandFit returns before its clear shares
NORMAL_FEATURES = 3  # numbers per pair that pair_normals returns


def hand_fit_features(cfg: ModelConfig) -> int:
    """Hand-fit numbers per pair a model of ``cfg`` reads: the three, one per clearance (0 without the input)."""
    return (HAND_FIT_FEATURES + len(cfg.hand_fit_clearances)) * (cfg.hand_fit > 0)


def level_coordinate(u: torch.Tensor, stride: int) -> torch.Tensor:
    """Continuous voxel coordinate u of the input grid -> coordinate of a level with accumulated ``stride``.

    Voxel j of the level is centred on input voxel ``stride * j`` (kernel-3,
    stride-2, padding-1 convolutions), so the map is ``u / stride``.
    """
    return u / stride


def sample_features(feat: torch.Tensor, u: torch.Tensor, stride: int = 1) -> torch.Tensor:
    """Trilinear read of a feature volume at contacts.

    feat: (B, C, nx, ny, nz) features of a level with accumulated ``stride``.
    u: (B, M, 3) continuous voxel coordinates (i, j, k) of the input grid.
    Returns (B, M, C). At integer level coordinates the result is the voxel's
    feature exactly; between voxels, the trilinear blend; outside, the border
    value.
    """
    B, C = feat.shape[:2]
    u = u.float()
    n = torch.tensor(feat.shape[2:], dtype=torch.float32, device=u.device)
    c = level_coordinate(u, stride)
    # align_corners=True maps -1 / +1 to the centres of the first / last voxel, i.e. c = 0 / n - 1
    g = 2 * c / (n - 1).clamp(min=1) - 1  # (B, M, 3) in (i, j, k) order
    g = g.flip(-1).reshape(B, 1, 1, -1, 3).float()  # grid_sample wants (x=W=k, y=H=j, z=D=i)
    # float32 even under autocast: a bfloat16 grid would be off by up to half a voxel at 128 voxels
    out = F.grid_sample(feat.float(), g, mode="bilinear", padding_mode="border", align_corners=True)
    return out.view(B, C, -1).transpose(1, 2)  # (B, M, C)


GEOMETRY_SCALE = 32.0  # voxels: the pair vector is divided by this (32 voxels = 0.096 m at 3 mm), so it is O(1)


def pair_geometry(pairs: torch.Tensor) -> torch.Tensor:
    """pairs: (B, P, 2, 3) continuous voxel coordinates -> (B, P, 4): (u2 - u1) / 32 and its length / 32.

    In the volume's own axes and voxel units, like the features: the vector's
    direction is the grasp axis (its z part the axis's tilt from the table),
    its length the opening the hand needs.
    """
    d = (pairs[:, :, 1] - pairs[:, :, 0]).float() / GEOMETRY_SCALE
    return torch.cat([d, d.norm(dim=-1, keepdim=True)], dim=-1)


NORMAL_ANGLE_UNIT = math.radians(15.0)  # pair_normals gives angles in this unit: 0 squarely across, 1.1 at a 16.7-deg cone


def pair_normals(tsdf: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """tsdf: (B, 1, nx, ny, nz) input TSDF; pairs: (B, P, 2, 3) continuous voxel coordinates -> (B, P, 3).

    The angles between d and -n1, between d and n2, and between n1 and -n2,
    in units of 15 deg (NORMAL_ANGLE_UNIT), where n1, n2 are the unit TSDF
    gradients at the two contacts (central differences of the trilinear
    field, one voxel either side; positive outside, so they point out of the
    surface) and d the unit vector from p1 to p2, all in the volume's own
    (isotropic) voxel axes. A pair squarely across an object gives 0, 0, 0; a
    pair 20 deg off both faces 1.33, 1.33, 0. Angles, not cosines: a friction
    cone's worth of tilt moves a cosine by only 0.04, an angle by 1.1 units.
    Where the TSDF is flat (truncated or unobserved) a normal is 0 and its
    angles are 90 deg (6 units). Swapping the contacts swaps the first two.
    """
    B, P = pairs.shape[:2]
    u = pairs.reshape(B, 2 * P, 1, 3).float()
    e = torch.eye(3, dtype=torch.float32, device=u.device)
    v = sample_features(tsdf.float(), torch.cat([u + e, u - e], 2).reshape(B, 12 * P, 3))  # (B, 12P, 1)
    v = v.view(B, 2 * P, 2, 3)
    n = F.normalize(0.5 * (v[:, :, 0] - v[:, :, 1]), dim=-1, eps=1e-6).view(B, P, 2, 3)
    d = F.normalize((pairs[:, :, 1] - pairs[:, :, 0]).float(), dim=-1, eps=1e-6)  # (B, P, 3)
    cos = torch.stack([-(n[:, :, 0] * d).sum(-1), (n[:, :, 1] * d).sum(-1), -(n[:, :, 0] * n[:, :, 1]).sum(-1)], -1)
    return torch.acos(cos.clamp(-1.0, 1.0)) / NORMAL_ANGLE_UNIT


def upsample_to(x: torch.Tensor, size: tuple[int, ...]) -> torch.Tensor:
    """Double the resolution of (B, C, n...) keeping voxel j on fine voxel 2j, to ``size`` (2n - 1 or 2n).

    Fine voxel i reads coarse coordinate i / 2 (linear interpolation); a fine
    size of 2n needs one voxel past the last coarse centre, which repeats the border.
    """
    pad = []
    for want, have in zip(reversed(size), reversed(x.shape[2:])):
        if want not in (2 * have - 1, 2 * have):
            raise ValueError(f"cannot upsample {tuple(x.shape[2:])} to {tuple(size)}")
        pad += [0, want - (2 * have - 1)]
    if any(pad):
        x = F.pad(x, pad, mode="replicate")  # on the coarse grid: 8x less memory than on the fine one
    x = F.interpolate(x, size=tuple(2 * m - 1 for m in x.shape[2:]), mode="trilinear", align_corners=True)
    return x[(..., *(slice(0, n) for n in size))]


class ConvBlock3D(nn.Module):
    """Conv3d (kernel 3, padding 1), optional GroupNorm, optional LeakyReLU (the paper's figure 3)."""

    def __init__(self, cin: int, cout: int, stride: int = 1, groups: int = 0, slope: float | None = 0.01):
        super().__init__()
        self.conv = nn.Conv3d(cin, cout, kernel_size=3, stride=stride, padding=1, bias=groups == 0)
        self.norm = nn.GroupNorm(groups, cout) if groups else nn.Identity()
        self.act = nn.LeakyReLU(slope, inplace=True) if slope is not None else nn.Identity()

    def forward(self, x):
        return self.act(self.norm(self.conv(x)))  # (B, cout, ceil(n / stride)...)


class MLPBlock(nn.Module):
    """Linear and LeakyReLU over the last axis."""

    def __init__(self, cin: int, cout: int, slope: float = 0.01):
        super().__init__()
        self.fc = nn.Linear(cin, cout)
        self.act = nn.LeakyReLU(slope, inplace=True)

    def forward(self, x):
        return self.act(self.fc(x))


class Blur3D(nn.Module):
    """A fixed binomial [1, 2, 1] / 4 blur along each axis, per channel, with replicated borders.

    Before a stride-2 convolution it removes what the subsampling would alias
    (anti-aliased downsampling): without it, the features of a scene shifted by
    one voxel are not those of the original shifted, so a pair's score depends
    on where its object lies on the lattice of the deepest stride. Symmetric
    about each voxel, so voxel j of the strided level stays on input voxel 2j.
    No parameters: a checkpoint loads with it on or off.
    """

    def forward(self, x):  # (B, C, nx, ny, nz) -> the same shape
        k = torch.tensor([0.25, 0.5, 0.25], dtype=x.dtype, device=x.device)
        C = x.shape[1]
        for axis in range(3):
            shape = [1, 1, 1]
            shape[axis] = 3
            pad = [0, 0, 0, 0, 0, 0]
            pad[4 - 2 * axis:6 - 2 * axis] = [1, 1]  # F.pad lists the last axis first
            x = F.conv3d(F.pad(x, pad, mode="replicate"), k.view(1, 1, *shape).expand(C, 1, *shape), groups=C)
        return x


class Encoder(nn.Module):
    """Optional full-resolution stem, then stride-2 levels; returns every level's output, fine to coarse."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        g, a = cfg.groups, cfg.slope
        self.stem = ConvBlock3D(1, cfg.stem, 1, g, a) if cfg.stem else None
        cin = cfg.stem or 1
        self.levels = nn.ModuleList()
        for cout in cfg.encoder:
            blocks = [ConvBlock3D(cin, cout, 2, g, a)] + [ConvBlock3D(cout, cout, 1, g, a) for _ in range(cfg.blocks)]
            self.levels.append(nn.Sequential(*blocks))
            cin = cout
        self.blur = Blur3D() if cfg.antialias else nn.Identity()  # before each level's stride

    def forward(self, x):
        outs = [self.stem(x) if self.stem is not None else x]  # stride 1: the stem, or the TSDF itself
        for level in self.levels:
            outs.append(level(self.blur(outs[-1])))  # (B, C_l, n / 2**l...)
        return outs


class Decoder(nn.Module):
    """Each level doubles the resolution, joins the encoder output of that resolution, and convolves."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        skips = [cfg.stem or 1] + list(cfg.encoder)  # encoder widths by level, stride 1 first
        cin = cfg.encoder[-1]
        self.levels = nn.ModuleList()
        for l, cout in enumerate(cfg.decoder):
            skip = skips[len(cfg.encoder) - 1 - l]
            self.levels.append(ConvBlock3D(cin + skip, cout, 1, cfg.groups, cfg.slope))
            cin = cout

    def forward(self, enc):
        x = enc[-1]
        outs = []
        for l, level in enumerate(self.levels):
            skip = enc[-2 - l]
            x = torch.cat([upsample_to(x, skip.shape[2:]), skip], dim=1)  # (B, C + C_skip, 2n...)
            x = level(x)
            outs.append(x)
        return outs  # coarse to fine


class CPN(nn.Module):
    """Contact-Point Network: logit of a contact pair being a good grasp, given the TSDF."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        E, L = len(cfg.encoder), cfg.feature_levels
        self.strides = [2 ** (E - 1 - l) for l in range(len(cfg.decoder))][-L:]  # of the levels read
        widths = [2 * cfg.feature_dim + 4 * cfg.pair_geometry + NORMAL_FEATURES * cfg.pair_normals
                  + hand_fit_features(cfg)] + list(cfg.mlp)
        self.mlp = nn.Sequential(*[MLPBlock(a, b, cfg.slope) for a, b in zip(widths[:-1], widths[1:])])
        self.head = nn.Linear(widths[-1], 1)
        self.quality = nn.Linear(widths[-1], 1) if cfg.quality_head else None

    def encode(self, tsdf: torch.Tensor) -> list[torch.Tensor]:
        """tsdf: (B, 1, nx, ny, nz) -> the feature volumes read at contacts, coarse to fine.

        With ``pair_normals`` the input TSDF itself comes last: :meth:`classify`
        reads its normals at the contacts.
        """
        if tsdf.ndim != 5 or tsdf.shape[1] != 1:
            raise ValueError(f"tsdf must be (B, 1, nx, ny, nz), got {tuple(tsdf.shape)}")
        feats = self.decoder(self.encoder(tsdf))[-self.cfg.feature_levels:]
        return feats + [tsdf] if self.cfg.pair_normals else feats

    def classify(self, feats: list[torch.Tensor], pairs: torch.Tensor, hand_fit: torch.Tensor | None = None,
                 with_quality: bool = False):
        """feats from :meth:`encode`; pairs: (B, P, 2, 3) continuous voxel coordinates; hand_fit: (B, P, H)
        :class:`cpn_train.hand_fit.HandFit` numbers (H = :func:`hand_fit_features`), needed exactly when
        ``cfg.hand_fit`` -> logits (B, P);
        with ``with_quality`` (a model with ``cfg.quality_head``), (logits, quality logits), both (B, P)."""
        if with_quality and self.quality is None:
            raise ValueError("this model has no quality head (model.quality_head)")
        B = feats[0].shape[0]
        tsdf = feats[-1] if self.cfg.pair_normals else None
        feats = feats[:-1] if self.cfg.pair_normals else feats
        if pairs.ndim != 4 or pairs.shape[0] != B or pairs.shape[2:] != (2, 3):
            raise ValueError(f"pairs must be (B={B}, P, 2, 3), got {tuple(pairs.shape)}")
        P = pairs.shape[1]
        want = (B, P, hand_fit_features(self.cfg)) if self.cfg.hand_fit else None
        if (None if hand_fit is None else tuple(hand_fit.shape)) != want:
            raise ValueError(f"hand_fit must be {want if want else 'None'} for this model, got "
                             f"{None if hand_fit is None else tuple(hand_fit.shape)}")
        u = pairs.reshape(B, 2 * P, 3).float()
        f = torch.cat([sample_features(x, u, s) for x, s in zip(feats, self.strides)], dim=-1)  # (B, 2P, F)
        f = f.view(B, P, 2, -1)  # (B, P, 2, F)
        x, x_swap = f.flatten(2), f.flip(2).flatten(2)  # (B, P, 2F): contacts in order and swapped
        if self.cfg.pair_geometry:
            g = pair_geometry(pairs)  # (B, P, 4); swapping the contacts turns the vector round
            x, x_swap = torch.cat([x, g], -1), torch.cat([x_swap, -g[..., :3], g[..., 3:]], -1)
        if self.cfg.pair_normals:
            a = pair_normals(tsdf, pairs)  # (B, P, 3); swapping the contacts swaps the first two angles
            x, x_swap = torch.cat([x, a], -1), torch.cat([x_swap, a[..., [1, 0, 2]]], -1)
        if hand_fit is not None:  # the same for both contact orders
            h = hand_fit.to(x.dtype)
            x, x_swap = torch.cat([x, h], -1), torch.cat([x_swap, h], -1)
        heads = [self.head] + [self.quality] * with_quality
        hidden = self.mlp(x)
        out = [head(hidden) for head in heads]  # each (B, P, 1)
        if self.cfg.symmetric:
            hidden_swap = self.mlp(x_swap)
            out = [0.5 * (o + head(hidden_swap)) for o, head in zip(out, heads)]
        out = [o.squeeze(-1).float() for o in out]  # each (B, P)
        return tuple(out) if with_quality else out[0]

    def forward(self, tsdf: torch.Tensor, pairs: torch.Tensor, hand_fit: torch.Tensor | None = None,
                with_quality: bool = False):
        """tsdf: (B, 1, nx, ny, nz) float; pairs: (B, P, 2, 3) continuous voxel coordinates; hand_fit: (B, P, H)
        when ``cfg.hand_fit`` (see :meth:`classify`) -> logits (B, P), or (logits, quality logits) with
        ``with_quality``.

        sigmoid(logits) is the score of each pair; sigmoid(quality logits) its estimated antipodal quality.
        """
        return self.classify(self.encode(tsdf), pairs, hand_fit, with_quality)
