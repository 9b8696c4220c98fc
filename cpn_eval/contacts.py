"""Contact sampling on a TSDF: surface points and their opposite contacts.

Marching cubes runs at ``detect.mc_step`` from the first voxel layer at or
above ``detect.min_contact_z`` (so a low object's short sides get a row of
vertices as low as allowed). For every vertex p1 of the smoothed TSDF, the
outward normal n1 is the smoothed TSDF's gradient there (central
differences, one voxel either side, read trilinearly); the opposite contact
p2 is the first point along -n1 where the smoothed TSDF turns from negative
(inside) to positive (free), searched at ``detect.ray_steps`` samples between
``detect.ray_min`` and ``detect.ray_max`` and interpolated linearly between
the two samples that bracket the crossing. A ray that starts outside (the
first sample is not negative) or never reaches free space within ``ray_max``
is dropped, so every pair is at most the gripper's maximum width wide.
Where ``detect.thin_height`` is set (thin objects lying on the table), a
vertex below it whose ray crosses into free space between
``detect.thin_ray_min`` and ``ray_min`` also gets that nearer crossing as a
thin pair (samples in front of the default ones, no farther apart), after
all the others: the pairs before them are exactly the paper's search's
(``thin_height`` 0), in its order. A vertex below
``detect.low_height`` whose normal is 10 to 60 degrees from level casts a
second, level ray (along -n1 with its z part removed): a low object is grasped with a
level closing axis, since a tilted one drops the lower finger into the table,
and its sides' normals lean where the object meets the table.

Everything runs in torch on the volume's device except marching cubes
(scikit-image, on the CPU).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from skimage.measure import marching_cubes

from cpn_data.grid import Grid
from cpn_data.tsdf import gaussian_smooth
from cpn_eval.volume import Sampler, Volume

# A low vertex casts a level ray too when its normal's |z| lies in this range: 10 to 60 deg from level (a
# more level normal's own ray is level already).
LEVEL_RAY_NZ = (0.174, 0.866)
# A voxel above -1 + this is observed (never-observed voxels hold exactly -1, DESIGN.md section 3).
UNKNOWN_BAND = 1e-3


@dataclass
class Contacts:
    """Contact pairs found on a TSDF; N pairs, torch tensors on the detector's device.

    p1, p2: (N, 3) float32 world frame, metres (p1 the surface vertex, p2 the
    opposite contact). u1, u2: (N, 3) float32 continuous voxel coordinates of
    the same points. n1, n2: (N, 3) float32 outward unit normals (TSDF
    gradient) at p1 and p2, world frame. level: (N,) bool, True where p2 came
    from the level ray of a low vertex. thin: (N,) bool, True where p2 is a
    thin vertex's crossing before ``detect.ray_min`` (``detect.thin_height``).
    vertices: (V, 3) float32 world and
    faces: (F, 3) int64: the marching-cubes surface (all vertices, for drawing).
    tsdf, smoothed: (nx, ny, nz) float32 input and smoothed TSDF. grid: the
    volume's :class:`cpn_data.grid.Grid`. timings_ms: smoothing, marching_cubes, ray_search.
    """

    p1: torch.Tensor
    p2: torch.Tensor
    u1: torch.Tensor
    u2: torch.Tensor
    n1: torch.Tensor
    n2: torch.Tensor
    vertices: np.ndarray
    faces: np.ndarray
    tsdf: torch.Tensor  # (nx, ny, nz) float32 the input TSDF, on the device of the work
    smoothed: torch.Tensor  # (nx, ny, nz) float32 after Gaussian smoothing: the surface's source
    grid: Grid | None = None
    timings_ms: dict = field(default_factory=dict)
    level: torch.Tensor | None = None  # (N,) bool; None where not recorded (pairs made elsewhere)
    thin: torch.Tensor | None = None  # (N,) bool; None where not recorded

    def subset(self, keep: torch.Tensor) -> "Contacts":
        """The pairs ``keep`` ((N,) bool or indices) of these, with the same surface, TSDFs and grid."""
        pick = {name: getattr(self, name)[keep] for name in ("p1", "p2", "u1", "u2", "n1", "n2")}
        for name in ("level", "thin"):
            pick[name] = None if getattr(self, name) is None else getattr(self, name)[keep]
        return dataclasses.replace(self, **pick)

    def __len__(self) -> int:
        return int(self.p1.shape[0])

    @property
    def width(self) -> torch.Tensor:
        """(N,) distance |p2 - p1| in metres."""
        return torch.linalg.norm(self.p2 - self.p1, dim=-1)

    @property
    def grasp_vector(self) -> torch.Tensor:
        """(N, 3) unit vectors (p2 - p1) / |p2 - p1|."""
        return torch.nn.functional.normalize(self.p2 - self.p1, dim=-1)

    def pairs(self) -> torch.Tensor:
        """(N, 2, 3) the pairs (u1, u2) in continuous voxel coordinates, as the network takes them."""
        return torch.stack([self.u1, self.u2], dim=1)


def sync_device(device: torch.device) -> None:
    """Wait for queued CUDA work, so that wall-clock phase times are honest."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _unit(v: torch.Tensor, eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    n = torch.linalg.norm(v, dim=-1, keepdim=True)
    return v / n.clamp(min=eps), n[..., 0] > eps


