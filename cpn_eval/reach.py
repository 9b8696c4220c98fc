"""Whether the arm can take a grasp: a kinematic look ahead of its links at the pre-grasp, the grasp and the lift.

The detector checks the hand against the TSDF and the known obstacles; it
knows nothing of the arm behind the hand. With the arm, most failed attempts
were arm links (wrist, forearm) striking a tray wall or the table on low side
grasps (docs/clutter_log.md, after "Fuller piles"). For each grasp the arm might follow,
:func:`reach_check` moves the joints to the pre-grasp, then to the grasp,
then to the lift, from the arm's current joints, with the controller's own
law (damped least squares plus the null-space pull to mid-range, as Newton
steps of at most MAX_STEP per joint, so that they follow the controller's
path), and asks PyBullet whether a link of the arm or the palm then lies
within ``eval.reach_clearance`` of a static body (the table, the tray's
walls: what a real robot knows of its cell; objects are the TSDF's job).
A pose it cannot reach fails, and so does a path on which a joint comes
within ``eval.joint_margin`` of its limit, where the controller would stop
the attempt (``joint_limit``). The fingers are left out: the detector checks
them at their actual opening.

A parallel-jaw grasp can be taken in two jaw orders, turned by pi about the
approach (:meth:`cpn_eval.detector.Grasp.turned`). The look ahead tries the
one nearer the hand's orientation first and the other when the first fails,
and :func:`first_reachable` returns the grasp in the order that passed: the
wrist's last joint turns only 5.9 rad, so the nearer turn can run it into
its limit where the other turn is free.

The check borrows the simulated arm: joints are teleported and then put back
exactly (positions and velocities) and nothing is stepped: the check itself
leaves no trace in the simulation.
"""
from __future__ import annotations

import numpy as np

from cpn_data.bullet import pybullet
from cpn_eval.controller import dls_velocity, flip_closer, nullspace_velocity, pose_error
from cpn_eval.grasping import pregrasp_pose, retreat_pose
from cpn_eval.panda import ARM_JOINTS, HAND_LINK, PandaArm

CHECKED_LINKS = frozenset(range(HAND_LINK + 1))  # panda_link1..7, link8 (flange), panda_hand
IK_ITERATIONS = 200
IK_TOLERANCE = 1e-3  # m and rad of the pose error
MAX_STEP = 0.2  # rad: the most one Newton step moves a joint


def solve_ik(arm: PandaArm, T_world_tcp: np.ndarray, damping: float, nullspace_gain: float,
             margin: float = 0.0) -> str | None:
    """Teleport the arm's joints towards ``T_world_tcp`` (4, 4); None when reached within IK_TOLERANCE.

    Newton steps of the controller's law, dq = DLS(J, error) plus the null-space
    pull of the joints towards the middle of their range, scaled down to at most
    MAX_STEP rad per joint, so the look ahead follows about the path the
    controller would take (:meth:`PandaArm.solve_ik`, which places the home
    pose, has no null-space pull). Else the reason: 'joint <j> at its limit'
    (1-based) for a step that would take joint j within ``margin`` (rad) of a
    limit, or 'out of reach' when IK_ITERATIONS steps do not get there.
    """
    centre, span = 0.5 * (arm.lower + arm.upper), arm.upper - arm.lower
    lower, upper = arm.lower + margin, arm.upper - margin
    for _ in range(IK_ITERATIONS):
        e = pose_error(T_world_tcp, arm.tcp_pose())
        if np.linalg.norm(e[:3]) < IK_TOLERANCE and np.linalg.norm(e[3:]) < IK_TOLERANCE:
            return None
        J = arm.jacobian()
        q = arm.q()
        dq = dls_velocity(J, e, damping) + nullspace_velocity(J, nullspace_gain * (centre - q) / span)
        dq *= min(1.0, MAX_STEP / max(float(np.abs(dq).max()), 1e-12))
        blocked = np.flatnonzero(((q + dq < lower) & (dq < 0)) | ((q + dq > upper) & (dq > 0)))
        if blocked.size:
            return f"joint {int(blocked[0]) + 1} at its limit"
        for j, v in zip(ARM_JOINTS, q + dq):
            pybullet.resetJointState(arm.uid, j, float(v), physicsClientId=arm.client)
    return "out of reach"


