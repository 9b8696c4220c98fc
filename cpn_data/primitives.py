"""The built-in ``primitives`` object set, generated in code with manifold3d.

191 objects in the spirit of the paper's primitive set: spheres, cubes, boxes,
ellipsoids, cylinders, strips and thin strips, and building blocks (unions and
differences of boxes, cylinders and prisms: L, T and cross shapes, arches,
tubes, channels, wedges, steps, cones). Sizes are in metres and chosen so that
most objects fit the 0.08 m gripper in some direction while some do not (too
wide everywhere, or too flat to leave room for the fingers).

Generation is deterministic: a name always maps to the same mesh. Each object
rests in its own frame centred on its bounding box.
"""
from __future__ import annotations

import itertools
from functools import lru_cache

import manifold3d as mf
import numpy as np

SEGMENTS = 48  # circular segments of round shapes (before subdivision)
MM = 0.001


def _cyl(h, r, r_top=None) -> mf.Manifold:
    return mf.Manifold.cylinder(h, r, r if r_top is None else r_top, SEGMENTS, True)


def _box(x, y, z) -> mf.Manifold:
    return mf.Manifold.cube((x, y, z), True)


def _prism(points_xz, depth) -> mf.Manifold:
    """Extrude a polygon in the x-z plane by ``depth`` along y (centred)."""
    cs = mf.CrossSection([np.asarray(points_xz, dtype=np.float64)])
    solid = mf.Manifold.extrude(cs, depth)  # polygon in x-y, extruded along z
    return solid.translate((0, 0, -depth / 2)).rotate((90, 0, 0))


def sphere(d):
    return mf.Manifold.sphere(d / 2, SEGMENTS)


def ellipsoid(dx, dy, dz):
    return mf.Manifold.sphere(0.5, SEGMENTS).scale((dx, dy, dz))


def l_shape(a, b, t):
    """Two bars of length a and b and section t x t meeting at a right angle."""
    return _box(a, t, t).translate((a / 2, 0, 0)) + _box(t, b, t).translate((t / 2, b / 2, 0))


def t_shape(a, b, t):
    return _box(a, t, t) + _box(t, b, t).translate((0, -b / 2, 0))


def cross(a, t):
    return _box(a, t, t) + _box(t, a, t)


def arch(w, h, d, r):
    """A block w x d x h with a half-cylinder hole of radius r cut from below."""
    hole = _cyl(d * 1.5, r).rotate((90, 0, 0)).translate((0, 0, -h / 2))
    return _box(w, d, h) - hole


def tube(d_out, d_in, h):
    return _cyl(h, d_out / 2) - _cyl(h * 1.5, d_in / 2)


def holed_box(x, y, z, d):
    return _box(x, y, z) - _cyl(z * 1.5, d / 2)


def channel(w, h, d, wall):
    """A U-channel: a box w x d x h minus a slot, walls of thickness ``wall``."""
    slot = _box(w - 2 * wall, d * 1.5, h).translate((0, 0, wall))
    return _box(w, d, h) - slot


def wedge(base, height, depth):
    return _prism([(-base / 2, 0), (base / 2, 0), (-base / 2, height)], depth)


def tri_prism(side, depth):
    h = side * np.sqrt(3) / 2
    return _prism([(-side / 2, 0), (side / 2, 0), (0, h)], depth)


def steps(n, step, depth):
    solid = None
    for k in range(n):
        block = _box(step, depth, step * (k + 1)).translate((k * step, 0, step * (k + 1) / 2))
        solid = block if solid is None else solid + block
    return solid


def cone(d_low, d_high, h):
    return _cyl(h, d_low / 2, d_high / 2)


def half_cylinder(d, length):
    return _cyl(length, d / 2).rotate((90, 0, 0)).trim_by_plane((0, 0, 1), 0.0)


def mushroom(d_cap, h_cap, d_stem, h_stem):
    return _cyl(h_cap, d_cap / 2).translate((0, 0, h_stem / 2)) + _cyl(h_stem, d_stem / 2)


def polygon_prism(d, h, sides):
    return mf.Manifold.cylinder(h, d / 2, d / 2, sides, True)


def pyramid(base, h):
    pts = np.array([[-base / 2, -base / 2, 0], [base / 2, -base / 2, 0], [base / 2, base / 2, 0],
                    [-base / 2, base / 2, 0], [0, 0, h]])
    return mf.Manifold.hull_points(pts)


def _mm(*v) -> str:
    return "x".join(f"{round(x / MM):03d}" for x in v)


