"""PNG of an object's labels, after the paper's figure 5.

Four panels: contact points with their normals; all pairs; positive pairs;
negative pairs. Pairs are drawn as segments p1-p2 (subsampled for legibility).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

MAX_DRAWN = 250  # segments or arrows drawn per panel


def _subsample(n: int, k: int, rng) -> np.ndarray:
    return np.sort(rng.choice(n, size=min(n, k), replace=False)) if n else np.zeros(0, dtype=int)


def plot_labels(lab, path: Path) -> None:
    """Write the four-panel PNG of ObjectLabels ``lab`` to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    rng = np.random.default_rng(0)
    v = lab.vertices
    lo, hi = v.min(0), v.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.1
    label = lab.label.astype(bool)
    fig = plt.figure(figsize=(12, 3.4), dpi=90)
    panels = [("contacts + normals", None), (f"all pairs ({len(label)})", np.ones_like(label)),
              (f"positive ({int(label.sum())})", label), (f"negative ({int((~label).sum())})", ~label)]
    for k, (title, mask) in enumerate(panels):
        ax = fig.add_subplot(1, 4, k + 1, projection="3d")
        sv = _subsample(len(v), 1500, rng)
        ax.scatter(*v[sv].T, s=0.3, c="0.75", depthshade=False)
        if mask is None:
            s = _subsample(len(lab.p1), MAX_DRAWN, rng)
            if len(s):
                ax.scatter(*lab.p1[s].T, s=2, c="tab:blue", depthshade=False)
                ax.quiver(*lab.p1[s].T, *lab.n1[s].T, length=0.1 * half, color="tab:blue", linewidth=0.5)
        else:
            idx = np.flatnonzero(mask)
            s = idx[_subsample(len(idx), MAX_DRAWN, rng)]
            colors = np.where(label[s], "tab:green", "tab:red")
            if len(s):
                segs = np.stack([lab.p1[s], lab.p2[s]], axis=1)
                ax.add_collection3d(Line3DCollection(segs, colors=colors, linewidths=0.6))
        ax.set_title(title, fontsize=9)
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
            setter(c - half, c + half)
        ax.set_box_aspect((1, 1, 1))
        ax.set_axis_off()
    fig.suptitle(f"{lab.object}  (friction {lab.friction}, {lab.approach_angles} approach angles)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
