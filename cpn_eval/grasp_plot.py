"""PNG of detected grasps: gripper outlines on the reconstructed surface.

Two panels (an oblique view and a view from above) of the marching-cubes
surface, shaded by height, with the best grasps drawn as Panda hand outlines
(two fingers from tip to palm, the palm bar, and the stem back to the hand
base), the best one thickest.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cpn_data.gripper import HAND_DEPTH, MAX_WIDTH, part_bounds

MAX_FACES = 30000  # surface triangles drawn at most (subsampled beyond)
LIGHT = np.array([0.3, -0.5, 1.0])  # direction towards the light, world frame


def hand_outline(opening: float) -> np.ndarray:
    """(5, 2, 3) line segments of the hand outline, TCP frame, metres (from :func:`part_bounds`)."""
    palm, left, _ = part_bounds(min(opening, MAX_WIDTH))
    tip, face, y = left[1, 2], palm[1, 2], opening / 2.0
    return np.array([
        [[0, y, tip], [0, y, face]],  # left finger
        [[0, -y, tip], [0, -y, face]],  # right finger
        [[0, -y, face], [0, y, face]],  # palm bar
        [[0, 0, face], [0, 0, -HAND_DEPTH]],  # stem to the hand base
        [[0, -0.01, -HAND_DEPTH], [0, 0.01, -HAND_DEPTH]],  # hand base tick
    ])


def plot_grasps(path: Path, vertices: np.ndarray, faces: np.ndarray, grasps, width_margin: float,
                title: str = "", max_drawn: int = 5) -> None:
    """Write the PNG.

    vertices: (V, 3) world, faces: (F, 3): the surface; grasps: list of
    :class:`cpn_eval.detector.Grasp`, best first (the first ``max_drawn`` drawn);
    width_margin: the hand is drawn opened to width + margin.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    shown = list(grasps[:max_drawn])
    segments = []
    for g in shown:
        T = g.pose
        seg = hand_outline(min(g.width + width_margin, MAX_WIDTH))
        segments.append(seg @ T[:3, :3].T + T[:3, 3])
    pts = [vertices] + [s.reshape(-1, 3) for s in segments]
    pts = np.concatenate([p for p in pts if len(p)]) if any(len(p) for p in pts) else np.zeros((1, 3))
    lo, hi = pts.min(0), pts.max(0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2 * 1.05, 0.02)

    rng = np.random.default_rng(0)
    if len(faces) > MAX_FACES:
        faces = faces[np.sort(rng.choice(len(faces), MAX_FACES, replace=False))]
    tris = vertices[faces] if len(faces) else np.zeros((0, 3, 3))
    normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]) if len(tris) else np.zeros((0, 3))
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    light = np.abs(normal @ (LIGHT / np.linalg.norm(LIGHT)))  # two-sided Lambert
    shade = plt.get_cmap("Greys")(0.85 - 0.6 * light) if len(tris) else None
    colors = ["tab:green"] + [plt.get_cmap("autumn")(k / max(1, len(shown) - 1)) for k in range(1, len(shown))]

    fig = plt.figure(figsize=(11, 5.2), dpi=100)
    for k, (elev, azim, name) in enumerate([(35, -60, "oblique"), (89.9, -90, "from above")]):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        if len(tris):
            ax.add_collection3d(Poly3DCollection(tris, facecolors=shade, edgecolors="none", alpha=0.9))
        for rank in reversed(range(len(shown))):  # best drawn last, on top
            ax.add_collection3d(Line3DCollection(segments[rank], colors=[colors[rank]],
                                                 linewidths=3.0 if rank == 0 else 1.5))
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
            setter(c - half, c + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel("x (m)", fontsize=7)
        ax.set_ylabel("y (m)", fontsize=7)
        ax.set_zlabel("z (m)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_title(name, fontsize=9)
    lines = [f"{title}", f"{len(grasps)} grasps, best {len(shown)} drawn (green = best)"]
    if shown:
        lines.append(f"best: score {shown[0].score:.3f}, width {1e3 * shown[0].width:.1f} mm")
    fig.suptitle("   ".join(s for s in lines if s), fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    try:
        fig.savefig(tmp)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if tmp.exists():
            tmp.unlink()
