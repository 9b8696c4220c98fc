"""World/Body wrapper, tray, settling, packed placement and cached convex decompositions."""
import numpy as np
import pybullet
import pytest
import trimesh

from cpn_data import collision
from cpn_data.collision import collision_file, convex_parts, num_parts
from cpn_data.errors import InputError
from cpn_data.geometry import make_transform, random_rotation
from cpn_data.simulation import ObjectShape, Tray, World, drop_objects, place_packed


def _shape(mesh: trimesh.Trimesh, name: str, folder, mass: float = 0.1) -> ObjectShape:
    path = collision_file(name, mesh.vertices, mesh.faces, [folder])
    com = np.asarray(mesh.center_mass)
    return ObjectShape(name, np.asarray(mesh.vertices), np.asarray(mesh.faces), path, mass, com,
                       float(np.linalg.norm(mesh.vertices - com, axis=1).max()))


def _channel() -> trimesh.Trimesh:
    """A U-shaped channel 8 x 6 x 5 cm: floor 1 cm thick, two 1 cm walls, a 6 cm wide slot."""
    floor = trimesh.creation.box([0.08, 0.06, 0.01], transform=make_transform(np.eye(3), [0, 0, 0.005]))
    left = trimesh.creation.box([0.01, 0.06, 0.05], transform=make_transform(np.eye(3), [-0.035, 0, 0.025]))
    right = trimesh.creation.box([0.01, 0.06, 0.05], transform=make_transform(np.eye(3), [0.035, 0, 0.025]))
    return trimesh.boolean.union([floor, left, right], engine="manifold")


def test_tray_walls_rise_from_the_floor_edges_and_lean_out():
    tray = Tray(centre=(0.192, 0.192), size=0.384, depth=0.1, wall_angle=60.0, thickness=0.01)
    walls = tray.walls()
    assert len(walls) == 4
    T, half = walls[0]  # the -y wall
    normal, up = T[:3, 1], T[:3, 2]
    inner_bottom = T[:3, 3] + normal * half[1] - up * half[2]
    inner_top = T[:3, 3] + normal * half[1] + up * half[2]
    np.testing.assert_allclose(inner_bottom[1:], [0.0, 0.0], atol=1e-9)  # floor edge y = 0 at z = 0
    np.testing.assert_allclose(inner_top[1:], [-0.1 / np.tan(np.deg2rad(60)), 0.1], atol=1e-9)
    assert normal[1] > 0 and normal[2] > 0  # faces into the tray, upwards
    for T, _ in walls:  # every inner normal points towards the centre
        assert np.dot(T[:3, 1][:2], np.array(tray.centre) - T[:3, 3][:2]) > 0


def test_body_pose_round_trip_with_offset_centre_of_mass(tmp_path):
    mesh = trimesh.creation.box([0.1, 0.04, 0.02])
    mesh.apply_translation([0.03, 0.0, 0.0])  # object origin away from the centre of mass
    with World() as world:
        body = _shape(mesh, "box", tmp_path).add_to(world, np.eye(4), 0.5)
        T = make_transform(random_rotation(np.random.default_rng(1)), [0.1, 0.2, 0.3])
        body.set_pose(T)
        np.testing.assert_allclose(body.pose(), T, atol=1e-6)
        np.testing.assert_allclose(body.centre_of_mass(), T[:3, :3] @ [0.03, 0, 0] + T[:3, 3], atol=1e-6)


def test_dropped_box_settles_at_rest_on_the_table(tmp_path):
    mesh = trimesh.creation.box([0.05, 0.04, 0.03])
    with World() as world:
        world.add_table()
        body = _shape(mesh, "box", tmp_path).add_to(world, make_transform(random_rotation(np.random.default_rng(0)),
                                                                          [0, 0, 0.15]), 0.5)
        result = world.settle(timeout=4.0, speed=0.005, angular_speed=0.05, explode_speed=10.0)
        assert result.at_rest and not result.exploded
        lin, ang = world.speeds()
        assert lin.max() < 0.005 and ang.max() < 0.05
        z = (mesh.vertices @ body.pose()[:3, :3].T + body.pose()[:3, 3])[:, 2]
        assert abs(z.min()) < 0.003  # resting on the table top z = 0
        assert min(abs(z.max() - h) for h in (0.03, 0.04, 0.05)) < 0.003  # on one of its faces


def test_escape_and_explosion_are_detected(tmp_path):
    mesh = trimesh.creation.box([0.03, 0.03, 0.03])
    with World() as world:
        world.add_table()
        shape = _shape(mesh, "cube", tmp_path)
        stays = shape.add_to(world, make_transform(np.eye(3), [0.0, 0.0, 0.016]), 0.5)
        leaves = shape.add_to(world, make_transform(np.eye(3), [0.3, 0.0, 0.05]), 0.5)
        leaves.set_velocity([3.0, 0.0, 0.0])
        world.step(60)
        assert world.outside([-0.2, -0.2, -0.05], [0.2, 0.2, 0.3]) == [leaves]
        world.remove(leaves)
        assert world.bodies == [stays]
        stays.set_velocity([0.0, 0.0, 50.0])
        assert world.settle(1.0, 0.01, 0.1, explode_speed=10.0).exploded