def surface_vertices(smoothed: np.ndarray, step: int, k0: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes (level 0) of ``smoothed[:, :, k0:]``.

    Returns vertices (V, 3) float32 in continuous voxel coordinates of the
    full grid and faces (F, 3) int64; empty arrays when the volume has no
    zero crossing.
    """
    sub = np.ascontiguousarray(smoothed[:, :, k0:])
    if sub.shape[2] < 2 or not (sub.min() < 0.0 < sub.max()):
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64)
    verts, faces, _, _ = marching_cubes(sub, level=0.0, step_size=step, allow_degenerate=False)
    verts[:, 2] += k0
    return verts.astype(np.float32), faces.astype(np.int64)


def on_observed_surface(tsdf: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """(N,) bool: a voxel within one of the points ``u`` (N, 3) (voxel coordinates) is observed inside a surface.

    A real surface has its inner truncation band seen (-1 < TSDF < 0). The zero level between
    seen free space and never-observed space (-1: the edge of every camera's view, the shadow
    behind an object) has none, and contacts there would be on no object. Looks up the 27
    voxels around each point's nearest voxel.
    """
    if len(u) == 0:
        return torch.zeros(0, dtype=torch.bool, device=u.device)
    hi = torch.tensor(tsdf.shape, device=u.device) - 1
    base = torch.round(u).long()
    offsets = torch.stack(torch.meshgrid(*[torch.arange(-1, 2, device=u.device)] * 3, indexing="ij"), -1).reshape(-1, 3)
    idx = torch.minimum(torch.maximum(base[:, None, :] + offsets, torch.zeros_like(hi)), hi)  # (N, 27, 3)
    v = tsdf[idx[..., 0], idx[..., 1], idx[..., 2]]
    return ((v > -1.0 + UNKNOWN_BAND) & (v < 0)).any(dim=1)


def observed_faces(contacts: "Contacts", grid) -> np.ndarray:
    """(F', 3) the faces of ``contacts.faces`` whose three vertices lie on observed surfaces (for drawing)."""
    if len(contacts.faces) == 0:
        return contacts.faces
    u = torch.as_tensor(grid.world_to_voxel(contacts.vertices), dtype=torch.float32, device=contacts.tsdf.device)
    seen = on_observed_surface(contacts.tsdf, u).cpu().numpy()
    return contacts.faces[seen[contacts.faces].all(axis=1)]


def ray_samples(d, z: torch.Tensor, device) -> tuple[torch.Tensor, int, torch.Tensor]:
    """Where the opposite-contact search samples the rays.

    d: ``cfg.detect``; z: (N,) world heights of the rays' vertices (m).
    Returns s (S,) float32, the sample distances along a ray (m); head, the
    index of the first of the default samples (``ray_steps`` from ``ray_min``
    to ``ray_max``); and thin (N,) bool, the vertices below
    ``detect.thin_height`` that may use the head samples in front of those
    (from ``thin_ray_min``, no farther apart). With ``thin_height`` 0, or
    ``thin_ray_min`` not under ``ray_min``, head is 0 and thin all False.
    """
    s = torch.linspace(d.ray_min, d.ray_max, d.ray_steps, device=device)
    if not (d.thin_height > 0 and d.thin_ray_min < d.ray_min):
        return s, 0, torch.zeros(len(z), dtype=torch.bool, device=device)
    spacing = (d.ray_max - d.ray_min) / max(d.ray_steps - 1, 1)
    head = int(np.ceil((d.ray_min - d.thin_ray_min) / spacing - 1e-9))
    s = torch.cat([torch.linspace(d.thin_ray_min, d.ray_min, head + 1, device=device)[:-1], s])
    return s, head, z < d.thin_height


def sample_contacts(volume: Volume, cfg, device=None, surface: torch.Tensor | None = None) -> Contacts:
    """Contact pairs of a TSDF (the detector's first stage).

    volume: :class:`cpn_eval.volume.Volume`. cfg: the full
    :class:`cpn_data.config.Config` (uses ``cfg.tsdf.smooth_kernel``,
    ``cfg.tsdf.smooth_sigma2`` and ``cfg.detect``). device: torch device for
    the work (default: where the TSDF is). surface: optional (nx, ny, nz)
    float32 TSDF on that device to find the surface in instead of the volume's
    (the detector passes it with its speckle filled, :mod:`cpn_eval.unknown`);
    ``Contacts.tsdf`` stays the volume's. Vertices below
    ``detect.min_contact_z`` (world, metres) are skipped: even with the
    deepest grasp depth the fingertips would not clear the table. Returns
    :class:`Contacts`.
    """
    d = cfg.detect
    grid = volume.grid
    raw = volume.tensor(device)
    device = raw.device
    surface = raw if surface is None else surface.to(device=device, dtype=torch.float32)
    vs = grid.voxel_size
    origin = torch.tensor(grid.origin, dtype=torch.float32, device=device)
    timings = {}

    # 1. Gaussian smoothing
    t = time.perf_counter()
    smoothed = gaussian_smooth(surface, cfg.tsdf.smooth_kernel, cfg.tsdf.smooth_sigma2)
    sync_device(device)
    timings["smoothing"] = 1e3 * (time.perf_counter() - t)

    # 2. marching cubes from the first layer at or above min_contact_z
    t = time.perf_counter()
    k0 = int(np.clip(np.ceil((d.min_contact_z - grid.origin[2]) / vs - 0.5), 0, grid.shape[2] - 1))
    verts, faces = surface_vertices(smoothed.cpu().numpy(), d.mc_step, k0)
    u1 = torch.as_tensor(verts, device=device)
    u1 = u1[grid.origin[2] + (u1[:, 2] + 0.5) * vs >= d.min_contact_z]
    if d.observed_surface:
        u1 = u1[on_observed_surface(surface, u1)]
    timings["marching_cubes"] = 1e3 * (time.perf_counter() - t)

    # 3. normals from the TSDF gradient, and the opposite contacts along -n1 (and level rays near the table)
    t = time.perf_counter()
    sample = Sampler(smoothed)
    n1, ok = _unit(sample.gradient(u1))
    u1, n1 = u1[ok], n1[ok]
    ray = n1
    level_ray = torch.zeros(len(u1), dtype=torch.bool, device=device)
    tilt = n1[:, 2].abs()
    low = (grid.origin[2] + (u1[:, 2] + 0.5) * vs < d.low_height) & (tilt > LEVEL_RAY_NZ[0]) & (tilt < LEVEL_RAY_NZ[1])
    if bool(low.any()):
        level, _ = _unit(n1[low] * n1.new_tensor([1.0, 1.0, 0.0]))
        u1, n1, ray = torch.cat([u1, u1[low]]), torch.cat([n1, n1[low]]), torch.cat([ray, level])
        level_ray = torch.cat([level_ray, torch.ones(int(low.sum()), dtype=torch.bool, device=device)])
    s, head, thin = ray_samples(d, grid.origin[2] + (u1[:, 2] + 0.5) * vs, device)
    s = s / vs  # (S,) voxels
    # every ray searches the default samples (from index head): the paper's pairs, in the paper's order. Only a
    # thin vertex's ray reads the head samples in front of them, and one that starts inside at thin_ray_min and
    # reaches free space by ray_min adds that crossing as a second, thin pair (narrower than ray_min) after
    # all the others; its paper pair, where it has one, stays
    val = sample(u1[:, None, :] - ray[:, None, :] * s[None, head:, None])  # (N, S - head)
    start = torch.full((len(u1),), head, dtype=torch.int64, device=device)
    if head:
        front = torch.zeros((len(u1), head), dtype=val.dtype, device=device)  # not read where start == head
        front[thin] = sample(u1[thin, None, :] - ray[thin, None, :] * s[None, :head, None])
        val = torch.cat([front, val], dim=1)  # (N, S)
        extra = torch.nonzero(thin & (val[:, 0] < 0) & (val[:, 1:head + 1] >= 0).any(dim=1))[:, 0]
        u1, n1, ray, level_ray = (torch.cat([x, x[extra]]) for x in (u1, n1, ray, level_ray))
        val = torch.cat([val, val[extra]])
        start = torch.cat([start, torch.zeros(len(extra), dtype=torch.int64, device=device)])
    cols = torch.arange(len(s), device=device)
    free = (val >= 0) & (cols[None, :] >= start[:, None])
    first = torch.argmax(free.to(torch.uint8), dim=1)  # first free sample from the start (0 if none)
    keep = (val.gather(1, start[:, None])[:, 0] < 0) & free.any(dim=1)
    u1, n1, ray, val, first, level_ray = u1[keep], n1[keep], ray[keep], val[keep], first[keep], level_ray[keep]
    thin_pair = start[keep] < head
    rows = torch.arange(len(first), device=device)
    v0, v1 = val[rows, first - 1], val[rows, first]  # bracket: v0 < 0 <= v1
    depth = s[first - 1] + (v0 / (v0 - v1)) * (s[first] - s[first - 1])  # voxels
    u2 = u1 - ray * depth[:, None]
    n2, ok = _unit(sample.gradient(u2))
    u1, u2, n1, n2, level_ray, thin_pair = u1[ok], u2[ok], n1[ok], n2[ok], level_ray[ok], thin_pair[ok]
    p1 = origin + (u1 + 0.5) * vs
    p2 = origin + (u2 + 0.5) * vs
    sync_device(device)
    timings["ray_search"] = 1e3 * (time.perf_counter() - t)

    vertices = (np.asarray(grid.origin) + (verts + 0.5) * vs).astype(np.float32)
    return Contacts(p1=p1, p2=p2, u1=u1, u2=u2, n1=n1, n2=n2, vertices=vertices, faces=faces,
                    tsdf=raw, smoothed=smoothed, grid=grid, timings_ms=timings, level=level_ray,
                    thin=thin_pair)
