"""Grasp detection on a TSDF: contacts -> scores -> approaches and collisions -> NMS.

``GraspDetector(scorer, cfg).detect(volume)`` takes a :class:`cpn_eval.volume.Volume`
(a TSDF array and its grid) and returns ranked 7-DoF grasps with the time of
every phase. It knows nothing of the simulator, so a ROS node or any robot
program can wrap it:

0. never-observed voxels split into speckle, doubtful and occluded
   (:mod:`cpn_eval.unknown`; part of the ``smoothing`` time);
1. contact sampling (:func:`cpn_eval.contacts.sample_contacts`) on the TSDF
   with its speckle filled: smoothing, marching cubes, ray search for the
   opposite contacts;
2. scoring (:mod:`cpn_eval.scorers`) on the TSDF as given: ``network`` time;
3. approach selection: the best ``detect.top_fraction`` of the pairs (at least
   ``detect.min_pairs``, at most ``detect.max_top_pairs``; pairs whose normals' antipodal quality is under
   ``detect.min_quality``, and pairs of level rays under ``detect.level_quality``, lose
   ``detect.quality_penalty`` of their score here), ``detect.approaches`` approach vectors spread over
   the arc that does not come from below the table, a grasp depth where the
   fingertips would touch the table (:mod:`cpn_eval.poses`), the hand's
   collision points counted in blocked, doubtful and near space
   (:mod:`cpn_eval.collision`; known obstacles such as the tray's walls
   included); poses with at most ``detect.max_occupied`` blocked points are
   free, and the best ``detect.pose_fraction`` of the checked poses (at least
   ``detect.min_poses``), clear poses (no near point) first, then by fewest
   doubtful points, then score, go on; the pairs narrower than
   ``detect.ray_min`` that ``detect.thin_height`` adds (thin objects lying
   on the table) go through this step only when no other pair has a free
   pose;
4. non-maximum suppression over position and orientation, clear poses first,
   then by score.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from cpn_data.geometry import matrix_to_quat, quat_to_matrix
from cpn_data.gripper import MAX_WIDTH
from cpn_eval.collision import HandPoints, Obstacles, OccupancyLookup, count_hand_points
from cpn_eval.contacts import Contacts, sample_contacts, sync_device
from cpn_eval.nms import nms
from cpn_eval.poses import DepthRule, approach_arc
from cpn_eval.scorers import antipodal_quality
from cpn_eval.unknown import UnknownSpace, classify_unknown
from cpn_eval.volume import Volume

PHASES = ("smoothing", "marching_cubes", "ray_search", "network", "approach_collision", "nms")


@dataclass(frozen=True)
class Grasp:
    """A 7-DoF grasp, world frame, TCP convention of DESIGN.md section 3.

    position: (3,) TCP, metres: midway between the contacts, or moved back
    along the approach by a grasp depth (:mod:`cpn_eval.poses`). quaternion:
    (4,) (x, y, z, w) of T_world_tcp (z = approach, y = closing axis p1 -> p2).
    width: |p2 - p1| (m); the hand opens to width + ``gripper.width_margin``
    (at most MAX_WIDTH) before closing. score: the scorer's score in [0, 1].
    contacts: (2, 3) p1, p2, world frame (None: on the closing line through
    the TCP, as :attr:`contact_points` gives them). free_points: hand
    collision points in free space; doubtful_points: in doubtful space;
    near_points: free or doubtful but within ``detect.clearance`` of blocked
    space (a pose with none is clear). quality: the antipodal quality of the
    pair's TSDF normals in [0, 1] (:func:`cpn_eval.scorers.antipodal_quality`:
    1 - the larger normal angle off the contact line / 90 deg), whatever the
    scorer; None where unknown (a grasp read from JSON).
    """

    position: np.ndarray
    quaternion: np.ndarray
    width: float
    score: float
    free_points: int = 0
    contacts: np.ndarray | None = None
    doubtful_points: int = 0
    near_points: int = 0
    quality: float | None = None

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

    @property
    def contact_points(self) -> np.ndarray:
        """(2, 3) the contacts p1, p2 (world, metres); without stored contacts, width apart on the closing line."""
        if self.contacts is not None:
            return np.asarray(self.contacts, dtype=np.float64)
        y = quat_to_matrix(self.quaternion)[:, 1]
        return np.stack([self.position - 0.5 * self.width * y, self.position + 0.5 * self.width * y])

    def turned(self) -> "Grasp":
        """The same grasp turned by pi about its approach: the fingers swap, so p1 and p2 swap too.

        A parallel-jaw grasp has these two jaw orders; an arm takes whichever
        its wrist can reach (:mod:`cpn_eval.reach`).
        """
        R = quat_to_matrix(self.quaternion) @ np.diag([-1.0, -1.0, 1.0])
        contacts = None if self.contacts is None else np.asarray(self.contacts)[::-1].copy()
        return dataclasses.replace(self, quaternion=matrix_to_quat(R), contacts=contacts)

    def to_dict(self) -> dict:
        """The grasps-JSON entry of DESIGN.md section 4."""
        return {"position": [float(v) for v in self.position], "quaternion": [float(v) for v in self.quaternion],
                "width": float(self.width), "score": float(self.score),
                "contacts": [[float(v) for v in p] for p in self.contact_points]}

    @classmethod
    def from_dict(cls, d: dict) -> "Grasp":
        contacts = d.get("contacts")
        return cls(np.asarray(d["position"], dtype=np.float64), np.asarray(d["quaternion"], dtype=np.float64),
                   float(d["width"]), float(d["score"]),
                   contacts=None if contacts is None else np.asarray(contacts, dtype=np.float64).reshape(2, 3))


class Detection(NamedTuple):
    """The result of :meth:`GraspDetector.detect`.

    grasps: list of :class:`Grasp`, best first; timings_ms: each of PHASES
    and ``total`` (milliseconds); contacts: the sampled pairs; counts: pairs,
    top_pairs (scored best, to approach selection; with ``detect.max_checked_pairs``
    every pair whose poses were checked), poses (approaches above
    the table, collision-checked), deep_poses (of those, with a grasp depth),
    free_poses (within ``max_occupied``), kept_poses (to NMS), grasps,
    unknown / speckle / doubtful (voxels), thin_pairs (pairs under
    ``detect.ray_min`` from ``detect.thin_height``) and thin_fallback (1
    where no other pair had a free pose, so the thin pairs were scored and
    tried, and the counts before it are theirs).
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
        hand = HandPoints(cfg.detect.collision_spacing)  # built once (reads meshes)
        self._hands = {torch.device("cpu"): (hand, DepthRule(hand, cfg.detect.table_clearance,
                                                             cfg.detect.pad_margin))}

    def _hand(self, device: torch.device) -> tuple[HandPoints, DepthRule]:
        if device not in self._hands:
            hand = self._hands[torch.device("cpu")][0].to(device)
            self._hands[device] = (hand, DepthRule(hand, self.cfg.detect.table_clearance, self.cfg.detect.pad_margin))
        return self._hands[device]

    def detect(self, volume: Volume, obstacles=None) -> Detection:
        """Grasps on a TSDF.

        volume: :class:`cpn_eval.volume.Volume`. obstacles: optional known
        static obstacles, a sequence of (T_world_box (4, 4), half_extents (3,))
        in metres (e.g. :meth:`cpn_data.simulation.Tray.walls`); the hand must
        stay out of them. Returns :class:`Detection` (grasps best first, timings).
        """
        d = self.cfg.detect
        if hasattr(self.scorer, "check_volume"):
            self.scorer.check_volume(volume)
        start = time.perf_counter()
        raw = volume.tensor(self.device)
        device = raw.device
        unknown = classify_unknown(raw, d, volume.grid.voxel_size, volume.weights_tensor(device))
        sync_device(device)
        t_unknown = 1e3 * (time.perf_counter() - start)
        contacts = sample_contacts(volume, self.cfg, device, surface=unknown.cleaned)
        timings = dict(contacts.timings_ms)
        timings["smoothing"] += t_unknown

        # a thin object's pairs under ray_min (detect.thin_height) are the fallback: scored and tried only where
        # no other pair has a free pose, so every detection that finds a grasp without them finds the same one
        thin = contacts.thin.to(device) if contacts.thin is not None else torch.zeros(0, dtype=torch.bool)
        pairs = contacts.subset(~thin) if bool(thin.any()) else contacts

        # 2. scores
        t = time.perf_counter()
        scores = self._score(pairs, device)
        timings["network"] = 1e3 * (time.perf_counter() - t)

        # 3. approaches and collisions
        t = time.perf_counter()
        counts = {"pairs": len(contacts), "unknown": int(unknown.unknown.sum()),
                  "speckle": int(unknown.speckle.sum()), "doubtful": int(unknown.doubtful.sum()),
                  "thin_pairs": int(thin.sum()), "thin_fallback": 0}
        obstacles = Obstacles(obstacles, device) if obstacles is not None and len(obstacles) else None
        p = self._poses(volume, pairs, scores, unknown, obstacles, counts)
        if len(p["T"]) == 0 and counts["thin_pairs"]:
            pairs = contacts.subset(thin)
            t_score = time.perf_counter()
            scores = self._score(pairs, device)
            scoring = time.perf_counter() - t_score
            timings["network"] += 1e3 * scoring
            t += scoring  # (scoring is not approach time)
            p = self._poses(volume, pairs, scores, unknown, obstacles, counts)
            counts["thin_fallback"] = 1
        sync_device(device)
        timings["approach_collision"] = 1e3 * (time.perf_counter() - t)

        # 4. non-maximum suppression, best score first
        t = time.perf_counter()
        order = np.lexsort((p["a_z"], -p["free"], -p["score"], p["near"] > 0))
        p = {k: v[order] for k, v in p.items()}
        T = p["T"]
        kept = nms(T[:, :3, 3], T[:, :3, :3], d.nms_radius, math.radians(d.nms_angle), d.max_grasps)
        quats = matrix_to_quat(T[kept, :3, :3]) if len(kept) else np.zeros((0, 4))
        grasps = [Grasp(T[i, :3, 3].copy(), q, float(p["width"][i]), float(p["score"][i]), int(p["free"][i]),
                        p["contacts"][i].copy(), int(p["doubtful"][i]), int(p["near"][i]), float(p["quality"][i]))
                  for i, q in zip(kept, quats)]
        timings["nms"] = 1e3 * (time.perf_counter() - t)
        timings["total"] = 1e3 * (time.perf_counter() - start)
        counts["grasps"] = len(grasps)
        return Detection(grasps, timings, contacts, counts)

    def _score(self, contacts: Contacts, device: torch.device) -> torch.Tensor:
        """(N,) float32 scores of ``contacts`` on ``device`` (the scorer's, checked for shape)."""
        scores = self.scorer.score(contacts.tsdf, contacts).to(device=device, dtype=torch.float32)
        if scores.shape != (len(contacts),):
            raise RuntimeError(f"scorer {self.scorer.name} returned shape {tuple(scores.shape)} "
                               f"for {len(contacts)} pairs")
        sync_device(device)
        return scores

    def _poses(self, volume: Volume, contacts: Contacts, scores: torch.Tensor, unknown: UnknownSpace,
               obstacles: Obstacles | None, counts: dict) -> dict:
        """Collision-free poses of the best pairs, as numpy arrays: T (M, 4, 4), width, score, free, doubtful and
        near points, contacts (M, 2, 3), approach z, quality (the pairs' normal quality). Fills ``counts``
        (top_pairs, poses, deep_poses, free_poses, kept_poses)."""
        d = self.cfg.detect
        hand, _ = self._hand(scores.device)
        counts.update(top_pairs=0, poses=0, deep_poses=0, free_poses=0, kept_poses=0)
        out = {"T": np.zeros((0, 4, 4)), "width": np.zeros(0), "score": np.zeros(0), "free": np.zeros(0, np.int64),
               "doubtful": np.zeros(0, np.int64), "near": np.zeros(0, np.int64), "contacts": np.zeros((0, 2, 3)),
               "a_z": np.zeros(0), "quality": np.zeros(0)}
        if len(contacts) == 0:
            return out

        # the best pairs; with detect.min_quality (detect.level_quality), pairs (of level rays) whose TSDF
        # normals lie further off the contact line lose detect.quality_penalty of their score here
        k = min(_count(d.top_fraction, d.min_pairs, len(contacts)), max(d.max_top_pairs, d.min_pairs))
        rank = scores
        quality = antipodal_quality(contacts).to(scores.device)
        gate_level = d.level_quality > 0 and contacts.level is not None
        if d.min_quality > 0 or gate_level:
            fails = quality < d.min_quality
            if gate_level:
                fails |= contacts.level.to(scores.device) & (quality < d.level_quality)
            rank = scores - d.quality_penalty * fails
        _, top = torch.topk(rank, k)
        lookup = OccupancyLookup(contacts.tsdf, volume.grid, unknown.speckle, unknown.doubtful, obstacles,
                                 clearance=d.clearance)
        checked = self._check(contacts, top, lookup, counts)
        counts["top_pairs"] = k
        # with detect.max_checked_pairs: while no pose is free, the next k pairs by rank are checked
        limit = min(len(contacts), max(k, d.max_checked_pairs))
        if len(checked["pair"]) == 0 and limit > k:
            rest = rank.clone()
            rest[top] = -math.inf
            more = torch.argsort(rest, descending=True, stable=True)[:limit - k]
            for start in range(0, len(more), k):
                top = more[start:start + k]
                checked = self._check(contacts, top, lookup, counts)
                counts["top_pairs"] += len(top)
                if len(checked["pair"]):
                    break
        T, pair, blocked, doubtful, near = (checked[key] for key in ("T", "pair", "blocked", "doubtful", "near"))
        counts["free_poses"] = len(pair)
        if len(pair) == 0:
            return out

        # keep the top share of the checked poses: clear ones first, then by fewest doubtful points, then score,
        # then the more top-down
        best, best_quality = scores[top], quality[top]
        p1, p2 = contacts.p1[top].double(), contacts.p2[top].double()
        width = torch.linalg.norm(p2 - p1, dim=-1)  # (K,)
        T = T.double().cpu().numpy()
        doubtful, near = doubtful.cpu().numpy(), near.cpu().numpy()
        free = len(hand) - blocked.cpu().numpy() - doubtful - near
        score = best[pair].double().cpu().numpy()
        a_z = T[:, 2, 2]
        order = np.lexsort((a_z, -score, doubtful, near > 0))[:_count(d.pose_fraction, d.min_poses, counts["poses"])]
        counts["kept_poses"] = len(order)
        pair = pair.cpu().numpy()
        both = torch.stack([p1, p2], dim=1).cpu().numpy()  # (K, 2, 3)
        return {"T": T[order], "width": width.cpu().numpy()[pair][order], "score": score[order],
                "free": free[order], "doubtful": doubtful[order], "near": near[order], "contacts": both[pair][order],
                "a_z": a_z[order], "quality": best_quality[pair].double().cpu().numpy()[order]}

    def _check(self, contacts: Contacts, top: torch.Tensor, lookup: OccupancyLookup, counts: dict) -> dict:
        """The free poses of the pairs ``top`` (K,) indices into ``contacts``: T (M, 4, 4) float32 TCP poses,
        pair (M,) into ``top``, and their blocked, doubtful and near hand points (M,). Adds the poses checked to
        ``counts`` (poses, deep_poses)."""
        d = self.cfg.detect
        device = top.device
        hand, depth_rule = self._hand(device)
        p1, p2 = contacts.p1[top].double(), contacts.p2[top].double()
        width = torch.linalg.norm(p2 - p1, dim=-1)  # (K,)
        y = (p2 - p1) / width[:, None]

        # approach vectors over the reachable arc, then the grasp depth (cpn_eval.poses)
        z = approach_arc(y, d.approaches, d.max_approach_z)  # (K, A, 3)
        pair = torch.arange(len(top), device=device)[:, None].expand(z.shape[:2]).reshape(-1)  # (K * A,)
        z = z.reshape(-1, 3)
        up = z[:, 2] <= d.max_approach_z + 1e-9  # rounding at the arc's ends
        z, pair = z[up], pair[up]
        R = torch.stack([torch.linalg.cross(y[pair], z), y[pair], z], dim=2)  # (M, 3, 3) columns x, y, z
        centre = 0.5 * (p1 + p2)[pair]
        opening = (width[pair] + self.cfg.gripper.width_margin).clamp(max=MAX_WIDTH)
        depth, ok = depth_rule(R, centre, opening)
        R, centre, opening, depth, pair = R[ok], centre[ok], opening[ok], depth[ok], pair[ok]
        T = torch.zeros((len(pair), 4, 4), dtype=torch.float32, device=device)
        T[:, :3, :3] = R.float()
        T[:, :3, 3] = (centre - depth[:, None] * R[:, :, 2]).float()
        T[:, 3, 3] = 1.0

        # collision check: hand points in blocked (and doubtful, and near) space
        blocked, doubtful, near = count_hand_points(lookup, hand, T, opening.float(), limit=d.max_occupied)
        free = blocked <= d.max_occupied
        counts["poses"] += len(pair)
        counts["deep_poses"] += int((depth > 0).sum())
        return {"T": T[free], "pair": pair[free], "blocked": blocked[free], "doubtful": doubtful[free],
                "near": near[free]}
