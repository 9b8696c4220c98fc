"""Executing one grasp in simulation, with the floating hand (VGN protocol) or the arm.

A grasp is a :class:`cpn_eval.detector.Grasp` (T_world_tcp and width). The
hand opens to min(width + ``gripper.width_margin``, ``eval.max_width``), the
opening the detector checked for collisions. The pre-grasp is
``eval.pregrasp_distance`` back along the approach; after closing, the hand
retreats ``eval.lift_height`` back along the approach, or straight up for
approaches more than ``eval.side_angle`` from vertical (VGN).

Outcome reasons: ``success``; ``collision`` (the hand at the pre-grasp
touches anything; on the way in it touches the table or the tray, or an arm
link touches anything); ``slipped`` (nothing held after the lift);
``joint_limit`` and ``timeout`` (the arm). Success (VGN): the fingers still
touch an object after the lift and stay open by more than
``eval.success_opening`` of ``eval.max_width``; with the arm the object must
also have risen by half the lift height. The held object is removed.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cpn_data.geometry import make_transform
from cpn_eval.controller import dls_velocity, limit_twist, nullspace_velocity, pose_error, reached
from cpn_eval.panda import FloatingHand, PandaArm

HAND_SPEED = 0.1  # m/s of the floating hand's straight moves (VGN)


@dataclass
class Outcome:
    success: bool
    reason: str
    held: str | None = None  # name of the object lifted (and removed)
    opening: float = 0.0  # finger opening after the lift (m)
    timing_ms: dict = field(default_factory=dict)
    detail: str = ""  # e.g. which joints were at their limit


def opening_for(grasp, cfg) -> float:
    """The opening (m) the hand takes before closing on ``grasp``."""
    return float(min(grasp.width + cfg.gripper.width_margin, cfg.eval.max_width))


def pregrasp_pose(T_world_tcp: np.ndarray, distance: float) -> np.ndarray:
    """T_world_tcp moved ``distance`` back along its approach (z) axis."""
    return T_world_tcp @ make_transform(np.eye(3), [0.0, 0.0, -distance])


def retreat_pose(T_world_tcp: np.ndarray, distance: float, side_angle_deg: float) -> np.ndarray:
    """Back along the approach, or straight up when the approach is more than side_angle from vertical."""
    approach = T_world_tcp[:3, 2]
    if np.arccos(np.clip(-approach[2], -1.0, 1.0)) > np.deg2rad(side_angle_deg):
        T = np.array(T_world_tcp, dtype=np.float64)
        T[2, 3] += distance
        return T
    return pregrasp_pose(T_world_tcp, distance)


def _static_ids(world) -> set[int]:
    return {b.uid for b in world.static}


def _held_object(world, touched: list[int]):
    objects = [world.body_by_uid(u) for u in touched]
    objects = [b for b in objects if b is not None and not b.static]
    return objects[0] if objects else None


def _close(world, fingers, cfg) -> None:
    fingers.command(0.0)
    world.step(max(1, int(round(cfg.eval.close_time / world.time_step))))


def execute_hand(world, grasp, cfg) -> Outcome:
    """The VGN protocol with a floating Panda hand; removes the held object on success."""
    e = cfg.eval
    t0 = time.perf_counter()
    T_grasp = grasp.pose
    hand = FloatingHand(world, pregrasp_pose(T_grasp, e.pregrasp_distance), opening_for(grasp, cfg), e)
    try:
        world.step()
        if hand.touching():
            return Outcome(False, "collision", timing_ms={"execute": 1e3 * (time.perf_counter() - t0)})
        static = _static_ids(world)
        hand.move_line(T_grasp, HAND_SPEED, stop_on_contact=lambda: bool(hand.touching()))
        if static & set(hand.touching()):
            return Outcome(False, "collision", timing_ms={"execute": 1e3 * (time.perf_counter() - t0)})
        _close(world, hand.fingers, cfg)
        hand.move_line(retreat_pose(T_grasp, e.lift_height, e.side_angle), HAND_SPEED)
        opening = hand.fingers.opening()
        held = _held_object(world, hand.touching())
        ok = bool(held is not None and opening > e.success_opening * e.max_width)
        name = held.name if ok else None
        if ok:
            world.remove(held)
        return Outcome(ok, "success" if ok else "slipped", name, opening,
                       {"execute": 1e3 * (time.perf_counter() - t0)})
    finally:
        hand.remove()


# ---------------------------------------------------------------------- the arm


class ArmMotion:
    """Moves the arm's TCP to targets with the velocity law of :mod:`cpn_eval.controller`.

    Each control period (1 / ``eval.control_rate`` s) computes the joint
    velocities and steps the simulation; ``on_period`` (optional) runs after
    each period (the closed loop renders and plans there).
    """

    def __init__(self, world, arm: PandaArm, cfg, on_period=None):
        self.world, self.arm, self.cfg, self.e = world, arm, cfg, cfg.eval
        self.sub = max(1, int(round(1.0 / (self.e.control_rate * world.time_step))))
        self.period = self.sub * world.time_step
        self.on_period = on_period
        self.clock = 0.0  # simulated seconds of motion
        self.limited: list[int] = []  # joints at their limit when a move ended with joint_limit
        self.touched = ""  # what touched what when a move ended with a collision

    def velocity_towards(self, T_target: np.ndarray) -> np.ndarray:
        """Eq. 1, plus a null-space pull of the joints towards the middle of their range."""
        twist = limit_twist(self.e.gain * pose_error(T_target, self.arm.tcp_pose()), self.e.max_speed,
                            self.e.max_angular_speed)
        J = self.arm.jacobian()
        dq = dls_velocity(J, twist, self.e.damping)
        if self.e.nullspace_gain > 0:
            q = self.arm.q()
            centre = 0.5 * (self.arm.lower + self.arm.upper)
            dq = dq + nullspace_velocity(J, self.e.nullspace_gain * (centre - q) / (self.arm.upper - self.arm.lower))
        return dq

    def period_step(self, T_target: np.ndarray) -> str | None:
        """One control period towards T_target; returns a failure reason (joint_limit) or None."""
        dq = self.velocity_towards(T_target)
        self.limited = self.arm.at_joint_limit(dq, self.e.joint_margin)
        if self.limited:
            self.arm.set_joint_velocities(np.zeros(7))
            return "joint_limit"
        self.arm.set_joint_velocities(dq)
        self.world.step(self.sub)
        self.clock += self.period
        if self.on_period is not None:
            self.on_period(self)
        return None

    def contact_reason(self, objects_allowed: bool) -> str | None:
        """'collision' when an arm link touches anything, or the hand touches the table or tray
        (or an object, unless ``objects_allowed``)."""
        arm, palm, fingers = self.arm.touching()
        hand = palm | fingers
        if arm or hand & _static_ids(self.world) or (hand and not objects_allowed):
            name = {u: (b.name if (b := self.world.body_by_uid(u)) else str(u)) for u in arm | hand}
            self.touched = ", ".join(f"{part} on {name[u]}" for part, ids in
                                     (("arm", arm), ("palm", palm), ("fingers", fingers)) for u in sorted(ids))
            return "collision"
        return None

    def failure_detail(self, reason: str) -> str:
        """Which joints (1-based) were at their limit, or what touched what."""
        if reason == "joint_limit":
            return f"joints {[j + 1 for j in self.limited]}"
        return self.touched if reason == "collision" else ""

    def move_to(self, T_target, objects_allowed: bool = False, check_contacts: bool = True,
                timeout: float | None = None, goal: np.ndarray | None = None) -> str | None:
        """Servo to ``T_target`` (4, 4) or a callable giving the current target (then ``goal`` is
        the pose that ends the move); None when reached, else the reason (joint_limit,
        collision, timeout)."""
        target = T_target if callable(T_target) else (lambda: T_target)
        timeout = self.e.move_timeout if timeout is None else timeout
        start = self.clock
        while True:
            T = target()
            end = T if goal is None else goal
            if reached(end, self.arm.tcp_pose(), self.e.tolerance, np.deg2rad(self.e.angle_tolerance)):
                self.arm.set_joint_velocities(np.zeros(7))
                return None
            if self.clock - start > timeout:
                self.arm.set_joint_velocities(np.zeros(7))
                return "timeout"
            reason = self.period_step(T)
            if reason is None and check_contacts:
                reason = self.contact_reason(objects_allowed)
            if reason is not None:
                self.arm.set_joint_velocities(np.zeros(7))
                return reason

    def line_to(self, T_target: np.ndarray, speed: float, objects_allowed: bool, check_contacts: bool = True):
        """Straight-line move of the TCP at ``speed`` (m/s): the target slides from here to T_target."""
        start = self.arm.tcp_pose()[:3, 3]
        goal = np.asarray(T_target, dtype=np.float64)
        length = float(np.linalg.norm(goal[:3, 3] - start))
        t0 = self.clock

        def target():
            s = min(1.0, (self.clock - t0) * speed / max(length, 1e-9))
            T = goal.copy()
            T[:3, 3] = start + s * (goal[:3, 3] - start)
            return T

        return self.move_to(target, objects_allowed, check_contacts, timeout=self.e.move_timeout + length / speed,
                            goal=goal)

    def hold(self, seconds: float) -> None:
        self.arm.set_joint_velocities(np.zeros(7))
        n = max(1, int(round(seconds / self.period)))
        for _ in range(n):
            self.world.step(self.sub)
            self.clock += self.period


def grasp_with_arm(motion: ArmMotion, grasp, cfg, to_pregrasp: bool = True) -> Outcome:
    """Pre-grasp (when ``to_pregrasp``), straight approach, close, lift; removes the held object on success.

    The hand follows ``grasp.pose`` in the jaw order given: the caller picks it
    (:func:`cpn_eval.reach.first_reachable`, or :func:`cpn_eval.reach.nearer_order`).
    """
    e, world, arm = cfg.eval, motion.world, motion.arm
    t0 = time.perf_counter()
    T_grasp = grasp.pose

    def done(ok, reason, held=None, opening=0.0, phase=""):
        detail = motion.failure_detail(reason)
        detail = f"{phase}: {detail}" if phase and detail else detail
        return Outcome(ok, reason, held, opening, {"execute": 1e3 * (time.perf_counter() - t0)}, detail)

    arm.fingers.command(opening_for(grasp, cfg))
    if to_pregrasp:
        reason = motion.move_to(pregrasp_pose(T_grasp, e.pregrasp_distance))
        if reason is not None:
            return done(False, reason, phase="pre-grasp")
    reason = motion.line_to(T_grasp, HAND_SPEED, objects_allowed=True)
    if reason == "timeout":  # blocked by an object on the way in: close where the hand is (VGN)
        reason = None
    if reason is not None:
        return done(False, reason, phase="grasp")
    _close(world, arm.fingers, cfg)
    touched = _held_object(world, sorted(arm.touching()[2]))
    z0 = touched.centre_of_mass()[2] if touched is not None else 0.0
    reason = motion.line_to(retreat_pose(T_grasp, e.lift_height, e.side_angle), HAND_SPEED, objects_allowed=True,
                            check_contacts=False)
    if reason == "joint_limit":
        return done(False, reason, phase="lift")
    motion.hold(0.2)
    opening = arm.fingers.opening()
    held = _held_object(world, sorted(arm.touching()[2]))
    ok = bool(held is not None and opening > e.success_opening * e.max_width
          and (touched is None or held is not touched or held.centre_of_mass()[2] - z0 > 0.5 * e.lift_height))
    name = held.name if ok else None
    if ok:
        world.remove(held)
    arm.fingers.command(e.max_width)
    return done(ok, "success" if ok else "slipped", name, opening)
