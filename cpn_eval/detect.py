"""``cpn detect``: grasps for one TSDF of a scene file, written as grasps JSON (+ PNG)."""
from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import torch

from cpn_data.errors import ConfigError, InputError
from cpn_data.resources import shipped
from cpn_data.store import read_scene_volume, scene_volume_keys
from cpn_eval.contacts import observed_faces
from cpn_eval.detector import GraspDetector
from cpn_eval.scorers import make_scorer
from cpn_eval.volume import Volume

# The checkpoint ``--scorer cpn`` uses when none is given (DESIGN.md section 2: assets/ ships one).
DEFAULT_CHECKPOINT = shipped("assets/cpn.pt")
CLEAN = ("tsdf_clean", "clean")


def resolve_volume(scene_path: Path, volume: str | None) -> tuple[str, int | str]:
    """``tsdf/N``, ``tsdf_clean`` or None (the volume with the most views) -> (name, key for read_scene_volume)."""
    keys = scene_volume_keys(scene_path)
    if volume is None:
        if not keys:
            raise InputError(f"{scene_path}: scene holds no tsdf/<n> volume")
        return f"tsdf/{keys[-1]}", keys[-1]
    if volume in CLEAN:
        return "tsdf_clean", "clean"
    name = volume[len("tsdf/"):] if volume.startswith("tsdf/") else None
    if name is None or not name.isdigit() or int(name) not in keys:
        have = ", ".join([f"tsdf/{k}" for k in keys] + ["tsdf_clean"])
        raise InputError(f"{scene_path}: no volume '{volume}' (has {have})")
    return f"tsdf/{int(name)}", int(name)


def _device(device: str | None) -> str:
    if device is None:
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise ConfigError(f"--device must be cpu or cuda, got '{device}'")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device available")
    return device


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(data, indent=1, allow_nan=False))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def scene_walls(cfg, shape, grid: dict) -> list:
    """The tray of ``cfg.scene`` (size, depth, wall angle) centred on a scene's grid, as obstacle boxes.

    shape: the TSDF's (nx, ny, nz); grid: origin and voxel_size as
    :func:`cpn_data.store.read_scene_volume` gives them. Returns
    :meth:`cpn_data.simulation.Tray.walls` (imports the simulator).
    """
    from cpn_data.scenes import scene_tray

    tsdf = dataclasses.replace(cfg.tsdf, origin=[float(v) for v in grid["origin"]], shape=[int(n) for n in shape],
                               voxel_size=float(grid["voxel_size"]))
    return scene_tray(dataclasses.replace(cfg, tsdf=tsdf)).walls()


def detect_file(cfg, scene_path, out_json, volume: str | None = None, scorer: str = "cpn", checkpoint=None,
                png=None, device: str | None = None, seed: int = 0, tray: bool = True) -> dict:
    """Detect grasps on one volume of a scene file.

    cfg: :class:`cpn_data.config.Config`; scene_path: ``scenes/<scene>.h5``;
    out_json: grasps JSON to write (DESIGN.md section 4, plus the scene,
    volume, scorer and detect settings); volume: ``tsdf/N`` or ``tsdf_clean``
    (default: the most views); scorer: cpn | antipodal | random; checkpoint:
    for cpn (default ``assets/cpn.pt``); png: optional picture of the best
    grasps; device: cpu | cuda (default cuda where available); seed: for the
    random scorer; tray: the hand must stay out of the scene's tray walls
    (:func:`scene_walls`). Returns a summary dict.
    """
    scene_path, out_json = Path(scene_path), Path(out_json)
    for option, path in (("--out", out_json), ("--png", png)):
        if path is None:
            continue
        path = Path(path)
        if path.is_dir():
            raise InputError(f"{option} {path}: is a folder; give the name of the file to write")
        if path.exists() and path.resolve() == scene_path.resolve():
            raise InputError(f"{option} {path}: is the scene file itself; give another name to write")
        if any(p.exists() and not p.is_dir() for p in path.parents):
            raise InputError(f"{option} {path}: a folder on its path is a file")
    name, key = resolve_volume(scene_path, volume)
    tsdf, _, _, grid = read_scene_volume(scene_path, key)
    vol = Volume.from_arrays(tsdf, grid["origin"], grid["voxel_size"], grid["truncation"])
    device = _device(device)
    if scorer == "cpn" and checkpoint is None:
        if not DEFAULT_CHECKPOINT.is_file():
            raise ConfigError(f"scorer 'cpn' needs --checkpoint PT (no default {DEFAULT_CHECKPOINT.name} in assets/)")
        checkpoint = DEFAULT_CHECKPOINT
    detector = GraspDetector(make_scorer(scorer, checkpoint, device, seed, cfg), cfg, device)
    result = detector.detect(vol, obstacles=scene_walls(cfg, tsdf.shape, grid) if tray else None)
    if not all(math.isfinite(g.score) for g in result.grasps):
        raise InputError(f"{checkpoint if scorer == 'cpn' else scorer}: the scorer gave non-finite grasp scores "
                         f"(NaN or inf); nothing written to {out_json}")
    timing = {k: round(v, 3) for k, v in result.timings_ms.items()}
    _write_json(out_json, {
        "grasps": [g.to_dict() for g in result.grasps],
        "timing_ms": timing,
        "scene": str(scene_path), "volume": name, "scorer": scorer,
        "checkpoint": None if checkpoint is None else str(checkpoint), "device": device,
        "num_pairs": len(result.contacts), "obstacles": "tray" if tray else None,
        "config": {"detect": dataclasses.asdict(cfg.detect),
                   "smoothing": {"kernel": cfg.tsdf.smooth_kernel, "sigma2": cfg.tsdf.smooth_sigma2}},
    })
    if png is not None:
        from cpn_eval.grasp_plot import plot_grasps

        plot_grasps(Path(png), result.contacts.vertices, observed_faces(result.contacts, vol.grid), result.grasps,
                    cfg.gripper.width_margin, title=f"{scene_path.name} {name} ({scorer})")
    best = result.grasps[0].to_dict() if result.grasps else None
    return {"out": str(out_json), "png": None if png is None else str(png), "volume": name, "scorer": scorer,
            "pairs": len(result.contacts), "grasps": len(result.grasps), "best": best, "timing_ms": timing}