def _catalogue() -> dict[str, tuple]:
    """name -> (builder, args). Sizes in metres."""
    cat: dict[str, tuple] = {}
    for d in np.arange(20, 101, 5) * MM:  # 17 spheres, 0.085 m and up are too wide
        cat[f"sphere_{_mm(d)}"] = (sphere, (d,))
    for s in np.arange(20, 101, 10) * MM:  # 9 cubes
        cat[f"cube_{_mm(s)}"] = (_box, (s, s, s))
    sizes = np.array([20, 40, 60, 80, 100]) * MM
    for a, b, c in itertools.combinations_with_replacement(sizes, 3):  # 30 boxes
        if not a == b == c:
            cat[f"box_{_mm(a, b, c)}"] = (_box, (a, b, c))
    for a, b, c in itertools.combinations_with_replacement(np.array([30, 50, 70, 90]) * MM, 3):  # 16 ellipsoids
        if not a == b == c:
            cat[f"ellipsoid_{_mm(a, b, c)}"] = (ellipsoid, (a, b, c))
    for d, h in itertools.product(np.array([20, 30, 40, 50, 60, 85]) * MM, np.array([30, 60, 100, 140]) * MM):
        cat[f"cylinder_{_mm(d, h)}"] = (_cyl, (h, d / 2))  # 24 cylinders
    for t, w, l in itertools.product(np.array([8, 12]) * MM, np.array([30, 50]) * MM,
                                     np.array([80, 120, 160]) * MM):
        cat[f"strip_{_mm(l, w, t)}"] = (_box, (l, w, t))  # 12 strips
    for t, w, l in itertools.product(np.array([3, 5]) * MM, np.array([20, 40]) * MM, np.array([100, 150]) * MM):
        cat[f"thinstrip_{_mm(l, w, t)}"] = (_box, (l, w, t))  # 8 thin strips
    blocks = [
        ("lshape", l_shape, [(0.08, 0.06, 0.02), (0.10, 0.05, 0.025), (0.06, 0.06, 0.03), (0.12, 0.08, 0.02),
                             (0.07, 0.04, 0.015), (0.09, 0.09, 0.035)]),
        ("tshape", t_shape, [(0.08, 0.06, 0.02), (0.10, 0.08, 0.025), (0.06, 0.05, 0.03), (0.12, 0.06, 0.02),
                             (0.07, 0.07, 0.015), (0.09, 0.05, 0.035)]),
        ("cross", cross, [(0.08, 0.02), (0.10, 0.025), (0.06, 0.03), (0.12, 0.02)]),
        ("arch", arch, [(0.08, 0.05, 0.03, 0.02), (0.10, 0.06, 0.04, 0.03), (0.06, 0.04, 0.03, 0.015),
                        (0.12, 0.05, 0.025, 0.04), (0.07, 0.07, 0.05, 0.025), (0.09, 0.04, 0.02, 0.03)]),
        ("triprism", tri_prism, [(0.03, 0.06), (0.04, 0.10), (0.05, 0.05), (0.06, 0.12), (0.07, 0.04),
                                 (0.035, 0.14), (0.045, 0.08), (0.09, 0.06)]),
        ("tube", tube, [(0.04, 0.03, 0.06), (0.05, 0.035, 0.10), (0.06, 0.05, 0.04), (0.07, 0.05, 0.08),
                        (0.03, 0.018, 0.12), (0.09, 0.075, 0.05)]),
        ("holedbox", holed_box, [(0.06, 0.06, 0.03, 0.03), (0.08, 0.05, 0.04, 0.025), (0.05, 0.05, 0.05, 0.02),
                                 (0.10, 0.04, 0.03, 0.02)]),
        ("mushroom", mushroom, [(0.06, 0.015, 0.025, 0.05), (0.08, 0.02, 0.03, 0.06), (0.05, 0.02, 0.02, 0.04),
                                (0.10, 0.02, 0.04, 0.05)]),
        ("steps", steps, [(2, 0.03, 0.04), (3, 0.025, 0.05), (2, 0.04, 0.03), (3, 0.02, 0.06)]),
        ("halfcyl", half_cylinder, [(0.05, 0.08), (0.07, 0.06), (0.09, 0.10), (0.04, 0.12)]),
        ("hexprism", polygon_prism, [(0.04, 0.06, 6), (0.06, 0.04, 6), (0.05, 0.10, 6), (0.09, 0.05, 6)]),
        ("octprism", polygon_prism, [(0.045, 0.07, 8), (0.065, 0.05, 8), (0.035, 0.12, 8)]),
        ("cone", cone, [(0.06, 0.02, 0.06), (0.05, 0.01, 0.08), (0.08, 0.04, 0.05), (0.04, 0.03, 0.10),
                        (0.07, 0.001, 0.07), (0.03, 0.05, 0.06)]),
        ("channel", channel, [(0.06, 0.04, 0.05, 0.008), (0.08, 0.05, 0.04, 0.01), (0.05, 0.03, 0.08, 0.006),
                              (0.10, 0.04, 0.06, 0.012), (0.07, 0.06, 0.03, 0.01), (0.04, 0.04, 0.10, 0.008)]),
        ("wedge", wedge, [(0.06, 0.04, 0.05), (0.08, 0.03, 0.04)]),
        ("pyramid", pyramid, [(0.05, 0.05), (0.07, 0.04)]),
    ]
    for prefix, fn, params in blocks:
        for k, args in enumerate(params):
            cat[f"block_{prefix}_{k:02d}"] = (fn, tuple(args))
    return cat


@lru_cache(maxsize=1)
def primitive_names() -> tuple[str, ...]:
    return tuple(_catalogue())


def primitive_manifold(name: str) -> mf.Manifold:
    """The manifold of primitive ``name``, centred on its bounding box (metres)."""
    cat = _catalogue()
    if name not in cat:
        raise KeyError(name)
    fn, args = cat[name]
    solid = fn(*args)
    bb = np.asarray(solid.bounding_box()).reshape(2, 3)
    return solid.translate(tuple(-(bb[0] + bb[1]) / 2))


def primitive_mesh(name: str):
    """Primitive ``name`` as a watertight trimesh (metres, centred)."""
    import trimesh

    m = primitive_manifold(name).to_mesh()
    return trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3].astype(np.float64),
                           np.asarray(m.tri_verts, dtype=np.int64), process=True)