def _static_clash(arm: PandaArm, world, clearance: float) -> str | None:
    """'link <i> on <body>' for the first checked link within ``clearance`` (m) of a static body, else None."""
    for body in world.static:
        for p in pybullet.getClosestPoints(arm.uid, body.uid, clearance, physicsClientId=arm.client):
            if p[3] in CHECKED_LINKS:
                return f"link {p[3]} on {body.name}"
    return None


def _path_check(arm: PandaArm, world, T_grasp: np.ndarray, ecfg) -> str | None:
    """Why the arm cannot take the grasp pose ``T_grasp`` (4, 4) from its current joints (None: it can)."""
    poses = (("pre-grasp", pregrasp_pose(T_grasp, ecfg.pregrasp_distance)), ("grasp", T_grasp),
             ("lift", retreat_pose(T_grasp, ecfg.lift_height, ecfg.side_angle)))
    for name, T in poses:
        why = solve_ik(arm, T, ecfg.damping, ecfg.nullspace_gain, ecfg.joint_margin)
        if why is None and name != "lift":  # the lift carries the object up, away from the cell
            why = _static_clash(arm, world, ecfg.reach_clearance)
        if why is not None:
            return f"{name} {why}" if why == "out of reach" else f"{name}: {why}"
    return None


def nearer_order(grasp, R_current: np.ndarray):
    """``grasp`` or ``grasp.turned()``, whichever is the smaller rotation from R_current (3, 3)."""
    T = grasp.pose
    return grasp if np.array_equal(flip_closer(T, R_current), T) else grasp.turned()


def _restore(arm: PandaArm, states) -> None:
    for j, s in zip(ARM_JOINTS, states):
        pybullet.resetJointState(arm.uid, j, s[0], s[1], physicsClientId=arm.client)


def arm_grasp(arm: PandaArm, world, grasp, ecfg) -> tuple:
    """(``grasp`` in the jaw order the arm can take it from its current joints, None) or (None, why not).

    The order nearer the hand's orientation is tried first; the reason given is
    that order's, e.g. 'pre-grasp out of reach', 'grasp: joint 7 at its limit'
    or 'grasp: link 6 on table'. The arm's joint positions and velocities are
    restored before returning.
    """
    states = pybullet.getJointStates(arm.uid, ARM_JOINTS, physicsClientId=arm.client)
    near = nearer_order(grasp, arm.tcp_pose()[:3, :3])
    first_why = None
    for g in (near, near.turned()):
        try:
            why = _path_check(arm, world, g.pose, ecfg)
        finally:
            _restore(arm, states)  # each order starts from the current joints, and the arm ends there
        if why is None:
            return g, None
        first_why = first_why or why
    return None, first_why


def reach_check(arm: PandaArm, world, grasp, ecfg) -> str | None:
    """Why the arm cannot take ``grasp`` in either jaw order from its current joints (None: it can).

    See :func:`arm_grasp`; the joints are left as they were.
    """
    return arm_grasp(arm, world, grasp, ecfg)[1]


def first_reachable(arm: PandaArm, world, grasps: list, ecfg) -> tuple:
    """(index of the first of ``grasps`` the arm can take or None, that grasp in the jaw order it
    takes it or None, the reasons of those before it).

    At most ``ecfg.reach_candidates`` grasps are checked, best first; with
    ``ecfg.reach_check`` off the first grasp is taken unchecked, in the jaw
    order nearer the hand's orientation.
    """
    if not grasps:
        return None, None, []
    if not ecfg.reach_check:
        return 0, nearer_order(grasps[0], arm.tcp_pose()[:3, :3]), []
    reasons = []
    for i, g in enumerate(grasps[:ecfg.reach_candidates]):
        taken, why = arm_grasp(arm, world, g, ecfg)
        if why is None:
            return i, taken, reasons
        reasons.append(why)
    return None, None, reasons
