"""Hand-fit input of the pair MLP: along how many approaches the Panda hand fits, read from the TSDF.

Most pairs the network takes for positives are antipodal on their object but
leave the hand no way in: every approach hits a neighbour, a wall, the table
or the object itself. Whether the hand fits is a question about the space a
hand's size (about 10 cm) around the pair, which the network's features see
only in part. With ``model.hand_fit`` = A > 0 the MLP also reads three numbers
per pair that the detector's own collision test gives, computed from the TSDF
(no learning; :class:`HandFit`):

- the share of the A approaches whose hand has no point in blocked space,
- the share with no point in blocked or doubtful space,
- the least share of doubtful points among the free approaches (1 if none is free);
- with ``model.hand_fit_clearances`` (c1, c2, ...), for each c the share of the
  approaches whose hand is free and has no point within c of a blocked voxel
  (the detector's near rule, ``detect.clearance``, at that distance). A fused
  surface lies a voxel or so inside the true one, and hand points 1.5 cm apart
  step over thin gaps, so an approach that is free in the TSDF but grazes its
  blocked space often collides with the true scene: these numbers tell most
  such pairs apart (README, "Hand clearance").

The approaches are the detector's (:func:`cpn_eval.poses.approach_arc` over
the arc with z component at most ``detect.max_approach_z``, then the grasp
depth of :class:`cpn_eval.poses.DepthRule`; a pose the rule drops counts as
blocked), and so is the test (:mod:`cpn_eval.collision`, never-observed voxels
split by :mod:`cpn_eval.unknown` from the TSDF alone, as in training), with
coarser hand points (``SPACING``) to keep training fast. The hand opens to the
pair's width plus ``gripper.width_margin``. The grasp axis is taken in one
fixed sense whatever the contacts' order, so the numbers do not depend on it.
"""
from __future__ import annotations

import torch

from cpn_data.config import Config
from cpn_data.grid import Grid
from cpn_data.gripper import MAX_WIDTH
from cpn_eval.collision import HandPoints, OccupancyLookup, count_hand_points, count_near_levels
from cpn_eval.poses import DepthRule, approach_arc
from cpn_eval.unknown import classify_unknown

SPACING = 0.015  # m between the hand's collision points here (the detector's check uses detect.collision_spacing)
_SENSE = (1.0, 1e-3, 1e-6)  # the grasp axis is turned to have a positive dot product with this


class HandFit:
    """The hand-fit numbers of contact pairs (module docstring).

    approaches: A, the approaches tried per pair; cfg: the full
    :class:`cpn_data.config.Config` (``detect`` for the approach arc, the grasp
    depth and the unknown-space rule; ``gripper.width_margin``); clearances:
    distances (m) of the clear shares (``model.hand_fit_clearances``), one
    more number per pair each.
    """

    def __init__(self, approaches: int, cfg: Config, clearances=()):
        if approaches < 1:
            raise ValueError(f"hand fit needs at least one approach, got {approaches}")
        if any(c <= 0 for c in clearances):
            raise ValueError(f"hand-fit clearances must be positive, got {list(clearances)}")
        self.approaches = int(approaches)
        self.clearances = tuple(float(c) for c in clearances)
        self.detect, self.margin = cfg.detect, float(cfg.gripper.width_margin)
        self._hands = {}

    @classmethod
    def of_model(cls, model_cfg, cfg: Config) -> "HandFit":
        """The hand fit a model of ``model_cfg`` (:class:`cpn_data.config.ModelConfig`, ``hand_fit`` > 0) reads."""
        return cls(model_cfg.hand_fit, cfg, model_cfg.hand_fit_clearances)

    def _hand(self, device: torch.device) -> tuple[HandPoints, DepthRule]:
        if device not in self._hands:
            hand = HandPoints(SPACING, device)
            self._hands[device] = (hand, DepthRule(hand, self.detect.table_clearance, self.detect.pad_margin))
        return self._hands[device]

    @torch.no_grad()
    def __call__(self, tsdf: torch.Tensor, grid: Grid, pairs: torch.Tensor) -> torch.Tensor:
        """tsdf: (nx, ny, nz) float32 on the grid ``grid``; pairs: (P, 2, 3) continuous voxel coordinates.

        Returns (P, 3 + C) float32 on the TSDF's device: free share, strictly free share, least doubtful share,
        then the clear share at each of the C clearances.
        """
        d, A, device = self.detect, self.approaches, tsdf.device
        hand, rule = self._hand(device)
        unknown = classify_unknown(tsdf, d, grid.voxel_size, fill=False)  # the masks only
        lookup = OccupancyLookup(tsdf, grid, unknown.speckle, unknown.doubtful)
        origin = torch.tensor(grid.origin, dtype=torch.float64, device=device)
        w = origin + (pairs.to(device, torch.float64) + 0.5) * grid.voxel_size  # (P, 2, 3) world
        axis = w[:, 1] - w[:, 0]
        width = torch.linalg.norm(axis, dim=-1).clamp(min=1e-9)  # (P,)
        y = axis / width[:, None]
        y = torch.where((y @ torch.tensor(_SENSE, dtype=torch.float64, device=device) < 0)[:, None], -y, y)
        P = len(y)
        z = approach_arc(y, A, d.max_approach_z).reshape(-1, 3)  # (P * A, 3)
        pair = torch.arange(P, device=device).repeat_interleave(A)
        R = torch.stack([torch.linalg.cross(y[pair], z), y[pair], z], dim=2)  # (P * A, 3, 3) columns x, y, z
        centre = w.mean(dim=1)[pair]
        opening = (width[pair] + self.margin).clamp(max=MAX_WIDTH)
        depth, ok = rule(R, centre, opening)
        T = torch.zeros((P * A, 4, 4), dtype=torch.float32, device=device)
        T[:, :3, :3] = R.float()
        T[:, :3, 3] = (centre - depth[:, None] * R[:, :, 2]).float()
        T[:, 3, 3] = 1.0
        blocked, doubtful, _ = count_hand_points(lookup, hand, T, opening.float(), limit=0)  # exact where free
        free = ((blocked == 0) & ok).view(P, A)
        strict = free & (doubtful == 0).view(P, A)
        share = torch.where(free, doubtful.view(P, A).float() / len(hand), torch.ones_like(free, dtype=torch.float32))
        out = [free.float().mean(1), strict.float().mean(1), share.min(1).values]
        if self.clearances:  # only the free poses can be clear
            rows = torch.nonzero(free.view(-1)).squeeze(1)
            close = count_near_levels(lookup, hand, T[rows], opening[rows].float(), self.clearances)  # (F, C)
            for k in range(len(self.clearances)):
                clear = torch.zeros(P * A, dtype=torch.bool, device=device)
                clear[rows] = close[:, k] == 0
                out.append(clear.view(P, A).float().mean(1))
        return torch.stack(out, dim=1)
