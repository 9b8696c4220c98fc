"""The arm's look ahead: which grasps it can take clear of the table and the tray, and the state left as it was."""
import dataclasses

import numpy as np
import pybullet
import pytest

from cpn_data.config import load_config, override
from cpn_data.geometry import matrix_to_quat
from cpn_data.objects import resolve_objects
from cpn_eval import clutter, clutter_scene
from cpn_eval.detector import Grasp
from cpn_eval.panda import ARM_JOINTS
from cpn_eval.reach import _path_check, arm_grasp, first_reachable, nearer_order, reach_check
from tests.meshes import box, write_obj

CUBE = 0.04


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """(cfg, world, arm, cube centre) of a 4 cm cube standing in the tray, the arm at its home pose."""
    folder = tmp_path_factory.mktemp("cube")
    write_obj(box([CUBE] * 3), folder / "cube.obj")
    cfg = override(load_config(), **{"eval.robot": "arm", "eval.mode": "packed", "eval.packed_scale": [1.0, 1.0]})
    world, info = clutter_scene.build_world(cfg, resolve_objects(cfg, str(folder)), folder / "collision",
                                            np.random.default_rng(3))
    assert info["placed"] == 1
    arm, _ = clutter.add_arm(world, cfg)
    yield cfg, world, arm, world.bodies[0].centre_of_mass()
    world.close()


def _grasp(approach, position, closing) -> Grasp:
    z = np.asarray(approach, dtype=float) / np.linalg.norm(approach)
    y = np.asarray(closing, dtype=float)
    y = (y - y.dot(z) * z) / np.linalg.norm(y - y.dot(z) * z)
    return Grasp(np.asarray(position, dtype=float), matrix_to_quat(np.stack([np.cross(y, z), y, z], axis=1)),
                 CUBE, 1.0)


def _joint_states(arm):
    return [s[:2] for s in pybullet.getJointStates(arm.uid, ARM_JOINTS, physicsClientId=arm.client)]


def test_a_top_down_grasp_is_reachable_and_the_arm_is_put_back(cell):
    cfg, world, arm, c = cell
    arm.set_joint_velocities(np.zeros(7))
    for j in ARM_JOINTS:  # a moving arm: velocities must come back too
        pybullet.resetJointState(arm.uid, j, arm.q()[j], 0.05 * (j + 1), physicsClientId=arm.client)
    before = _joint_states(arm)
    assert reach_check(arm, world, _grasp([0, 0, -1], c, [1, 0, 0]), cfg.eval) is None
    assert _joint_states(arm) == before


def test_a_low_side_grasp_puts_an_arm_link_on_the_cell(cell):
    cfg, world, arm, c = cell
    before = _joint_states(arm)
    # 78 deg from vertical, TCP 15 mm above the table, moving along +y: the wrist comes down onto the tray wall
    side = np.deg2rad(12.0)
    why = reach_check(arm, world, _grasp([0, np.cos(side), -np.sin(side)], [c[0], c[1], 0.015], [1, 0, 0]),
                      cfg.eval)
    assert why is not None and "link" in why and ("tray_wall" in why or "table" in why)
    assert _joint_states(arm) == before


def test_a_grasp_beyond_the_arm_is_out_of_reach(cell):
    cfg, world, arm, c = cell
    far = _grasp([0, 0, -1], [c[0] + 0.6, c[1], 0.02], [1, 0, 0])  # 1.15 m from the base, 0.855 m is its reach
    assert reach_check(arm, world, far, cfg.eval) == "pre-grasp out of reach"


def test_first_reachable_skips_what_the_arm_cannot_take(cell):
    cfg, world, arm, c = cell
    far = _grasp([0, 0, -1], [c[0] + 0.6, c[1], 0.02], [1, 0, 0])
    top = _grasp([0, 0, -1], c, [1, 0, 0])
    index, taken, reasons = first_reachable(arm, world, [far, far, top], cfg.eval)
    assert (index, reasons) == (2, ["pre-grasp out of reach"] * 2) and np.allclose(taken.position, top.position)
    assert first_reachable(arm, world, [far, top], dataclasses.replace(cfg.eval, reach_candidates=1)) == \
        (None, None, ["pre-grasp out of reach"])
    index, taken, reasons = first_reachable(arm, world, [far, top], dataclasses.replace(cfg.eval, reach_check=False))
    assert (index, reasons) == (0, []) and np.allclose(taken.position, far.position)
    assert first_reachable(arm, world, [], cfg.eval) == (None, None, [])


def wrist_near_its_limit(arm, home, turn: float):
    """Joints of the home pose with joint 7 at 2.8 rad (0.17 below its limit) and a top-down hand
    orientation turned ``turn`` rad further about the approach from there: (q (7,), R (3, 3))."""
    q = home.copy()
    q[6] = 2.8
    arm.set_q(q)
    R = arm.tcp_pose()[:3, :3] @ np.array([[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0],
                                            [0.0, 0.0, 1.0]])
    return q, R


def test_a_wrist_at_its_limit_takes_the_other_jaw_order(cell):
    cfg, world, arm, c = cell
    home = arm.q()
    try:
        q, R = wrist_near_its_limit(arm, home, 0.5)
        g = Grasp(np.asarray(c, dtype=float), matrix_to_quat(R), CUBE, 1.0, contacts=np.array([c - [0, 0.02, 0],
                                                                                               c + [0, 0.02, 0]]))
        assert nearer_order(g, arm.tcp_pose()[:3, :3]) is g  # a half-radian turn is the nearer of the two
        before = _joint_states(arm)
        # the nearer order needs joint 7 at 2.8 + about 0.5 rad, past its limit of 2.967
        assert _path_check(arm, world, g.pose, cfg.eval) == "pre-grasp: joint 7 at its limit"
        arm.set_q(q)
        taken, why = arm_grasp(arm, world, g, cfg.eval)
        assert why is None and _joint_states(arm) == before
        T, T_taken = g.pose, taken.pose
        assert np.allclose(T_taken[:3, 2], T[:3, 2]) and np.allclose(T_taken[:3, :2], -T[:3, :2])  # turned by pi
        assert np.allclose(taken.contacts, g.contacts[::-1]) and np.allclose(taken.position, g.position)
        # a small turn stays within the limit and keeps the nearer order
        arm.set_q(home)
        _, R = wrist_near_its_limit(arm, home, 0.1)
        g = Grasp(np.asarray(c, dtype=float), matrix_to_quat(R), CUBE, 1.0)
        taken, why = arm_grasp(arm, world, g, cfg.eval)
        assert taken is g and why is None
    finally:
        arm.set_q(home)
