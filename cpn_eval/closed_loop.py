"""The closed loop of the paper (appendix, "Control logic"): a wrist camera, re-planning while moving.

An attempt starts at the home pose (:func:`cpn_eval.clutter.home_pose`) with an
empty TSDF. Every control period the arm follows Eq. 1
(:class:`cpn_eval.grasping.ArmMotion`); wrist-camera frames are fused at
``eval.render_rate`` and the detector re-plans at ``eval.plan_rate`` on the
latest TSDF. Until a first grasp is found the TCP circles the home pose
(``eval.search_radius``) so the camera sees the scene from several sides; a
full circle without any grasp ends the attempt (``no_grasp``). While the TCP
is above ``eval.min_height`` the position target
is the pre-grasp of the latest best grasp and the orientation target keeps
the camera's optical axis on the centre of the workspace floor (so every
frame adds views of the scene). Below that height the target becomes the
full pre-grasp pose of the current best grasp, planning stops, and the grasp
is executed as in open loop: straight approach with r = 0, close, lift.
The grasp followed is the best one the arm can reach clear of the table and
the tray with no joint at its limit, in the jaw order that passed
(:mod:`cpn_eval.reach`); a plan with none counts as one without grasps.

The wrist camera sits at ``eval.camera_offset`` in the hand frame with its
optical axis along the approach (a RealSense on the hand in the paper);
depth nearer than ``eval.camera_min_depth`` is dropped, since the fingers are
in its view. Kinect noise is applied to each frame when the job asks for it.
"""
from __future__ import annotations

import time

import numpy as np

from cpn_data import camera, noise
from cpn_data.geometry import invert_transform, make_transform, normalize
from cpn_data.tsdf import TSDFVolume
from cpn_eval import clutter_scene
from cpn_eval.controller import pointing_rotation
from cpn_eval.grasping import ArmMotion, Outcome, grasp_with_arm, pregrasp_pose
from cpn_eval.panda import T_TCP_HAND
from cpn_eval.reach import first_reachable
from cpn_eval.volume import Volume

# Camera axes in the hand frame (OpenCV: x right, y down, z forward = the hand's approach axis).
R_HAND_CAM = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
FIRST_PLAN_FRAMES = 2  # frames fused before the first detector call
NO_GRASP_AFTER = 3  # detector calls without a grasp (and a full search circle) before an attempt ends as no_grasp


