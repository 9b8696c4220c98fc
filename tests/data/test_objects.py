"""Object sets."""
import numpy as np
import pytest

from cpn_data.config import Config
from cpn_data.errors import InputError
from cpn_data.objects import load_object_mesh, resolve_objects
from cpn_data.primitives import primitive_mesh, primitive_names
from tests import meshes

CFG = Config()


def test_primitive_set_is_deterministic_and_watertight():
    names = primitive_names()
    assert len(names) == 191 and len(set(names)) == 191
    fits = 0
    for n in names:
        m = primitive_mesh(n)
        assert m.is_watertight and m.volume > 0, n
        fits += m.extents.min() <= 0.08
    assert 0.8 * len(names) < fits < len(names)  # most fit the gripper, some are too wide everywhere
    a, b = primitive_mesh("block_arch_01"), primitive_mesh("block_arch_01")
    np.testing.assert_array_equal(a.vertices, b.vertices)


def test_procedural_split():
    train = resolve_objects(CFG, "procedural-train")
    test = resolve_objects(CFG, "procedural-test")
    assert len(train) == 900 and len(test) == 100
    assert train[0].name == "procedural_000" and test[0].name == "procedural_900"
    mesh = load_object_mesh(test[0])
    assert 0.01 < mesh.extents.max() < 0.12  # URDF scale 0.015 times procedural_scale


def test_folder_errors(tmp_path):
    with pytest.raises(InputError, match="not a built-in set"):
        resolve_objects(CFG, str(tmp_path / "nope"))
    with pytest.raises(InputError, match="no .urdf"):
        resolve_objects(CFG, str(tmp_path))
    meshes.write_urdf(tmp_path / "x.urdf", "missing.obj", 1.0)
    spec = resolve_objects(CFG, str(tmp_path))[0]
    with pytest.raises(InputError, match="not found"):
        load_object_mesh(spec)
