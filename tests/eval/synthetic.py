"""Fixture factory: analytic TSDFs of primitives on a table, sampled at voxel centres.

The signed distance of the union of the table half-space (z < 0) and the
shapes, divided by the truncation and clipped to [-1, 1], at every voxel
centre. ``view="all"`` is a scene seen from every side (only the inside of
things is unknown, -1 by the clip); ``view="top"`` is a scene seen from above
only: below the first point in each column that lies deeper than the
truncation inside something, everything is unobserved (-1), as a camera over
the table would leave it. Used by tests/eval and bench/bench_detect.py.
"""
from __future__ import annotations

import numpy as np

from cpn_data.grid import Grid
from cpn_eval.volume import Volume


def box_sd(points: np.ndarray, centre, size, yaw: float = 0.0) -> np.ndarray:
    """Signed distance (m) of (..., 3) points to a box of full ``size`` (3,) at ``centre``, turned by yaw about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    q = np.abs((points - np.asarray(centre)) @ R) - 0.5 * np.asarray(size)  # box frame
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return outside + np.minimum(q.max(axis=-1), 0.0)


def sphere_sd(points: np.ndarray, centre, radius: float) -> np.ndarray:
    return np.linalg.norm(points - np.asarray(centre), axis=-1) - radius


def cylinder_sd(points: np.ndarray, centre, radius: float, height: float) -> np.ndarray:
    """Upright cylinder (axis z) of ``radius`` and full ``height`` at ``centre``."""
    p = points - np.asarray(centre)
    d = np.stack([np.linalg.norm(p[..., :2], axis=-1) - radius, np.abs(p[..., 2]) - height / 2], axis=-1)
    return np.minimum(d.max(axis=-1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=-1)


def lying_cylinder_sd(points: np.ndarray, centre, radius: float, length: float, yaw: float = 0.0) -> np.ndarray:
    """Cylinder lying down: axis horizontal, turned by yaw from x; full ``length``."""
    c, s = np.cos(yaw), np.sin(yaw)
    p = points - np.asarray(centre)
    along = p[..., 0] * c + p[..., 1] * s
    across = np.stack([-p[..., 0] * s + p[..., 1] * c, p[..., 2]], axis=-1)
    d = np.stack([np.linalg.norm(across, axis=-1) - radius, np.abs(along) - length / 2], axis=-1)
    return np.minimum(d.max(axis=-1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=-1)


def ring_sd(points: np.ndarray, centre, outer: float, inner: float, height: float) -> np.ndarray:
    """Upright ring (a roll of tape lying flat): radii ``outer`` > ``inner``, full ``height``."""
    p = points - np.asarray(centre)
    r = np.linalg.norm(p[..., :2], axis=-1)
    d = np.stack([np.abs(r - 0.5 * (outer + inner)) - 0.5 * (outer - inner), np.abs(p[..., 2]) - height / 2], axis=-1)
    return np.minimum(d.max(axis=-1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=-1)


class Shape:
    """A signed-distance function with a bounding sphere (centre, bound), so it is only evaluated near itself."""

    def __init__(self, sd, centre, bound: float, kind: str = "", **params):
        self.sd, self.centre, self.bound, self.kind, self.params = sd, np.asarray(centre, float), bound, kind, params

    def __call__(self, points):
        return self.sd(points)


def box(centre, size, yaw: float = 0.0) -> Shape:
    return Shape(lambda p: box_sd(p, centre, size, yaw), centre, 0.5 * float(np.linalg.norm(size)), "box",
                 size=list(size), yaw=yaw)


def sphere(centre, radius: float) -> Shape:
    return Shape(lambda p: sphere_sd(p, centre, radius), centre, radius, "sphere", radius=radius)


def cylinder(centre, radius: float, height: float) -> Shape:
    return Shape(lambda p: cylinder_sd(p, centre, radius, height), centre, float(np.hypot(radius, height / 2)),
                 "cylinder", radius=radius, height=height)


def lying_cylinder(centre, radius: float, length: float, yaw: float = 0.0) -> Shape:
    return Shape(lambda p: lying_cylinder_sd(p, centre, radius, length, yaw), centre,
                 float(np.hypot(radius, length / 2)), "lying_cylinder", radius=radius, length=length, yaw=yaw)


def ring(centre, outer: float, inner: float, height: float) -> Shape:
    return Shape(lambda p: ring_sd(p, centre, outer, inner, height), centre, float(np.hypot(outer, height / 2)),
                 "ring", outer=outer, inner=inner, height=height)


def grid_for(shape=(128, 128, 96), voxel_size=0.003, origin=(0.0, 0.0, -0.012)) -> Grid:
    return Grid(tuple(float(v) for v in origin), tuple(int(n) for n in shape), float(voxel_size))


def tsdf_volume(shapes, grid: Grid, truncation: float = 0.005, view: str = "all", table: bool = True) -> Volume:
    """Volume of the union of ``shapes`` and the table top z = 0.

    shapes: :class:`Shape` (evaluated within its bounding sphere plus the
    truncation only; further away the TSDF is +1 anyway) or any callable
    (..., 3) world points -> signed distance (evaluated everywhere).
    """
    points = grid.centres()
    sd = points[..., 2].copy() if table else np.full(grid.shape, np.inf)
    for shape in shapes:
        if isinstance(shape, Shape):
            r = shape.bound + truncation + grid.voxel_size
            lo = np.clip(np.floor(grid.world_to_voxel(shape.centre - r)).astype(int), 0, np.asarray(grid.shape))
            hi = np.clip(np.ceil(grid.world_to_voxel(shape.centre + r)).astype(int) + 1, 0, np.asarray(grid.shape))
            box_idx = tuple(slice(a, b) for a, b in zip(lo, hi))
            sd[box_idx] = np.minimum(sd[box_idx], shape(points[box_idx]))
        else:
            sd = np.minimum(sd, shape(points))
    tsdf = np.clip(sd / truncation, -1.0, 1.0)
    if view == "top":
        deep = sd < -truncation
        hidden = np.flip(np.logical_or.accumulate(np.flip(deep, axis=2), axis=2), axis=2)
        tsdf[hidden] = -1.0
    elif view != "all":
        raise ValueError(f"view must be 'all' or 'top', got {view!r}")
    return Volume(tsdf.astype(np.float32), grid, truncation)


def cube_on_table(size: float, grid: Grid | None = None, centre_xy=(0.192, 0.192), yaw: float = 0.0,
                  view: str = "all") -> Volume:
    """A cube of edge ``size`` (m) resting on the table."""
    grid = grid or grid_for()
    return tsdf_volume([box((centre_xy[0], centre_xy[1], size / 2), (size, size, size), yaw)], grid, view=view)


def random_scene(num_objects: int, rng: np.random.Generator, grid: Grid | None = None,
                 view: str = "top", spread: float = 0.6) -> tuple[Volume, list]:
    """Boxes, upright cylinders and spheres of 3-7 cm resting on the table (they may overlap).

    Object centres are uniform over the middle ``spread`` of the grid's x and
    y extent. Returns the volume and the list of :class:`Shape`.
    """
    grid = grid or grid_for()
    size = np.asarray(grid.shape[:2]) * grid.voxel_size
    lo = np.asarray(grid.origin[:2]) + 0.5 * (1 - spread) * size
    hi = lo + spread * size
    shapes = []
    for _ in range(num_objects):
        x, y = rng.uniform(lo, hi)
        kind = rng.choice(["box", "cylinder", "sphere"])
        if kind == "box":
            dims = rng.uniform(0.03, 0.07, size=3)
            shapes.append(box((x, y, dims[2] / 2), dims, rng.uniform(0, np.pi)))
        elif kind == "cylinder":
            r, h = rng.uniform(0.015, 0.035), rng.uniform(0.03, 0.08)
            shapes.append(cylinder((x, y, h / 2), r, h))
        else:
            r = rng.uniform(0.015, 0.035)
            shapes.append(sphere((x, y, r), r))
    return tsdf_volume(shapes, grid, view=view), shapes
