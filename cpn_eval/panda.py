"""The Franka Panda in PyBullet: the arm (``panda.urdf`` of pybullet_data) and a floating hand.

Both are driven through cpn's TCP (DESIGN.md section 3): the ``panda_hand``
link frame moved ``HAND_DEPTH`` along its z axis (approach), y the closing
axis. ``T_hand_tcp`` is that constant offset. PyBullet's ids stay inside the
classes. The fingers are two prismatic joints (0 to 0.04 m each); the opening
is their sum. Physics settings (README "cpn eval-clutter"): finger pads get
``eval.finger_friction``; the fingers close under position control with
``eval.finger_force`` newtons each.
"""
from __future__ import annotations

import functools
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from cpn_data.bullet import pybullet
from cpn_data.geometry import invert_transform, make_transform, matrix_to_quat, quat_to_matrix
from cpn_data.gripper import HAND_DEPTH, MAX_WIDTH, PANDA_DIR, panda_urdf, pybullet_data_path

ARM_JOINTS = tuple(range(7))  # panda_joint1..7
HAND_LINK = 8  # panda_hand (panda.urdf)
ARM_FINGERS = (9, 10)  # panda_finger_joint1, 2
# A standard Panda configuration with the hand pointing down (Franka's "ready" pose), rad.
READY = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
T_HAND_TCP = make_transform(np.eye(3), [0.0, 0.0, HAND_DEPTH])
T_TCP_HAND = invert_transform(T_HAND_TCP)
HAND_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger")


def _pose(pos, quat) -> np.ndarray:
    return make_transform(quat_to_matrix(np.asarray(quat, dtype=np.float64)), np.asarray(pos, dtype=np.float64))


class _Fingers:
    """Finger joints of a Panda body: open, close, read the opening."""

    def __init__(self, client: int, uid: int, joints, friction: float, force: float, speed: float):
        self.client, self.uid, self.joints = client, uid, tuple(joints)
        self.force, self.speed = force, speed
        for j in self.joints:
            pybullet.changeDynamics(uid, j, lateralFriction=friction, physicsClientId=client)

    def set_opening(self, opening: float) -> None:
        """Place the fingers at ``opening`` (m) at once and hold them there."""
        for j in self.joints:
            pybullet.resetJointState(self.uid, j, 0.5 * opening, physicsClientId=self.client)
        self.command(opening)

    def command(self, opening: float) -> None:
        """Drive the fingers towards ``opening`` (m) under position control."""
        for j in self.joints:
            pybullet.setJointMotorControl2(self.uid, j, pybullet.POSITION_CONTROL, targetPosition=0.5 * opening,
                                           force=self.force, maxVelocity=self.speed, physicsClientId=self.client)

    def opening(self) -> float:
        """Current opening (m): the sum of the two finger joints."""
        return float(sum(pybullet.getJointState(self.uid, j, physicsClientId=self.client)[0] for j in self.joints))


