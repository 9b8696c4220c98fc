"""Candidate hand poses for contact pairs: approaches over the reachable half-space, and a grasp depth.

Approaches. The approach vectors of a pair lie on the circle orthogonal to its
grasp vector g. Those whose z component exceeds ``detect.max_approach_z``
would bring the hand up from under the table, so the ``detect.approaches``
vectors are spread evenly over the arc that remains: with (e1, e2) =
:func:`cpn_data.geometry.approach_basis` (g) (e1 the most top-down, e2
horizontal), z(t) = cos t e1 + sin t e2 has z component -s cos t, s = |g x z|,
so the arc is |t| <= arccos(-max_approach_z / s) (the whole circle when g is
vertical), sampled at t_k = -T + 2 T k / A (k = 0 .. A-1; t = 0, straight
down, is always one of them).

Grasp depth. The TCP starts at the contacts' midpoint. Where the hand's lowest
collision point would then lie below ``table_clearance`` above the table top,
the TCP moves back along the approach by the least depth d that lifts it there
(d = (clearance - lowest z) / -z_z), at most ``max_depth`` = the fingertips'
reach past the TCP less ``detect.pad_margin``, so the contacts stay on the pads
(on a line parallel to the closing line, d further along z in the TCP frame).
A pose whose hand still lies less than ``table_clearance`` above the table top
(a slanted approach, which moving back lifts too little), or whose hand base
(the TCP moved back by HAND_DEPTH) lies below it, is dropped: the simulator
counts a hand within about 2 mm of the table as touching it (the scene labels
apply the same rule).
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import ConvexHull

from cpn_data.geometry import approach_basis
from cpn_data.gripper import HAND_DEPTH, MAX_WIDTH
from cpn_eval.collision import TABLE_Z, HandPoints


def approach_arc(g: torch.Tensor, num: int, max_z: float) -> torch.Tensor:
    """(N, num, 3) float64 approach vectors orthogonal to (N, 3) unit grasp vectors g, z component <= max_z
    (module docstring); on g's device."""
    e1, e2 = (torch.as_tensor(e, device=g.device) for e in approach_basis(g.double().cpu().numpy()))
    s = torch.linalg.norm(g[:, :2].double(), dim=-1)  # (N,) |g x z| = -e1_z
    full = torch.full_like(s, np.pi)
    half = torch.where(s > 1e-6, torch.arccos((-max_z / s.clamp(min=1e-6)).clamp(-1.0, 1.0)),
                       full if max_z >= 0 else torch.zeros_like(s))  # (N,) half-width T of the arc
    k = torch.arange(num, device=g.device, dtype=torch.float64)
    t = -half[:, None] + 2.0 * half[:, None] * k[None] / num  # (N, A)
    return torch.cos(t)[..., None] * e1[:, None] + torch.sin(t)[..., None] * e2[:, None]


class DepthRule:
    """The grasp-depth rule for one hand (module docstring).

    hand: :class:`cpn_eval.collision.HandPoints`; table_clearance, pad_margin: metres.
    """

    def __init__(self, hand: HandPoints, table_clearance: float, pad_margin: float):
        def hull(points):  # the lowest point of a point set in any direction is one of its hull's vertices
            p = points.cpu().numpy().astype(np.float64)
            return torch.as_tensor(p[ConvexHull(p).vertices], device=points.device)

        self.palm, self.left, self.right = hull(hand.palm), hull(hand.left), hull(hand.right)
        self.clearance = float(table_clearance)
        self.max_depth = max(0.0, float(torch.cat([hand.left[:, 2], hand.right[:, 2]]).max()) - float(pad_margin))

    def lowest(self, R: torch.Tensor, centre: torch.Tensor, opening: torch.Tensor) -> torch.Tensor:
        """(M,) lowest world z of the hand at TCP ``centre`` (M, 3), rotation R (M, 3, 3), opening (M,)."""
        row = R[:, 2, :]  # (M, 3) world z of the TCP axes
        shift = ((opening - MAX_WIDTH) / 2.0) * row[:, 1]  # fingers move along y
        z = torch.stack([(row @ self.palm.T).min(dim=1).values,
                         (row @ self.left.T).min(dim=1).values + shift,
                         (row @ self.right.T).min(dim=1).values - shift], dim=1).min(dim=1).values
        return centre[:, 2] + z

    def __call__(self, R: torch.Tensor, centre: torch.Tensor, opening: torch.Tensor):
        """Depths (M,) and which poses stay (M,) bool, for TCP rotations R (M, 3, 3) float64 at the contacts'
        midpoints ``centre`` (M, 3) with openings (M,)."""
        low = self.lowest(R, centre, opening)
        down = (-R[:, 2, 2]).clamp(min=0.0)  # how much moving back lifts the hand, per metre
        need = (TABLE_Z + self.clearance - low) / down.clamp(min=1e-9)
        depth = torch.where((low < TABLE_Z + self.clearance) & (down > 1e-9), need, torch.zeros_like(need))
        depth = depth.clamp(0.0, self.max_depth)
        base_z = centre[:, 2] - (depth + HAND_DEPTH) * R[:, 2, 2]
        ok = (low + depth * down >= TABLE_Z + self.clearance - 1e-6) & (base_z >= TABLE_Z)
        return depth, ok
