"""Whether the arm can take a grasp: a kinematic look ahead of its links at the pre-grasp and the grasp.

The detector checks the hand against the TSDF and the known obstacles; it
knows nothing of the arm behind the hand. With the arm, most failed attempts
were arm links (wrist, forearm) striking a tray wall or the table on low side
grasps (README "cpn eval-clutter"). For each grasp the arm might follow,
:func:`reach_check` solves the inverse kinematics of the pre-grasp and then
of the grasp, from the arm's current joints, with the controller's own law
(damped least squares plus the null-space pull to mid-range, as Newton
steps), and asks PyBullet whether a link of the arm or the palm then lies
within ``eval.reach_clearance`` of a static body (the table, the tray's
walls: what a real robot knows of its cell; objects are the TSDF's job).
A pose it cannot reach within the joint limits fails too. The fingers are
left out: the detector checks them at their actual opening.

The check borrows the simulated arm: joints are teleported and then put back
exactly (positions and velocities) and nothing is stepped: the check itself
leaves no trace in the simulation.
"""
from __future__ import annotations

import numpy as np
import pybullet

from cpn_eval.controller import dls_velocity, flip_closer, nullspace_velocity, pose_error
from cpn_eval.grasping import pregrasp_pose
from cpn_eval.panda import ARM_JOINTS, HAND_LINK, PandaArm

CHECKED_LINKS = frozenset(range(HAND_LINK + 1))  # panda_link1..7, link8 (flange), panda_hand
IK_ITERATIONS = 200
IK_TOLERANCE = 1e-3  # m and rad of the pose error


def solve_ik(arm: PandaArm, T_world_tcp: np.ndarray, damping: float, nullspace_gain: float) -> bool:
    """Teleport the arm's joints towards ``T_world_tcp`` (4, 4); True when reached within IK_TOLERANCE.

    Newton steps of the controller's law: dq = DLS(J, error) plus the null-space
    pull of the joints towards the middle of their range, clipped to the limits,
    so the look ahead ends near where the controller would take the arm
    (:meth:`PandaArm.solve_ik`, which places the home pose, has no null-space pull).
    """
    centre, span = 0.5 * (arm.lower + arm.upper), arm.upper - arm.lower
    for _ in range(IK_ITERATIONS):
        e = pose_error(T_world_tcp, arm.tcp_pose())
        if np.linalg.norm(e[:3]) < IK_TOLERANCE and np.linalg.norm(e[3:]) < IK_TOLERANCE:
            return True
        J = arm.jacobian()
        q = arm.q()
        dq = dls_velocity(J, e, damping) + nullspace_velocity(J, nullspace_gain * (centre - q) / span)
        for j, v in zip(ARM_JOINTS, np.clip(q + dq, arm.lower, arm.upper)):
            pybullet.resetJointState(arm.uid, j, float(v), physicsClientId=arm.client)
    e = pose_error(T_world_tcp, arm.tcp_pose())
    return bool(np.linalg.norm(e[:3]) < IK_TOLERANCE and np.linalg.norm(e[3:]) < IK_TOLERANCE)


def _static_clash(arm: PandaArm, world, clearance: float) -> str | None:
    """'link <i> on <body>' for the first checked link within ``clearance`` (m) of a static body, else None."""
    for body in world.static:
        for p in pybullet.getClosestPoints(arm.uid, body.uid, clearance, physicsClientId=arm.client):
            if p[3] in CHECKED_LINKS:
                return f"link {p[3]} on {body.name}"
    return None


def reach_check(arm: PandaArm, world, grasp, ecfg) -> str | None:
    """Why the arm cannot take ``grasp`` from its current joints (None: it can).

    Reasons: 'pre-grasp out of reach', 'grasp out of reach', or the link and
    body that come within ``ecfg.reach_clearance``, e.g. 'grasp: link 6 on table'.
    The arm's joint positions and velocities are restored before returning.
    """
    states = pybullet.getJointStates(arm.uid, ARM_JOINTS, physicsClientId=arm.client)
    try:
        T_grasp = flip_closer(grasp.pose, arm.tcp_pose()[:3, :3])  # the turn grasp_with_arm will take
        for name, T in (("pre-grasp", pregrasp_pose(T_grasp, ecfg.pregrasp_distance)), ("grasp", T_grasp)):
            if not solve_ik(arm, T, ecfg.damping, ecfg.nullspace_gain):
                return f"{name} out of reach"
            clash = _static_clash(arm, world, ecfg.reach_clearance)
            if clash is not None:
                return f"{name}: {clash}"
        return None
    finally:
        for j, s in zip(ARM_JOINTS, states):
            pybullet.resetJointState(arm.uid, j, s[0], s[1], physicsClientId=arm.client)


def first_reachable(arm: PandaArm, world, grasps: list, ecfg) -> tuple[int | None, list[str]]:
    """(index of the first of ``grasps`` the arm can take, or None; the reasons of those before it).

    At most ``ecfg.reach_candidates`` grasps are checked, best first; with
    ``ecfg.reach_check`` off the first grasp is taken unchecked.
    """
    if not grasps:
        return None, []
    if not ecfg.reach_check:
        return 0, []
    reasons = []
    for i, g in enumerate(grasps[:ecfg.reach_candidates]):
        why = reach_check(arm, world, g, ecfg)
        if why is None:
            return i, reasons
        reasons.append(why)
    return None, reasons