class PandaArm:
    """The 7-joint Panda arm with its hand, fixed base at ``T_world_base`` (4, 4).

    ``q()`` are the 7 arm joints (rad); the Jacobian is taken at the TCP with
    all nine movable joints, and its arm columns are returned.
    """

    def __init__(self, world, T_world_base: np.ndarray, ecfg):
        self.world, self.client = world, world.client
        self.uid = world.add_urdf("panda", robot_urdf(hand_only=False), T_world_base, fixed=True)
        info = [pybullet.getJointInfo(self.uid, j, physicsClientId=self.client) for j in ARM_JOINTS]
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])
        self.max_force = np.array([i[10] for i in info])
        self.fingers = _Fingers(self.client, self.uid, ARM_FINGERS, ecfg.finger_friction, ecfg.finger_force,
                                ecfg.finger_speed)
        state = pybullet.getLinkState(self.uid, HAND_LINK, physicsClientId=self.client)
        T_link_com = _pose(state[2], state[3])
        self._tcp_in_com = (invert_transform(T_link_com) @ T_HAND_TCP)[:3, 3]  # calculateJacobian's frame
        self.set_q(READY)

    # ------------------------------------------------------------------ state
    def q(self) -> np.ndarray:
        """(7,) arm joint positions (rad)."""
        return np.array([s[0] for s in pybullet.getJointStates(self.uid, ARM_JOINTS, physicsClientId=self.client)])

    def set_q(self, q) -> None:
        """Teleport the arm to joint positions ``q`` (7,) and hold them (zero velocity)."""
        for j, v in zip(ARM_JOINTS, q):
            pybullet.resetJointState(self.uid, j, float(v), 0.0, physicsClientId=self.client)
        self.set_joint_velocities(np.zeros(7))

    def tcp_pose(self) -> np.ndarray:
        """(4, 4) T_world_tcp."""
        s = pybullet.getLinkState(self.uid, HAND_LINK, computeForwardKinematics=True, physicsClientId=self.client)
        return _pose(s[4], s[5]) @ T_HAND_TCP

    def jacobian(self) -> np.ndarray:
        """(6, 7) TCP Jacobian (linear rows first, world frame) at the current joints."""
        q_all = [s[0] for s in pybullet.getJointStates(self.uid, ARM_JOINTS + ARM_FINGERS,
                                                       physicsClientId=self.client)]
        zeros = [0.0] * len(q_all)
        lin, ang = pybullet.calculateJacobian(self.uid, HAND_LINK, self._tcp_in_com.tolist(), q_all, zeros, zeros,
                                              physicsClientId=self.client)
        return np.vstack([np.asarray(lin)[:, :7], np.asarray(ang)[:, :7]])

    def set_joint_velocities(self, dq: np.ndarray) -> None:
        """Velocity control of the 7 arm joints (rad/s), with the joints' rated torques."""
        pybullet.setJointMotorControlArray(self.uid, ARM_JOINTS, pybullet.VELOCITY_CONTROL,
                                           targetVelocities=[float(v) for v in dq], forces=self.max_force.tolist(),
                                           physicsClientId=self.client)

    def at_joint_limit(self, dq: np.ndarray, margin: float) -> list[int]:
        """Joints (0-based) within ``margin`` (rad) of a limit that ``dq`` pushes further (empty: none)."""
        q = self.q()
        return [int(j) for j in np.flatnonzero(((q < self.lower + margin) & (dq < 0)) |
                                               ((q > self.upper - margin) & (dq > 0)))]

    def solve_ik(self, T_world_tcp: np.ndarray, damping: float = 1e-4, iterations: int = 300,
                 tolerance: float = 1e-4) -> bool:
        """Teleport the arm to a configuration whose TCP is at ``T_world_tcp`` (kinematics only).

        Damped least squares from the current joints, clipped to the limits; True when
        reached within ``tolerance`` (m, rad).
        """
        from cpn_eval.controller import dls_velocity, pose_error

        for _ in range(iterations):
            e = pose_error(T_world_tcp, self.tcp_pose())
            if np.linalg.norm(e) < tolerance:
                return True
            q = np.clip(self.q() + dls_velocity(self.jacobian(), e, damping), self.lower, self.upper)
            for j, v in zip(ARM_JOINTS, q):
                pybullet.resetJointState(self.uid, j, float(v), physicsClientId=self.client)
        self.set_joint_velocities(np.zeros(7))
        return bool(np.linalg.norm(pose_error(T_world_tcp, self.tcp_pose())) < tolerance)

    def touching(self) -> tuple[set[int], set[int], set[int]]:
        """Ids of the bodies in contact with (the arm links 0-7, the palm, the fingers)."""
        arm, palm, fingers = set(), set(), set()
        for link, other, _ in self.world.contacts(self.uid):
            if other != self.uid:
                (fingers if link in ARM_FINGERS else palm if link == HAND_LINK else arm).add(other)
        return arm, palm, fingers


@functools.lru_cache(maxsize=2)
def robot_urdf(hand_only: bool) -> Path:
    """A copy of pybullet's ``panda.urdf`` without visual shapes, written once per process.

    hand_only: just the hand and finger links (base link ``panda_hand``), for the
    floating hand. Mesh paths point into pybullet_data. Without visual shapes the
    cameras see the scene and not the robot (PyBullet's software renderer spends
    seconds a frame on the arm's detailed meshes; a real system masks the robot
    out of its depth images).
    """
    root = ET.parse(panda_urdf()).getroot()
    mesh_dir = pybullet_data_path() / PANDA_DIR
    robot = ET.Element("robot", name="panda_hand" if hand_only else root.get("name", "panda"))
    for link in root.findall("link"):
        if hand_only and link.get("name") not in HAND_LINKS:
            continue
        for visual in link.findall("visual"):
            link.remove(visual)
        for mesh in link.iter("mesh"):
            mesh.set("filename", str(mesh_dir / mesh.get("filename").replace("package://", "")))
        robot.append(link)
    for joint in root.findall("joint"):
        if not hand_only or joint.find("child").get("link") in HAND_LINKS[1:]:
            robot.append(joint)
    path = Path(tempfile.mkdtemp(prefix="cpn_panda_")) / ("panda_hand.urdf" if hand_only else "panda.urdf")
    ET.ElementTree(robot).write(path)
    return path


