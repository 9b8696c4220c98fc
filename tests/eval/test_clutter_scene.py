"""The clutter benchmark's object shapes: what eval-clutter simulates is the mesh as label-meshes repairs it."""
import numpy as np
import trimesh

from cpn_data.config import load_config, override
from cpn_data.objects import resolve_objects
from cpn_eval.clutter_scene import _shape
from tests.meshes import split_bar, write_obj

EXTENTS = (0.05, 0.03, 0.03)  # each half of the bar, m


def _area(shape) -> float:
    return float(trimesh.Trimesh(shape.vertices, shape.faces, process=False).area)


def test_simulated_shape_is_the_union_of_touching_parts(tmp_path):
    # A bar of two boxes 3 um apart (as pybullet's procedural objects are built): with the default merge gap the
    # simulated mesh is their union, with its outer faces only; with objects.merge_gap = 0 it keeps both faces
    # of the split, as labels made with gap 0 do.
    write_obj(split_bar(EXTENTS, 3e-6), tmp_path / "bar.obj")
    x, y, z = EXTENTS
    outer = 2 * (2 * x * y + 2 * x * z + y * z)  # the 10 x 3 x 3 cm bar
    inner = 2 * y * z  # the two faces where the halves meet
    cfg = load_config()
    assert cfg.objects.merge_gap > 0
    (spec,) = resolve_objects(cfg, str(tmp_path))
    joined, _ = _shape(cfg, spec, str(tmp_path / "cache"))
    split, _ = _shape(override(cfg, **{"objects.merge_gap": 0.0}), spec, str(tmp_path / "cache"))
    assert abs(_area(joined) - outer) < 0.01 * outer
    assert abs(_area(split) - (outer + inner)) < 0.01 * outer
    # one solid of the bar's volume either way, and its mass from that volume
    assert np.isclose(joined.mass, cfg.scene.density * 2 * x * y * z, rtol=0.02)