def wrist_camera(ecfg) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3), T_tcp_cam (4, 4)) of the wrist camera."""
    K = camera.intrinsics_from_fov(ecfg.camera_width, ecfg.camera_height, ecfg.camera_fov)
    return K, T_TCP_HAND @ make_transform(R_HAND_CAM, ecfg.camera_offset)


class _Loop:
    """State of one closed-loop attempt: the TSDF, the latest plan, and what happens each period."""

    def __init__(self, job, world, arm, detector, rng):
        from cpn_eval.clutter import detect, home_pose

        self.job, self.cfg, self.e = job, job.cfg, job.cfg.eval
        self.world, self.arm, self.detector, self.rng, self._detect = world, arm, detector, rng, detect
        self.fusion = TSDFVolume.from_config(self.cfg.tsdf)
        self.K, self.T_tcp_cam = wrist_camera(self.e)
        self.centre = clutter_scene.grid_centre(self.cfg)
        self.home = home_pose(self.cfg)
        self.best, self.result, self.planning = None, None, True
        self.frames = self.plans = self.empty_plans = self.unreachable = 0
        self.next_render = self.next_plan = 0.0
        self.ms = {"observe": 0.0, "detect": 0.0, "reach": 0.0}

    def on_period(self, motion: ArmMotion) -> None:
        if motion.clock >= self.next_render:
            self.next_render += 1.0 / self.e.render_rate
            self.render()
        if self.planning and self.frames >= FIRST_PLAN_FRAMES and motion.clock >= self.next_plan:
            self.next_plan = motion.clock + 1.0 / self.e.plan_rate
            self.plan()

    def render(self) -> None:
        t = time.perf_counter()
        T_cam_world = invert_transform(self.arm.tcp_pose() @ self.T_tcp_cam)
        _, depth, _ = camera.render(self.world.client, self.K, T_cam_world, self.e.camera_width,
                                    self.e.camera_height, self.cfg.scene.near, self.cfg.scene.far)
        if self.job.noise:
            depth = noise.kinect_noise(depth, self.K, self.rng)
        depth[depth < self.e.camera_min_depth] = 0.0
        self.fusion.integrate(depth, self.K, T_cam_world)
        self.frames += 1
        self.ms["observe"] += 1e3 * (time.perf_counter() - t)

    def plan(self) -> None:
        self.result = self._detect(self.detector, Volume.from_tsdf(self.fusion), self.world)
        self.ms["detect"] += self.result.timings_ms["total"]
        self.plans += 1
        t = time.perf_counter()
        index, taken, unreachable = first_reachable(self.arm, self.world, self.result.grasps, self.e)
        self.ms["reach"] += 1e3 * (time.perf_counter() - t)
        self.unreachable += len(unreachable)
        if index is not None:
            self.best = taken
        else:
            self.empty_plans += 1

    def timing(self, **extra) -> dict:
        return dict(self.ms, frames=self.frames, plans=self.plans, unreachable=self.unreachable, **extra)

    def observe_target(self, clock: float) -> np.ndarray:
        """Position: the best pre-grasp (before any grasp, a circle of radius ``eval.search_radius``
        around home, at the speed limit); orientation: the camera on the workspace floor centre."""
        T_tcp = self.arm.tcp_pose()
        if self.best is None:
            r = min(self.e.search_radius, self.e.max_speed * clock)  # out to the circle, then around it
            phi = max(0.0, clock * self.e.max_speed - self.e.search_radius) / max(self.e.search_radius, 1e-9)
            p = self.home[:3, 3] + r * np.array([-np.cos(phi), np.sin(phi), 0.0])
        else:
            p = pregrasp_pose(self.best.pose, self.e.pregrasp_distance)[:3, 3]
        T_cam = T_tcp @ self.T_tcp_cam
        R_cam = pointing_rotation(normalize(self.centre - T_cam[:3, 3]), T_cam[:3, 0])
        return make_transform(R_cam @ self.T_tcp_cam[:3, :3].T, p)


def closed_loop_attempt(job, world, arm, detector, rng) -> tuple:
    """One closed-loop attempt from the home pose: (grasp or None, Outcome, last Detection, timing_ms)."""
    e = job.cfg.eval
    loop = _Loop(job, world, arm, detector, rng)
    motion = ArmMotion(world, arm, job.cfg, loop.on_period)
    loop.on_period(motion)  # the first frame, at the home pose
    while True:
        searched = motion.clock * e.max_speed > e.search_radius * (1.0 + 2.0 * np.pi)  # one full circle
        if loop.best is None and searched and loop.empty_plans >= NO_GRASP_AFTER:
            return None, Outcome(False, "no_grasp"), loop.result, loop.timing()
        if motion.clock > e.attempt_timeout:
            return loop.best, Outcome(False, "timeout"), loop.result, loop.timing()
        if loop.best is not None and arm.tcp_pose()[2, 3] < e.min_height:
            break
        target = loop.observe_target(motion.clock)
        reason = motion.period_step(target) or motion.contact_reason(objects_allowed=False)
        if reason is not None:
            detail = motion.failure_detail(reason)
            detail = f"observe: {detail}" if detail else detail
            return loop.best, Outcome(False, reason, detail=detail), loop.result, loop.timing()
        if loop.best is not None and np.linalg.norm(target[:3, 3] - arm.tcp_pose()[:3, 3]) < 0.01:
            break  # at the pre-grasp position while still above min_height (a tall object)
    loop.planning = False
    motion.on_period = None  # committed: no more frames or plans
    grasp = loop.best
    outcome = grasp_with_arm(motion, grasp, job.cfg, to_pregrasp=True)
    timing = loop.timing(sim_seconds=round(motion.clock, 2))
    return grasp, outcome, loop.result, timing
