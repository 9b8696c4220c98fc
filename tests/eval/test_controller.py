"""cpn_eval.controller (pure numpy) and the simulated arm it drives."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cpn_data.config import load_config, override
from cpn_data.geometry import make_transform
from cpn_data.simulation import World
from cpn_eval import controller
from cpn_eval.clutter import add_arm, arm_base, home_pose
from cpn_eval.grasping import ArmMotion


def test_rotation_vector_round_trip():
    rng = np.random.default_rng(0)
    for rv in list(rng.normal(size=(20, 3))) + [np.array([np.pi - 1e-6, 0, 0]), np.array([0, 1e-8, 0])]:
        rv = rv / max(1.0, np.linalg.norm(rv) / (np.pi - 1e-6))  # angle within [0, pi)
        R = Rotation.from_rotvec(rv).as_matrix()
        assert np.allclose(controller.rotation_vector(R), rv, atol=1e-5)


def test_pose_error_and_dls_known_answer():
    T = make_transform(np.eye(3), [0.1, 0.0, 0.0])
    Tt = make_transform(Rotation.from_rotvec([0, 0, 0.3]).as_matrix(), [0.2, -0.1, 0.05])
    assert np.allclose(controller.pose_error(Tt, T), [0.1, -0.1, 0.05, 0, 0, 0.3])
    J = np.hstack([np.eye(6), np.zeros((6, 1))])  # a 7-joint arm whose last joint moves nothing
    dq = controller.dls_velocity(J, np.arange(6.0), damping=1e-9)
    assert np.allclose(dq, [0, 1, 2, 3, 4, 5, 0], atol=1e-6)
    assert np.allclose(controller.nullspace_velocity(J, np.ones(7)), [0, 0, 0, 0, 0, 0, 1])


def test_limit_twist_keeps_direction():
    t = controller.limit_twist(np.array([3.0, 0, 4.0, 0, 0, 0.5]), max_speed=1.0, max_angular_speed=1.0)
    assert np.isclose(np.linalg.norm(t[:3]), 1.0) and np.allclose(t[:3] / 1.0, [0.6, 0, 0.8])
    assert np.isclose(t[5], 0.1)


def test_flip_closer_picks_the_nearer_jaw_order():
    R_current = np.diag([1.0, -1.0, -1.0])
    T = make_transform(np.diag([-1.0, 1.0, -1.0]), [0, 0, 0])  # the same grasp turned by pi about z
    out = controller.flip_closer(T, R_current)
    assert np.allclose(out[:3, :3], R_current)


@pytest.fixture(scope="module")
def arm_world():
    cfg = override(load_config(), **{"eval.robot": "arm"})
    world = World()
    world.add_table()
    arm, home = add_arm(world, cfg)
    yield cfg, world, arm, home
    world.close()


def test_arm_reaches_a_pose(arm_world):
    cfg, world, arm, home = arm_world
    arm.set_q(home)
    assert np.linalg.norm(arm.tcp_pose()[:3, 3] - home_pose(cfg)[:3, 3]) < 1e-3
    target = make_transform(Rotation.from_rotvec([0.3, -0.2, 0.4]).as_matrix() @ np.diag([1.0, -1.0, -1.0]),
                            home_pose(cfg)[:3, 3] + [0.08, -0.1, -0.25])
    motion = ArmMotion(world, arm, cfg)
    assert motion.move_to(target) is None
    e = controller.pose_error(target, arm.tcp_pose())
    assert np.linalg.norm(e[:3]) < 0.002 and np.degrees(np.linalg.norm(e[3:])) < 2.0
    assert motion.clock < cfg.eval.move_timeout


def test_unreachable_target_ends_with_a_reason(arm_world):
    cfg, world, arm, home = arm_world
    arm.set_q(home)
    far = make_transform(np.diag([1.0, -1.0, -1.0]), arm_base(cfg)[:3, 3] + [1.5, 0.0, 0.3])  # 1.5 m away
    motion = ArmMotion(world, arm, cfg)
    reason = motion.move_to(far, check_contacts=False)
    assert reason in ("timeout", "joint_limit")
    assert motion.clock <= cfg.eval.move_timeout + 0.1
