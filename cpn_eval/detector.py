"""Grasp detection on a TSDF: contacts -> scores -> approaches and collisions -> NMS.

``GraspDetector(scorer, cfg).detect(volume)`` takes a :class:`cpn_eval.volume.Volume`
(a TSDF array and its grid) and returns ranked 7-DoF grasps with the time of
every phase. It knows nothing of the simulator, so a ROS node or any robot
program can wrap it:

1. contact sampling (:func:`cpn_eval.contacts.sample_contacts`): smoothing,
   marching cubes, ray search for the opposite contacts;
2. scoring (:mod:`cpn_eval.scorers`): ``network`` time;
3. approach selection: the best ``detect.top_fraction`` of the pairs (at least
   ``detect.min_pairs``), ``detect.approaches`` approach vectors evenly spaced
   around each grasp vector, those from below the table dropped, the hand's
   collision points counted in occupied voxels, collision-free poses kept and
   the best ``detect.pose_fraction`` (at least ``detect.min_poses``) by free
   points (then score) go on;
4. non-maximum suppression over position and orientation.

"From below the table": an approach vector whose z component exceeds
``detect.max_approach_z`` (the hand would come up from under the table top),
or a pose whose hand base (the TCP moved back by HAND_DEPTH) lies below the
table top z = 0.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from cpn_data.geometry import approach_directions, matrix_to_quat, quat_to_matrix
from cpn_data.gripper import HAND_DEPTH, MAX_WIDTH
from cpn_eval.collision import TABLE_Z, HandPoints, OccupancyLookup, count_occupied
from cpn_eval.contacts import Contacts, sample_contacts, sync_device
from cpn_eval.nms import nms
from cpn_eval.volume import Volume

PHASES = ("smoothing", "marching_cubes", "ray_search", "network", "approach_collision", "nms")


@dataclass(frozen=True)
class Grasp:
    """A 7-DoF grasp, world frame, TCP convention of DESIGN.md section 3.

    position: (3,) TCP (midway between the contacts), metres. quaternion:
    (4,) (x, y, z, w) of T_world_tcp (z = approach, y = closing axis p1 -> p2).
    width: |p2 - p1| (m); the hand opens to width + ``detect.width_margin``
    (at most MAX_WIDTH) before closing. score: the scorer's score in [0, 1].
    free_points: hand collision points in free space.
    """

    position: np.ndarray
    quaternion: np.ndarray
    width: float
    score: float
    free_points: int = 0

    @property
    def pose(self) -> np.ndarray:
        """(4, 4) T_world_tcp."""
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(self.quaternion)
        T[:3, 3] = self.position
        return T

    @property
    def approach(self) -> np.ndarray:
        """(3,) unit approach vector (the TCP z axis), world frame."""
        return quat_to_matrix(self.quaternion)[:, 2]

    def to_dict(self) -> dict:
        """The grasps-JSON entry of DESIGN.md section 4."""
        return {"position": [float(v) for v in self.position], "quaternion": [float(v) for v in self.quaternion],
                "width": float(self.width), "score": float(self.score)}

    @classmethod
    def from_dict(cls, d: dict) -> "Grasp":
        return cls(np.asarray(d["position"], dtype=np.float64), np.asarray(d["quaternion"], dtype=np.float64),
                   float(d["width"]), float(d["score"]))


class Detection(NamedTuple):
    """The result of :meth:`GraspDetector.detect`.

    grasps: list of :class:`Grasp`, best first; timings_ms: each of PHASES
    and ``total`` (milliseconds); contacts: the sampled pairs; counts: pairs,
    top_pairs (scored best, to approach selection), poses (approaches above
    the table, collision-checked), free_poses (within ``max_occupied``),
    kept_poses (to NMS), grasps.
    """

    grasps: list
    timings_ms: dict
    contacts: Contacts
    counts: dict


def _count(fraction: float, minimum: int, n: int) -> int:
    """How many of n items a 'top fraction, at least minimum' rule keeps."""
    return min(n, max(int(minimum), int(math.ceil(fraction * n))))


class GraspDetector:
    """Detect grasps on a TSDF.

    scorer: a :mod:`cpn_eval.scorers` scorer. cfg: the full
    :class:`cpn_data.config.Config` (``cfg.detect``, and ``cfg.tsdf`` for the
    smoothing). device: torch device for the work; default the scorer's
    device if it has one, else where the volume's TSDF is.
    """

    def __init__(self, scorer, cfg, device=None):
        self.scorer = scorer
        self.cfg = cfg
        device = device if device is not None else getattr(scorer, "device", None)
        self.device = torch.device(device) if device is not None else None
        self._hands = {torch.device("cpu"): HandPoints(cfg.detect.collision_spacing)}  # built once (reads meshes)

    def _hand(self, device: torch.device) -> HandPoints:
        if device not in self._hands:
            self._hands[device] = self._hands[torch.device("cpu")].to(device)
        return self._hands[device]

    def detect(self, volume: Volume) -> Detection:
        """volume: :class:`cpn_eval.volume.Volume`. Returns :class:`Detection` (grasps best first, timings)."""
        d = self.cfg.detect
        if hasattr(self.scorer, "check_volume"):
            self.scorer.check_volume(volume)
        start = time.perf_counter()
        contacts = sample_contacts(volume, self.cfg, self.device)
        timings = dict(contacts.timings_ms)
        device = contacts.tsdf.device

        # 2. scores
        t = time.perf_counter()
        scores = self.scorer.score(contacts.tsdf, contacts).to(device=device, dtype=torch.float32)
        if scores.shape != (len(contacts),):
            raise RuntimeError(f"scorer {self.scorer.name} returned shape {tuple(scores.shape)} "
                               f"for {len(contacts)} pairs")
        sync_device(device)
        timings["network"] = 1e3 * (time.perf_counter() - t)

        # 3. approaches and collisions
        t = time.perf_counter()
        counts = {"pairs": len(contacts)}
        T, width, score, free, a_z = self._poses(volume, contacts, scores, counts)
        sync_device(device)
        timings["approach_collision"] = 1e3 * (time.perf_counter() - t)

        # 4. non-maximum suppression, best score first
        t = time.perf_counter()
        order = np.lexsort((a_z, -free, -score))
        T, width, score, free = T[order], width[order], score[order], free[order]
        kept = nms(T[:, :3, 3], T[:, :3, :3], d.nms_radius, math.radians(d.nms_angle), d.max_grasps)
        quats = matrix_to_quat(T[kept, :3, :3]) if len(kept) else np.zeros((0, 4))
        grasps = [Grasp(T[i, :3, 3].copy(), q, float(width[i]), float(score[i]), int(free[i]))
                  for i, q in zip(kept, quats)]
        timings["nms"] = 1e3 * (time.perf_counter() - t)
        timings["total"] = 1e3 * (time.perf_counter() - start)
        counts["grasps"] = len(grasps)
        return Detection(grasps, timings, contacts, counts)

    def _poses(self, volume: Volume, contacts: Contacts, scores: torch.Tensor, counts: dict):
        """Collision-free poses of the best pairs, as numpy: T (M, 4, 4), width, score, free points, approach z.

        Fills ``counts`` (top_pairs, poses, free_poses, kept_poses).
        """
        d = self.cfg.detect
        device = scores.device
        hand = self._hand(device)
        empty = (np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))
        counts.update(top_pairs=0, poses=0, free_poses=0, kept_poses=0)
        if len(contacts) == 0:
            return empty

        # the best pairs
        k = _count(d.top_fraction, d.min_pairs, len(contacts))
        best, top = torch.topk(scores, k)
        p1, p2 = contacts.p1[top].double(), contacts.p2[top].double()
        width = torch.linalg.norm(p2 - p1, dim=-1)  # (K,)
        y = (p2 - p1) / width[:, None]
        centre = 0.5 * (p1 + p2)

        # approach vectors, those from below the table dropped
        z = torch.as_tensor(approach_directions(y.cpu().numpy(), d.approaches), device=device)  # (K, A, 3)
        y = y[:, None].expand_as(z)
        centre = centre[:, None].expand_as(z)
        base_z = centre[..., 2] - HAND_DEPTH * z[..., 2]
        ok = (z[..., 2] <= d.max_approach_z) & (base_z >= TABLE_Z)  # (K, A)
        pair = torch.arange(k, device=device)[:, None].expand_as(ok)[ok]  # (M,)
        z, y, centre = z[ok], y[ok], centre[ok]
        T = torch.zeros((len(pair), 4, 4), dtype=torch.float32, device=device)
        T[:, :3, 0] = torch.linalg.cross(y, z).float()
        T[:, :3, 1] = y.float()
        T[:, :3, 2] = z.float()
        T[:, :3, 3] = centre.float()
        T[:, 3, 3] = 1.0

        # collision check: hand points in occupied voxels
        opening = (width[pair] + d.width_margin).clamp(max=MAX_WIDTH).float()
        lookup = OccupancyLookup(contacts.tsdf, volume.grid)
        occupied = count_occupied(lookup, hand, T, opening, limit=d.max_occupied)
        free_mask = occupied <= d.max_occupied
        n_checked = len(pair)
        T, pair, occupied = T[free_mask], pair[free_mask], occupied[free_mask]
        counts.update(top_pairs=k, poses=n_checked, free_poses=len(pair))
        if len(pair) == 0:
            return empty

        # keep the top share of the checked poses by free points, then score, then the more top-down
        T = T.double().cpu().numpy()
        free = (len(hand) - occupied).cpu().numpy()
        score = best[pair].double().cpu().numpy()
        a_z = T[:, 2, 2]
        order = np.lexsort((a_z, -score, -free))[:_count(d.pose_fraction, d.min_poses, n_checked)]
        counts["kept_poses"] = len(order)
        return T[order], width[pair].cpu().numpy()[order], score[order], free[order], a_z[order]