@pytest.mark.parametrize("push, slides", [(0.25, False), (0.35, True)])
def test_contact_friction_is_the_product_of_the_two_bodies(push, slides):
    """PyBullet grips at friction a * b (configs/stress.toml relies on it: its pads' 0.3 on the procedural
    objects' 1.0 give 0.3): a 1 kg box of friction 0.6 on a table of 0.5 (0.3 together), pushed sideways by
    0.25 or 0.35 of its weight for 1 s; the smaller, the mean or the larger of the two would hold at 0.35."""
    with World() as world:
        world.add_table(friction=0.5)
        box = world.add_box("box", make_transform(np.eye(3), [0, 0, 0.05]), [0.05] * 3, mass=1.0, friction=0.6)
        for _ in range(240):
            pybullet.applyExternalForce(box.uid, -1, [push * 9.81, 0, 0], [0, 0, 0.05], pybullet.WORLD_FRAME,
                                        physicsClientId=world.client)
            world.step()
        moved = box.pose()[0, 3]
    assert (moved > 0.05) if slides else (abs(moved) < 1e-3)


def test_convex_object_is_its_hull_and_concave_one_is_split(tmp_path):
    box = trimesh.creation.box([0.05, 0.04, 0.03])
    assert len(convex_parts(box.vertices, box.faces)) == 1
    channel = _channel()
    parts = convex_parts(channel.vertices, channel.faces, resolution=50000)
    assert len(parts) >= 3
    assert all(p.is_convex for p in parts)
    hull_volume = channel.convex_hull.volume
    assert sum(p.volume for p in parts) < 0.8 * hull_volume  # the slot stays open
    assert sum(p.volume for p in parts) > 0.9 * channel.volume


def test_collision_file_is_cached_and_rebuilt_for_other_geometry(tmp_path, monkeypatch):
    channel = _channel()
    path = collision_file("channel", channel.vertices, channel.faces, [tmp_path], resolution=50000)
    assert path == tmp_path / "channel.collision.obj" and num_parts(path) >= 3
    calls = []
    monkeypatch.setattr(collision, "convex_parts", lambda *a, **k: calls.append(1) or [trimesh.creation.box()])
    assert collision_file("channel", channel.vertices, channel.faces, [tmp_path], resolution=50000) == path
    assert calls == []  # cached: nothing recomputed
    box = trimesh.creation.box([0.05, 0.04, 0.03])
    collision_file("channel", box.vertices, box.faces, [tmp_path])
    assert calls == [1]  # other geometry under the same name: rebuilt
    assert not list(tmp_path.glob("*.tmp*"))


def test_ball_falls_into_the_slot_of_a_dynamic_concave_object(tmp_path):
    """A hull-only channel would hold the ball on its top (z ~ 0.06); the decomposition lets it in."""
    with World() as world:
        world.add_table()
        channel = _shape(_channel(), "channel", tmp_path, mass=0.3)
        channel.add_to(world, np.eye(4), 0.5)
        ball = _shape(trimesh.creation.icosphere(subdivisions=2, radius=0.01), "ball", tmp_path, mass=0.01)
        b = ball.add_to(world, make_transform(np.eye(3), [0.0, 0.0, 0.12]), 0.5)
        world.settle(3.0, 0.005, 0.1, 10.0)
        assert b.centre_of_mass()[2] < 0.035  # inside the slot: floor top 0.01 + radius 0.01 (+ tolerance)


def test_packed_objects_stand_upright_without_contact_and_drops_do_not_overlap(tmp_path):
    rng = np.random.default_rng(3)
    tray = Tray(centre=(0.192, 0.192))
    shapes = [_shape(trimesh.creation.cylinder(radius=0.02, height=0.06 + 0.01 * k), f"cyl{k}", tmp_path)
              for k in range(6)]
    with World() as world:
        world.add_tray(tray)
        world.add_table()
        bodies, left_out = place_packed(world, shapes, rng, tray.centre, 0.5 * tray.size, tries=20, friction=0.5)
        assert len(bodies) + len(left_out) == 6 and len(bodies) >= 5
        for i, a in enumerate(bodies):
            np.testing.assert_allclose(a.pose()[:3, 2], [0, 0, 1], atol=1e-6)  # upright
            assert not any(world.in_contact(a, b) for b in bodies[i + 1:])
    with World() as world:
        world.add_tray(tray)
        world.add_table()
        bodies = drop_objects(world, shapes, rng, tray.centre, 0.1, gap=0.02, interval=0.0, friction=0.5)
        for i, a in enumerate(bodies):  # each one starts above the others: no contact at the start
            assert not any(world.in_contact(a, b) for b in bodies[i + 1:])


def test_decomposition_method_errors_are_clear():
    channel = _channel()
    with pytest.raises(InputError, match="vhacd or coacd"):
        convex_parts(channel.vertices, channel.faces, method="hull")
    try:
        import coacd  # noqa: F401
    except ImportError:
        with pytest.raises(InputError, match="pip install coacd"):
            convex_parts(channel.vertices, channel.faces, method="coacd")


def test_importing_the_simulation_prints_nothing():
    import subprocess
    import sys

    # pybullet's own build-time banner on stderr would come before a command's one error line
    res = subprocess.run([sys.executable, "-c", "import cpn_data.simulation, cpn_eval.reach"], capture_output=True,
                         text=True, check=True)
    assert res.stderr == "" and res.stdout == ""
