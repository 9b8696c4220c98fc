"""Grasp execution in simulation: a 0.04 m cube alone, with the floating hand (VGN) and the arm."""
import dataclasses
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from cpn_data.config import load_config, override
from cpn_data.geometry import make_transform, matrix_to_quat
from cpn_data.gripper import panda_urdf
from cpn_data.objects import resolve_objects
from cpn_eval import clutter, clutter_scene, grasping
from cpn_eval.closed_loop import closed_loop_attempt
from cpn_eval.detector import Grasp
from tests.meshes import box, write_obj

CUBE = 0.04


def _cfg(robot: str):
    # packed: the cube stands upright; scale 1: exactly 0.04 m
    return override(load_config(), **{"eval.robot": robot, "eval.mode": "packed", "eval.packed_scale": [1.0, 1.0],
                                      "eval.pile_scale": [1.0, 1.0]})


@pytest.fixture(scope="module")
def cube_set(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cube")
    write_obj(box([CUBE] * 3), folder / "cube.obj")
    return folder


def _world(cfg, cube_set, tmp_path):
    specs = resolve_objects(cfg, str(cube_set))
    world, info = clutter_scene.build_world(cfg, specs, tmp_path / "collision", np.random.default_rng(3))
    assert info["placed"] == 1
    return world, world.bodies[0]


def _top_down(body, offset=(0.0, 0.0, 0.0), width=CUBE) -> Grasp:
    """A top-down grasp across the cube's x faces, moved by ``offset`` (world, m)."""
    R_body = body.pose()[:3, :3]
    y, z = R_body[:, 0], np.array([0.0, 0.0, -1.0])
    R = np.stack([np.cross(y, z), y, z], axis=1)
    return Grasp(body.centre_of_mass() + np.asarray(offset), matrix_to_quat(R), width, 1.0)


def _job(cfg, cube_set, tmp_path):
    return clutter.EvalJob(cfg, tuple(resolve_objects(cfg, str(cube_set))), str(tmp_path), "antipodal")


def test_hand_detects_grasps_and_lifts_the_cube(cube_set, tmp_path):
    cfg = _cfg("hand")
    world, cube = _world(cfg, cube_set, tmp_path)
    z0 = cube.centre_of_mass()[2]
    job = _job(cfg, cube_set, tmp_path)
    grasp, outcome, result, _ = clutter._attempt_hand(job, world, clutter.detector_for(job, 0), np.random.default_rng(0))
    assert grasp is not None and abs(grasp.width - CUBE) < 0.006
    assert outcome.success and outcome.reason == "success" and outcome.held == cube.name
    # fingers on the cube, not closed (the cube may turn about the closing axis as it is lifted)
    assert 0.3 * CUBE < outcome.opening < np.sqrt(2) * CUBE
    assert not world.bodies  # the held cube is removed
    assert z0 > 0.015


def test_hand_grasp_beside_the_cube_slips(cube_set, tmp_path):
    cfg = _cfg("hand")
    world, cube = _world(cfg, cube_set, tmp_path)
    R = _top_down(cube).pose[:3, :3]
    outcome = grasping.execute_hand(world, _top_down(cube, offset=0.035 * R[:, 0]), cfg)  # fingers clear of it
    assert not outcome.success and outcome.reason == "slipped"
    assert world.bodies  # the cube stays


def test_hand_grasp_into_the_table_is_a_collision(cube_set, tmp_path):
    cfg = _cfg("hand")
    world, cube = _world(cfg, cube_set, tmp_path)
    g = _top_down(cube, offset=[0.0, 0.1, 0.0])  # 0.1 m away from the cube
    g = dataclasses.replace(g, position=np.array([g.position[0], g.position[1], -0.01]))  # TCP below the table top
    outcome = grasping.execute_hand(world, g, cfg)
    assert not outcome.success and outcome.reason == "collision"


def test_arm_closed_loop_grasps_and_lifts_the_cube(cube_set, tmp_path):
    cfg = _cfg("arm")
    world, cube = _world(cfg, cube_set, tmp_path)
    job = dataclasses.replace(_job(cfg, cube_set, tmp_path), noise=False)
    arm, home = clutter.add_arm(world, cfg)
    grasp, outcome, result, timing = closed_loop_attempt(job, world, arm, clutter.detector_for(job, 0),
                                                         np.random.default_rng(0))
    assert grasp is not None and abs(grasp.width - CUBE) < 0.006
    assert outcome.reason == "success" and outcome.held == cube.name
    assert timing["frames"] >= 2 and timing["plans"] >= 1
    assert not world.bodies


def test_arm_grasps_beside_and_into_the_table_fail(cube_set, tmp_path):
    cfg = _cfg("arm")
    world, cube = _world(cfg, cube_set, tmp_path)
    arm, home = clutter.add_arm(world, cfg)
    R = _top_down(cube).pose[:3, :3]
    outcome = grasping.grasp_with_arm(grasping.ArmMotion(world, arm, cfg), _top_down(cube, 0.035 * R[:, 0]), cfg)
    assert outcome.reason == "slipped"
    arm.set_q(home)
    g = _top_down(cube, offset=[0.0, 0.1, 0.0])
    g = dataclasses.replace(g, position=np.array([g.position[0], g.position[1], -0.01]))
    outcome = grasping.grasp_with_arm(grasping.ArmMotion(world, arm, cfg), g, cfg)
    assert outcome.reason == "collision"
    assert len(world.bodies) == 1


def test_the_arm_follows_the_jaw_order_the_look_ahead_picks(cube_set, tmp_path):
    """The wrist 0.17 rad from its limit and a grasp half a radian further round: the nearer jaw order
    stops at joint 7's limit; the order :func:`first_reachable` gives turns the other way and lifts the cube."""
    from cpn_eval.reach import first_reachable
    from tests.eval.test_reach import wrist_near_its_limit

    cfg = _cfg("arm")
    world, cube = _world(cfg, cube_set, tmp_path)
    arm, home = clutter.add_arm(world, cfg)
    q, R = wrist_near_its_limit(arm, home, 0.5)
    g = Grasp(cube.centre_of_mass(), matrix_to_quat(R), CUBE, 1.0)
    outcome = grasping.grasp_with_arm(grasping.ArmMotion(world, arm, cfg), g, cfg)
    assert outcome.reason == "joint_limit" and outcome.detail == "pre-grasp: joints [7]"
    arm.set_q(q)
    index, taken, reasons = first_reachable(arm, world, [g], cfg.eval)
    assert (index, reasons) == (0, []) and not np.allclose(taken.quaternion, g.quaternion)
    outcome = grasping.grasp_with_arm(grasping.ArmMotion(world, arm, cfg), taken, cfg)
    assert outcome.reason == "success" and not world.bodies


def test_pregrasp_and_retreat_poses():
    T = make_transform(np.diag([1.0, -1.0, -1.0]), [0.1, 0.2, 0.05])  # approach straight down
    assert np.allclose(grasping.pregrasp_pose(T, 0.05)[:3, 3], [0.1, 0.2, 0.1])
    assert np.allclose(grasping.retreat_pose(T, 0.1, 60.0)[:3, 3], [0.1, 0.2, 0.15])
    side = make_transform(np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]), [0.1, 0.2, 0.05])
    assert np.allclose(grasping.retreat_pose(side, 0.1, 60.0)[:3, 3], [0.1, 0.2, 0.15])  # side grasp: lift up