class FloatingHand:
    """A Panda hand without arm, moved by a fixed constraint (the VGN protocol's gripper).

    T_world_tcp: (4, 4) start pose; opening: finger opening (m).
    """

    def __init__(self, world, T_world_tcp: np.ndarray, opening: float, ecfg):
        self.world, self.client, self.ecfg = world, world.client, ecfg
        T_world_hand = np.asarray(T_world_tcp) @ T_TCP_HAND
        self.uid = world.add_urdf("hand", robot_urdf(hand_only=True), T_world_hand, fixed=False)
        dyn = pybullet.getDynamicsInfo(self.uid, -1, physicsClientId=self.client)
        self.T_hand_com = _pose(dyn[3], dyn[4])  # the base's inertial frame, which PyBullet moves
        self.fingers = _Fingers(self.client, self.uid, (0, 1), ecfg.finger_friction, ecfg.finger_force,
                                ecfg.finger_speed)
        T_world_com = T_world_hand @ self.T_hand_com
        self.cid = pybullet.createConstraint(self.uid, -1, -1, -1, pybullet.JOINT_FIXED, [0, 0, 0],
                                             parentFramePosition=[0, 0, 0],
                                             childFramePosition=T_world_com[:3, 3].tolist(),
                                             childFrameOrientation=matrix_to_quat(T_world_com[:3, :3]).tolist(),
                                             physicsClientId=self.client)
        self.reset(T_world_tcp, opening)

    def tcp_pose(self) -> np.ndarray:
        pos, quat = pybullet.getBasePositionAndOrientation(self.uid, physicsClientId=self.client)
        return _pose(pos, quat) @ invert_transform(self.T_hand_com) @ T_HAND_TCP

    def reset(self, T_world_tcp: np.ndarray, opening: float) -> None:
        """Teleport to ``T_world_tcp`` with the fingers at ``opening`` (nothing is stepped)."""
        T_world_com = np.asarray(T_world_tcp) @ T_TCP_HAND @ self.T_hand_com
        pybullet.resetBasePositionAndOrientation(self.uid, T_world_com[:3, 3], matrix_to_quat(T_world_com[:3, :3]),
                                                 physicsClientId=self.client)
        self._hold(T_world_com)
        self.fingers.set_opening(min(opening, MAX_WIDTH))

    def _hold(self, T_world_com: np.ndarray) -> None:
        pybullet.changeConstraint(self.cid, T_world_com[:3, 3].tolist(), matrix_to_quat(T_world_com[:3, :3]).tolist(),
                                  maxForce=self.ecfg.hand_force, physicsClientId=self.client)

    def move_line(self, T_target_tcp: np.ndarray, speed: float = 0.1, stop_on_contact=None) -> bool:
        """Move the TCP in a straight line to ``T_target_tcp`` (orientation as the target's).

        Steps of ``eval.hand_step`` metres at ``speed`` m/s. stop_on_contact: optional
        callable returning True to stop early. Returns False when it stopped early.
        """
        start = self.tcp_pose()[:3, 3]
        goal = np.asarray(T_target_tcp, dtype=np.float64)
        n = max(1, int(np.linalg.norm(goal[:3, 3] - start) / self.ecfg.hand_step))
        sub = max(1, int(round(self.ecfg.hand_step / speed / self.world.time_step)))
        for i in range(1, n + 1):
            T = goal.copy()
            T[:3, 3] = start + (goal[:3, 3] - start) * i / n
            self._hold(T @ T_TCP_HAND @ self.T_hand_com)
            self.world.step(sub)
            if stop_on_contact is not None and stop_on_contact():
                return False
        return True

    def touching(self) -> list[int]:
        """Ids of the bodies the hand touches."""
        return sorted({other for _, other, _ in self.world.contacts(self.uid) if other != self.uid})

    def remove(self) -> None:
        pybullet.removeConstraint(self.cid, physicsClientId=self.client)
        pybullet.removeBody(self.uid, physicsClientId=self.client)
        self.world.robots.pop("hand", None)
