"""Benchmark: TSDF fusion and Kinect noise on synthetic 640x480 depth images; prints JSON.

    .venv/bin/python bench/bench_tsdf.py [--views 8] [--repeats 3]

Figures: ms per fused view (median over all views of all repeats) for
cpn_data.tsdf.TSDFVolume on the CPU (default: one fusion thread; also with
torch's own thread count) and on CUDA when torch sees a GPU, on the default
128x128x96 grid, and, when open3d is importable (an optional bench-only extra:
``pip install open3d``), open3d's legacy ``UniformTSDFVolume`` on the same
depth images. UniformTSDFVolume is cubic only, so the side-by-side ratio is
taken on a 128^3 grid for both. The contenders are timed interleaved, view by
view, so that load from other processes on a shared machine hits all alike;
``ratio_median_paired`` is the median of the per-view ratios. kinect_noise ms
per image too. Depth images are ray-cast analytically (table plane + spheres)
from cameras drawn like ``cpn make-scenes`` draws them.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpn_data.camera import intrinsics_from_fov, sample_views  # noqa: E402
from cpn_data.config import SceneConfig, TsdfConfig  # noqa: E402
from cpn_data.geometry import invert_transform  # noqa: E402
from cpn_data.noise import kinect_noise  # noqa: E402
from cpn_data.tsdf import TSDFVolume  # noqa: E402

# Synthetic scene: spheres (centre offset from the workspace centre on the table, radius), metres.
SPHERES = [((0.0, 0.0, 0.05), 0.05), ((0.08, -0.05, 0.03), 0.03), ((-0.07, 0.06, 0.04), 0.04)]
OPEN3D_DEPTH_TRUNC = 3.0  # open3d drops depth beyond this (m); above every depth here


def ray_cast(K, T_cam_world, width, height, centre) -> np.ndarray:
    """(H, W) float32 metric depth of the table plane z = 0 and SPHERES, analytically."""
    T_world_cam = invert_transform(T_cam_world)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)  # z = 1
    rays = rays_cam @ T_world_cam[:3, :3].T  # world directions, camera z component 1
    eye = T_world_cam[:3, 3]
    best = np.full(u.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = -eye[2] / rays[..., 2]
    best = np.where(t_plane > 0, t_plane, best)
    for offset, radius in SPHERES:
        c = np.asarray(centre) * (1, 1, 0) + offset
        oc = eye - c
        a = np.sum(rays * rays, -1)
        b = 2 * rays @ oc
        q = oc @ oc - radius ** 2
        disc = b * b - 4 * a * q
        t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        best = np.where((disc > 0) & (t > 0) & (t < best), t, best)
    return np.where(np.isfinite(best), best, 0).astype(np.float32)


def cpn_fuser(cfg, shape, K, device, **kwargs):
    """(reset, integrate(depth, T)) of a cpn TSDFVolume."""
    vol = TSDFVolume(cfg.origin, shape, cfg.voxel_size, cfg.truncation, device=device, weight_cap=cfg.weight_cap,
                     **kwargs)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def integrate(depth, T):
        vol.integrate(depth, K, T)
        sync()
    return vol.reset, integrate


def open3d_fuser(cfg, resolution, K, size):
    """(reset, integrate(depth, T)) of open3d's UniformTSDFVolume, or None and the reason it is missing."""
    try:
        import open3d as o3d
    except Exception as exc:  # noqa: BLE001 - any import failure means "not available"
        return None, f"open3d not importable: {type(exc).__name__}: {exc}"
    integration = o3d.pipelines.integration
    w, h = size
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    color = o3d.geometry.Image(np.zeros((h, w, 3), np.uint8))
    state = {}
    images = {}

    def reset():
        state["vol"] = integration.UniformTSDFVolume(resolution * cfg.voxel_size, resolution, cfg.truncation,
                                                     integration.TSDFVolumeColorType.NoColor,
                                                     np.asarray(cfg.origin, dtype=np.float64).reshape(3, 1))

    def rgbd(depth):  # built once per image, outside the timed call
        key = id(depth)
        if key not in images:
            images[key] = o3d.geometry.RGBDImage.create_from_color_and_depth(
                color, o3d.geometry.Image(np.ascontiguousarray(depth)), depth_scale=1.0,
                depth_trunc=OPEN3D_DEPTH_TRUNC, convert_rgb_to_intensity=False)
        return images[key]

    def integrate(image, T):
        state["vol"].integrate(image, intr, T)
    reset()
    return (reset, integrate, rgbd), o3d.__version__


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    tsdf_cfg, scene_cfg = TsdfConfig(), SceneConfig()
    size = (scene_cfg.width, scene_cfg.height)
    K = intrinsics_from_fov(*size, scene_cfg.fov_y)
    centre = np.asarray(tsdf_cfg.origin) + 0.5 * np.asarray(tsdf_cfg.size)
    rng = np.random.default_rng(args.seed)
    extrinsics = sample_views(rng, centre, scene_cfg.radius, scene_cfg.polar, args.views)
    depths = [ray_cast(K, T, *size, centre) for T in extrinsics]
    cube = (tsdf_cfg.shape[0],) * 3  # UniformTSDFVolume is cubic
    grid_name, cube_name = "x".join(map(str, tsdf_cfg.shape)), "x".join(map(str, cube))

    # Contenders, timed interleaved view by view so that load from other processes hits all alike.
    fusers = {
        f"cpn_cpu/{grid_name}": cpn_fuser(tsdf_cfg, tsdf_cfg.shape, K, "cpu"),
        f"cpn_cpu/{cube_name}": cpn_fuser(tsdf_cfg, cube, K, "cpu"),
        f"cpn_cpu_torch_threads/{grid_name}": cpn_fuser(tsdf_cfg, tsdf_cfg.shape, K, "cpu", cpu_threads=None),
    }
    if torch.cuda.is_available():
        fusers[f"cpn_cuda/{grid_name}"] = cpn_fuser(tsdf_cfg, tsdf_cfg.shape, K, "cuda")
    o3d_fuser, o3d_info = open3d_fuser(tsdf_cfg, cube[0], K, size)
    inputs = {name: depths for name in fusers}
    if o3d_fuser is not None:
        o3d_reset, o3d_integrate, o3d_rgbd = o3d_fuser
        fusers[f"open3d/{cube_name}"] = (o3d_reset, o3d_integrate)
        inputs[f"open3d/{cube_name}"] = [o3d_rgbd(d) for d in depths]
    for name, (_, integrate) in fusers.items():  # warm-up
        integrate(inputs[name][0], extrinsics[0])
    times = {name: [] for name in fusers}
    for _ in range(args.repeats):
        for reset, _ in fusers.values():
            reset()
        for i, T in enumerate(extrinsics):
            for name, (_, integrate) in fusers.items():
                t0 = time.perf_counter()
                integrate(inputs[name][i], T)
                times[name].append(time.perf_counter() - t0)
    ms = {name: float(np.median(t) * 1e3) for name, t in times.items()}

    def pick(prefix):
        found = {k.split("/", 1)[1]: v for k, v in ms.items() if k.startswith(prefix + "/")}
        return found or None

    result = {
        "image": list(size), "views": args.views, "repeats": args.repeats,
        "machine": {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "torch": torch.__version__, "python": platform.python_version(),
                    "load_average_1min": os.getloadavg()[0]},
        "cpn_cpu_ms": pick("cpn_cpu"),  # one fusion thread (cpn_data.tsdf.CPU_FUSION_THREADS)
        "cpn_cpu_torch_threads_ms": pick("cpn_cpu_torch_threads"),
        "cpn_cuda_ms": pick("cpn_cuda"),
    }
    if torch.cuda.is_available():
        result["cuda_device"] = torch.cuda.get_device_name()
    if o3d_fuser is None:
        result["open3d"] = None
        result["open3d_reason"] = o3d_info
    else:
        o3d_key, cpn_key = f"open3d/{cube_name}", f"cpn_cpu/{cube_name}"
        paired = np.asarray(times[cpn_key]) / np.asarray(times[o3d_key])
        result["open3d"] = {"version": o3d_info, "grid": cube_name, "ms": ms[o3d_key],
                            "ratio_cpn_over_open3d": ms[cpn_key] / ms[o3d_key],
                            "ratio_median_paired": float(np.median(paired))}
    noise_times = []
    for d in depths * args.repeats:
        t0 = time.perf_counter()
        kinect_noise(d, K, rng)
        noise_times.append(time.perf_counter() - t0)
    result["kinect_noise_ms"] = float(np.median(noise_times) * 1e3)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
