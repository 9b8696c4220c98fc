"""``cpn show-scene``: PNGs of a scene file, to look at the data.

- ``<scene>_views.png``: colour, clean depth and noisy depth per view (the
  paper's figure 6). Depth comes from the file when it was made with
  ``--save-depth``; otherwise, and for colour (which is not stored), the scene
  is rendered again from its objects' labels (the ``labels_dir`` recorded in the
  file, or the one given) and the noisy column is a fresh noise draw.
- ``<scene>_tsdf.png``: horizontal and vertical slices of the clean and the
  noisy TSDF.
- ``<scene>_pairs.png``: the surface of the fused TSDF (marching cubes) with
  positive (green) and negative contact pairs (figures 7-10), the negatives
  coloured by kind (every approach colliding red, labelled 0 on the object
  purple, mismatched orange, hard mismatched gold).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from cpn_data.errors import CpnError, InputError
from cpn_data.grid import Grid
from cpn_data.scene_labels import NEGATIVE_KINDS, negative_kinds
from cpn_data.store import read_scene

MAX_VIEWS = 6  # rows of the views figure
MAX_PAIRS = 300  # pairs drawn per class
MAX_FACES = 40000  # surface triangles drawn
KIND_COLOURS = dict(zip(NEGATIVE_KINDS, ("red", "mediumorchid", "darkorange", "gold")))  # negatives by kind
PALETTE = [(0.85, 0.37, 0.3), (0.3, 0.6, 0.85), (0.95, 0.75, 0.25), (0.45, 0.75, 0.4), (0.7, 0.45, 0.8),
           (0.95, 0.55, 0.2), (0.4, 0.8, 0.8), (0.8, 0.8, 0.45)]


def _labels_dir(scene_path: Path, sc, given: Path | None) -> Path:
    """The labels folder for re-rendering: the one given, else the one recorded in the scene file.

    A recorded relative folder (files from before it was stored absolute) is
    tried from the working folder, then as OUT/labels next to the scene's OUT/scenes.
    """
    if given is not None:
        return Path(given)
    recorded = Path(sc.stats.get("labels_dir", "labels"))
    if recorded.is_absolute() or recorded.is_dir():
        return recorded
    beside = scene_path.resolve().parent.parent / "labels"
    return beside if beside.is_dir() else recorded


def _rerender(sc, labels_dir: Path):
    """(rgb (V, H, W, 3), clean depth (V, H, W)) of a scene rebuilt from its labels.

    Raises CpnError saying why when it cannot be rebuilt (no labels folder, a missing or bad labels file).
    """
    from cpn_data import camera
    from cpn_data.config import config_from_dict
    from cpn_data.scenes import load_object, scene_tray
    from cpn_data.simulation import World

    if not labels_dir.is_dir():
        raise CpnError(f"labels folder {labels_dir} not found (pass --labels)")
    # what it needs; not the object counts, which play no part here and may lie outside today's bound
    scene = {k: v for k, v in sc.config.get("scene", {}).items() if k != "num_objects"}
    cfg = config_from_dict({"tsdf": sc.config.get("tsdf", {}), "scene": scene})
    labels = [load_object(labels_dir, n) for n in sc.names]
    with World() as world:
        world.add_tray(scene_tray(cfg))
        world.add_table()
        for k, (lab, T, s) in enumerate(zip(labels, sc.poses, sc.scales)):
            world.add_object(lab.object, s * np.asarray(lab.vertices), lab.faces, None, np.asarray(T, dtype=np.float64),
                             0.0, np.zeros(3), (*PALETTE[k % len(PALETTE)], 1.0))
        out = [camera.render(world.client, sc.intrinsics, T, cfg.scene.width, cfg.scene.height, cfg.scene.near,
                             cfg.scene.far)[:2] for T in sc.extrinsics[:MAX_VIEWS]]
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


def _views_figure(sc, scene_path: Path, labels_dir: Path | None, path: Path) -> None:
    import matplotlib.pyplot as plt

    from cpn_data.noise import kinect_noise

    labels_dir = _labels_dir(scene_path, sc, labels_dir)
    try:
        rendered = _rerender(sc, labels_dir)
    except CpnError as exc:
        rendered = None
        missing = "the colour column" if sc.depth_clean is not None else "the colour and depth columns"
        print(f"warning: {scene_path}: {missing} of {path.name} left blank: {exc}", file=sys.stderr)
    if sc.depth_clean is not None:
        clean, noisy, note = sc.depth_clean[:MAX_VIEWS], sc.depth_noisy[:MAX_VIEWS], "stored"
    elif rendered is not None:
        clean = rendered[1]
        rng = np.random.default_rng(0)
        noisy = np.stack([kinect_noise(d, sc.intrinsics, rng) for d in clean])
        note = "re-rendered; noise re-drawn"
    else:
        clean = noisy = None
        note = f"no stored depth and no labels in {labels_dir}"
    n = min(MAX_VIEWS, len(sc.extrinsics))
    fig, axes = plt.subplots(n, 3, figsize=(10, 2.6 * n), squeeze=False)
    valid = [d[d > 0] for d in (clean if clean is not None else [])]
    lo, hi = (min(v.min() for v in valid if v.size), max(v.max() for v in valid if v.size)) if valid else (0, 1)
    for v in range(n):
        images = [rendered[0][v] if rendered is not None else None,
                  clean[v] if clean is not None else None, noisy[v] if noisy is not None else None]
        for ax, img, title in zip(axes[v], images, ("colour", "clean depth", "noisy depth")):
            ax.set_axis_off()
            if img is None:
                continue
            if img.ndim == 3:
                ax.imshow(img)
            else:
                ax.imshow(np.where(img > 0, img, np.nan), cmap="viridis", vmin=lo, vmax=hi)
            ax.set_title(f"view {v}: {title}", fontsize=8)
    fig.suptitle(f"{path.stem.replace('_views', '')}: {len(sc.names)} objects ({note})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _tsdf_figure(sc, path: Path) -> None:
    import matplotlib.pyplot as plt

    n = max(sc.tsdf)
    vols = [("tsdf_clean", sc.tsdf_clean), (f"tsdf/{n}", sc.tsdf[n])]
    nz = sc.shape[2]
    table_k = int(round(-sc.origin[2] / sc.voxel_size - 0.5))  # voxel layer at z = 0
    heights = [min(nz - 1, table_k + d) for d in (1, 5, 12)]
    fig, axes = plt.subplots(2, len(heights) + 1, figsize=(3.2 * (len(heights) + 1), 6.4), squeeze=False)
    for row, (name, vol) in enumerate(vols):
        for col, k in enumerate(heights):
            z = sc.origin[2] + (k + 0.5) * sc.voxel_size
            axes[row, col].imshow(vol[:, :, k].T, origin="lower", cmap="RdBu", vmin=-1, vmax=1)
            axes[row, col].set_title(f"{name}, z = {100 * z:.1f} cm", fontsize=8)
        mid = sc.shape[1] // 2
        axes[row, -1].imshow(vol[:, mid, :].T, origin="lower", cmap="RdBu", vmin=-1, vmax=1)
        axes[row, -1].set_title(f"{name}, y = {100 * (sc.origin[1] + (mid + 0.5) * sc.voxel_size):.1f} cm", fontsize=8)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("TSDF slices (blue: free space, red: behind surfaces / unseen)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def negative_colours(kinds: np.ndarray | None, num_pos: int, num_neg: int) -> np.ndarray:
    """(num_neg,) colour names of a volume's negatives, KIND_COLOURS by kind.

    kinds: :func:`negative_kinds` of the volume, (num_pos + num_neg,), or None
    where the kinds are not known (a per-view set): then every negative is red.
    """
    if kinds is None:
        return np.full(num_neg, "red", dtype=object)
    return np.asarray(list(KIND_COLOURS.values()), dtype=object)[kinds[num_pos:] - 1]


def _pairs_figure(sc, path: Path) -> None:
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection
    from skimage.measure import marching_cubes

    grid = Grid(tuple(sc.origin), sc.shape, sc.voxel_size)
    n = max(sc.tsdf)
    vol = sc.tsdf[n]
    fig = plt.figure(figsize=(13, 6.5))
    rng = np.random.default_rng(0)
    try:
        verts, faces, _, _ = marching_cubes(vol, level=0.0, step_size=2)
    except (ValueError, RuntimeError):
        verts, faces = np.zeros((0, 3)), np.zeros((0, 3), dtype=int)
    if len(faces) > MAX_FACES:
        faces = faces[rng.choice(len(faces), MAX_FACES, replace=False)]
    tris = grid.voxel_to_world(verts)[faces]
    shade = 0.35 + 0.6 * np.abs(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])[:, 2]) / np.maximum(
        np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1), 1e-12)
    lo, hi = np.asarray(grid.origin), np.asarray(grid.origin) + np.asarray(grid.shape) * grid.voxel_size
    kinds = negative_kinds(len(sc.pos), len(sc.neg), sc.stats.get("label_stats", {}))
    neg_colours = negative_colours(kinds, len(sc.pos), len(sc.neg))
    panels = (("positive", sc.pos, np.full(len(sc.pos), "limegreen", dtype=object)), ("negative", sc.neg, neg_colours))
    for i, (name, pairs, colours) in enumerate(panels):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        if len(tris):
            ax.add_collection3d(Poly3DCollection(tris, facecolors=np.repeat(shade[:, None], 3, 1), edgecolor="none",
                                                 alpha=0.55))
        pick = np.arange(len(pairs)) if len(pairs) <= MAX_PAIRS else rng.choice(len(pairs), MAX_PAIRS, replace=False)
        sel, colour = pairs[pick], list(colours[pick])
        seg = grid.voxel_to_world(np.asarray(sel, dtype=np.float64))
        if len(seg):
            ax.add_collection3d(Line3DCollection(seg, colors=colour, linewidths=1.0))
            ax.scatter(*seg.reshape(-1, 3).T, s=2, c=np.repeat(colour, 2), depthshade=False)
        if name == "negative" and kinds is not None:  # which colour is which kind
            for kind, c in KIND_COLOURS.items():
                ax.plot([], [], color=c, label=f"{kind} ({int((kinds == 1 + NEGATIVE_KINDS.index(kind)).sum())})")
            ax.legend(loc="upper left", fontsize=7)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(0.0, 0.5 * (hi[0] - lo[0]))
        ax.set_box_aspect((1, 1, 0.5))
        ax.view_init(elev=45, azim=-60)
        ax.set_title(f"{len(pairs)} {name} pairs ({len(sel)} drawn) on tsdf/{n}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def show_scene(path, out_dir, labels_dir=None) -> list[Path]:
    """Write the PNGs of scene file ``path`` into ``out_dir``; returns their paths.

    labels_dir: where the objects' labels are (for the colour images); default:
    the folder recorded in the scene file. What cannot be drawn is said on stderr.
    """
    import matplotlib

    matplotlib.use("Agg")
    path = Path(path)
    if labels_dir is not None and not Path(labels_dir).is_dir():  # given, unlike the recorded one: a mistake
        raise InputError(f"--labels {labels_dir}: not a folder")
    sc = read_scene(path, depth=True)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    outs = [out_dir / f"{path.stem}_{kind}.png" for kind in ("views", "tsdf", "pairs")]
    _views_figure(sc, path, labels_dir, outs[0])
    _tsdf_figure(sc, outs[1])
    _pairs_figure(sc, outs[2])
    return outs
