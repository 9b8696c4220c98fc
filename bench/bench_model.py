"""Benchmark of the CPN: forward ms per volume and training samples per second; prints JSON.

    .venv/bin/python bench/bench_model.py [--repeats 5] [--train-steps 3] [--profiles default paper]

For each profile (configs/<name>.toml) on the profile's TSDF grid (128 x 128 x
96) with ``train.pairs_per_volume`` pairs (2048 default, 512 paper): the median and best wall-clock
ms of one forward of one volume on the CPU with torch's default thread count
and with one thread, and the CPU time of the one-thread forward (a figure that
other jobs on the machine hardly disturb; the load average is printed beside
it: on a shared machine two threads can be slower than one). Training
samples/s: forward, backward and Adam step on a batch of ``train.batch_size``
volumes (the default profile on the CPU, with its one-thread CPU ms per
sample; both profiles on CUDA). When
torch.cuda.is_available(), the same forward on the GPU in float32 and under
bfloat16 autocast (the training's mixed precision). A profile with
``model.hand_fit`` gets random hand-fit numbers as the network's third
input; ``hand_fit_ms_median`` times computing them (:class:`cpn_train.hand_fit.HandFit`)
for the forward's pairs on the random TSDF, on the CPU.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cpn_data.config import PROJECT_ROOT, load_config  # noqa: E402
from cpn_data.grid import Grid  # noqa: E402
from cpn_train.hand_fit import HandFit  # noqa: E402
from cpn_train.model import CPN, hand_fit_features  # noqa: E402


def _inputs(cfg, batch: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """(B, 1, nx, ny, nz) TSDF in [-1, 1], (B, P, 2, 3) voxel pairs, (B, P, 3) hand-fit shares or None
    (a profile without ``model.hand_fit``), (B, P) labels; all random."""
    g = torch.Generator().manual_seed(0)
    shape = cfg.tsdf.shape
    P = cfg.train.pairs_per_volume
    tsdf = torch.rand(batch, 1, *shape, generator=g) * 2 - 1  # (B, 1, nx, ny, nz)
    pairs = torch.rand(batch, P, 2, 3, generator=g) * (torch.tensor(shape, dtype=torch.float32) - 1)  # (B, P, 2, 3)
    fit = torch.rand(batch, P, hand_fit_features(cfg.model), generator=g).to(device) if cfg.model.hand_fit else None
    labels = (torch.rand(batch, P, generator=g) < 0.5).float()
    return tsdf.to(device), pairs.to(device), fit, labels.to(device)


def _times(fn, repeats: int, warmup: int, clock=time.perf_counter, sync=lambda: None) -> list[float]:
    for _ in range(warmup):
        fn()
    sync()
    out = []
    for _ in range(repeats):
        t = clock()
        fn()
        sync()
        out.append((clock() - t) * 1000)
    return out


def forward_cpu(cfg, repeats: int) -> dict:
    model = CPN(cfg.model).eval()
    tsdf, pairs, fit, _ = _inputs(cfg, 1, "cpu")
    threads = torch.get_num_threads()
    out = {"threads": threads}
    with torch.inference_mode():
        wall = _times(lambda: model(tsdf, pairs, fit), repeats, 1)
        out |= {"forward_ms_median": round(statistics.median(wall), 1), "forward_ms_min": round(min(wall), 1)}
        torch.set_num_threads(1)
        try:
            wall1 = _times(lambda: model(tsdf, pairs, fit), repeats, 1)
            cpu1 = _times(lambda: model(tsdf, pairs, fit), max(3, repeats // 2), 0, clock=time.process_time)
        finally:
            torch.set_num_threads(threads)
        if cfg.model.hand_fit:
            hand_fit = HandFit.of_model(cfg.model, cfg)
            grid = Grid.from_config(cfg.tsdf)
            t = _times(lambda: hand_fit(tsdf[0, 0], grid, pairs[0]), repeats, 1)
            out["hand_fit_ms_median"] = round(statistics.median(t), 1)
    return out | {"forward_ms_median_1thread": round(statistics.median(wall1), 1),
                  "forward_ms_min_1thread": round(min(wall1), 1),
                  "forward_cpu_ms_1thread": round(statistics.median(cpu1), 1)}


def forward_cuda(cfg, repeats: int) -> dict:
    model = CPN(cfg.model).cuda().eval()
    tsdf, pairs, fit, _ = _inputs(cfg, 1, "cuda")
    out = {}
    with torch.inference_mode():
        for name, dtype in (("float32", None), ("bfloat16_autocast", torch.bfloat16)):
            def fwd():
                with torch.autocast("cuda", dtype=dtype, enabled=dtype is not None):
                    model(tsdf, pairs, fit)
            t = _times(fwd, repeats, 5, sync=torch.cuda.synchronize)
            out[f"forward_ms_median_{name}"] = round(statistics.median(t), 2)
            out[f"forward_ms_min_{name}"] = round(min(t), 2)
    return out


def train_rate(cfg, device: str, steps: int) -> dict:
    torch.manual_seed(0)
    model = CPN(cfg.model).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    B = cfg.train.batch_size
    tsdf, pairs, fit, labels = _inputs(cfg, B, device)
    amp = torch.bfloat16 if device == "cuda" else None
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def step():
        with torch.autocast(device, dtype=amp, enabled=amp is not None):
            logits = model(tsdf, pairs, fit)
        loss = F.binary_cross_entropy_with_logits(logits.float(), labels)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t = _times(step, steps, 1, sync=sync)
    out = {"batch": B, "step_ms_median": round(statistics.median(t), 1),
           "samples_per_s": round(B / (statistics.median(t) / 1000), 2)}
    if device == "cuda":
        out["max_memory_gib"] = round(torch.cuda.max_memory_allocated() / 2 ** 30, 2)
    else:  # CPU seconds of work per sample on one thread, hardly disturbed by other jobs
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            cpu1 = _times(step, 1, 0, clock=time.process_time)
        finally:
            torch.set_num_threads(threads)
        out["cpu_ms_per_sample_1thread"] = round(cpu1[0] / B, 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed forwards per figure (CPU)")
    ap.add_argument("--train-steps", type=int, default=3, help="timed training steps (CPU)")
    ap.add_argument("--profiles", nargs="+", default=["default", "paper"])
    args = ap.parse_args()
    cfgs = {name: load_config(PROJECT_ROOT / "configs" / f"{name}.toml") for name in args.profiles}
    result = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                          "torch": torch.__version__, "load_average": [round(v, 2) for v in os.getloadavg()]},
              "profiles": {}}
    for name, cfg in cfgs.items():
        model = CPN(cfg.model)
        entry = {"grid": list(cfg.tsdf.shape), "pairs": cfg.train.pairs_per_volume,
                 "params": sum(p.numel() for p in model.parameters()), "feature_dim": cfg.model.feature_dim,
                 "output_stride": cfg.model.output_stride, "cpu": forward_cpu(cfg, args.repeats)}
        if name == "default":
            entry["cpu"]["train"] = train_rate(cfg, "cpu", args.train_steps)
        if torch.cuda.is_available():
            entry["cuda"] = forward_cuda(cfg, 50) | {"train": train_rate(cfg, "cuda", 10),
                                                     "device": torch.cuda.get_device_name()}
        result["profiles"][name] = entry
        print(f"{name}: done", file=sys.stderr, flush=True)
    result["machine"]["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