def test_fingers_close_with_the_rated_effort_of_the_urdf():
    # More than the rated effort squeezes light objects out from between PyBullet's rigid pads
    # (README "Physics settings"); the default is the finger joints' limit in panda.urdf.
    root = ET.parse(panda_urdf()).getroot()
    efforts = {float(j.find("limit").get("effort")) for j in root.findall("joint")
               if j.get("name", "").startswith("panda_finger_joint")}
    assert efforts == {load_config().eval.finger_force}


def test_arm_open_loop_grasps_and_lifts_the_cube(cube_set, tmp_path):
    cfg = _cfg("arm")
    world, cube = _world(cfg, cube_set, tmp_path)
    job = dataclasses.replace(_job(cfg, cube_set, tmp_path), open_loop=True)
    arm, home = clutter.add_arm(world, cfg)
    grasp, outcome, result, timing = clutter._attempt_arm_open_loop(job, world, arm, home,
                                                                    clutter.detector_for(job, 0),
                                                                    np.random.default_rng(0))
    assert grasp is not None and abs(grasp.width - CUBE) < 0.006
    assert outcome.reason == "success" and outcome.held == cube.name
    assert np.allclose(grasp.position, result.grasps[timing["unreachable"]].position)  # the first the look ahead passed
    assert not world.bodies
