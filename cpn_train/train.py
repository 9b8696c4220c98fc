"""The training loop of ``cpn train``: one process, or one per GPU under ``torchrun``.

    train(cfg, data, run)  ->  RUN/checkpoints/{last,best}.pt, RUN/metrics.jsonl, RUN/curves.png

Under ``torchrun`` (WORLD_SIZE > 1) the same code runs in every process:
DistributedDataParallel averages the gradients, each process loads its share
of every batch (DistributedSampler, also used with one process), validation
is split over the processes and gathered, and only rank 0 writes files.
``cfg.train.batch_size`` is the batch of one step over all processes.
"""
from __future__ import annotations

import dataclasses
import gc
import hashlib
import json
import math
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Subset
from torch.utils.data.distributed import DistributedSampler
from tqdm import tqdm

from cpn_data.batch import write_text_atomic
from cpn_data.config import Config, TsdfConfig, config_from_dict, fill_added, settings_diff
from cpn_data.errors import ConfigError, CpnError, InputError
from cpn_data.objects import held_out_names
from cpn_data.store import read_scene, scene_object_names
from cpn_train.checkpoint import (add_inputs, add_quality_head, load_checkpoint, load_weights, model_config,
                                  save_checkpoint, unwrap)
from cpn_train.dataset import SceneVolumes, scene_files, split_scenes
from cpn_train.hand_fit import HandFit
from cpn_train.metrics import json_safe, natural_and_balanced, plot_curves
from cpn_train.model import CPN
from cpn_train.symmetry import SYMMETRIES, augment_batch


def _device(name: str | None) -> torch.device:
    if name is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda"):
        raise CpnError(f"--device must be cpu or cuda, got '{name}'")
    if name == "cuda" and not torch.cuda.is_available():
        raise CpnError("--device cuda: no CUDA device is available")
    return torch.device(name)


def _data_grid(path: Path, tsdf: TsdfConfig) -> TsdfConfig:
    """The TSDF settings of the training data: the scene's stored settings, its grid attributes and shape."""
    scene = read_scene(path)
    stored = scene.config.get("tsdf") if isinstance(scene.config, dict) else None
    if isinstance(stored, dict):
        try:
            tsdf = config_from_dict({"tsdf": stored}).tsdf
        except ConfigError:
            pass  # settings of another version; the grid attributes below still hold
    return dataclasses.replace(tsdf, shape=tuple(int(n) for n in scene.shape), voxel_size=scene.voxel_size,
                               origin=tuple(float(v) for v in scene.origin), truncation=scene.truncation)


def _rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(legacy=False),
             "python": random.getstate()}
    state["numpy"]["state"]["key"] = state["numpy"]["state"]["key"].tolist()  # plain values: weights_only loads
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    numpy_state = dict(state["numpy"], state=dict(state["numpy"]["state"]))
    numpy_state["state"]["key"] = np.asarray(numpy_state["state"]["key"], dtype=np.uint32)
    np.random.set_state(numpy_state)
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _metric_rows(path: Path) -> list[dict]:
    """Rows of metrics.jsonl; a line cut short by a killed run is dropped (the epoch is redone)."""
    rows = []
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a metrics log (not UTF-8 text); move it away to train this run again") from None
    for line in text.splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "epoch" in row:
            rows.append(row)
    return rows


def _loader_error(exc: CpnError) -> CpnError:
    """``exc`` as one line: a CpnError raised in a DataLoader worker process (a bad scene found while loading it)
    comes back with the worker's traceback in its message, whose last line is the error itself."""
    text = str(exc).strip()
    if "DataLoader worker" not in text:
        return exc
    last = text.splitlines()[-1]  # "cpn_data.errors.InputError: <message>"
    return type(exc)(last.split(": ", 1)[1] if ": " in last else last)


def weights_digest(model: torch.nn.Module) -> str:
    """sha256 of the weights (names and bytes in state_dict order): equal digests, equal weights."""
    h = hashlib.sha256()
    for name, value in unwrap(model).state_dict().items():
        h.update(name.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _loader(dataset, batch: int, workers: int, sampler=None, cuda: bool = False) -> DataLoader:
    return DataLoader(dataset, batch_size=batch, sampler=sampler, shuffle=False, num_workers=workers,
                      pin_memory=cuda, drop_last=False)


def _hand_fit(batch: dict, device: torch.device) -> torch.Tensor | None:
    """A batch's (B, P, 3) hand-fit numbers on ``device``, or None for a model without the input."""
    return batch["hand_fit"].to(device, non_blocking=True) if "hand_fit" in batch else None


def step_loss(net, tsdf: torch.Tensor, pairs: torch.Tensor, labels: torch.Tensor, fit: torch.Tensor | None,
              pos_weight: torch.Tensor, which: torch.Tensor | None = None, consistency: float = 0.0,
              amp_dtype=None, quality: torch.Tensor | None = None,
              quality_loss: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss of one training step and the (B, P) logits of the batch as given.

    tsdf: (B, 1, nx, ny, nz); pairs: (B, P, 2, 3) voxel coordinates; labels:
    (B, P) targets in [0, 1] (0/1, or graded: ``train.graded_positives``); fit: (B, P, 3) hand-fit numbers or None. Plain (``which`` None):
    the BCE of the logits. With ``which`` (B,) the batch is scored a second
    time with sample b under ``SYMMETRIES[which[b]]`` (one forward pass over
    both views, ``train.symmetry_views`` = 2): the loss is the mean BCE of the
    two views, plus ``consistency`` times the mean squared difference of their
    scores (sigmoids) for the same pairs. With ``quality_loss`` > 0, ``quality`` (B, P) holds each pair's
    antipodal quality on the clean TSDF and the BCE of the quality head against it, times ``quality_loss``,
    joins the loss (``train.quality_loss``).
    """
    B = len(tsdf)
    with_quality = quality_loss > 0
    if with_quality and quality is None:
        raise ValueError("step_loss: quality_loss needs the pairs' quality")
    if which is not None:
        tsdf2, pairs2 = augment_batch(tsdf, pairs, which)
        tsdf, pairs = torch.cat([tsdf, tsdf2]), torch.cat([pairs, pairs2])
        fit = None if fit is None else torch.cat([fit, fit])  # the hand-fit numbers keep under the symmetries
        labels = torch.cat([labels, labels])
        quality = None if quality is None else torch.cat([quality, quality])
    elif consistency > 0:
        raise ValueError("step_loss: consistency needs a second view (which)")
    with torch.autocast(tsdf.device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
        out = net(tsdf, pairs, fit, with_quality=True) if with_quality else (net(tsdf, pairs, fit),)
    logits = out[0].float()  # (B or 2B, P)
    loss = F.binary_cross_entropy_with_logits(logits, labels, pos_weight=pos_weight)
    if with_quality:
        loss = loss + quality_loss * F.binary_cross_entropy_with_logits(out[1].float(), quality)
    if consistency > 0:
        scores = torch.sigmoid(logits)
        loss = loss + consistency * (scores[:B] - scores[B:]).pow(2).mean()
    return loss, logits[:B]


def other_symmetries(count: int, generator: torch.Generator) -> torch.Tensor:
    """(count,) indices into SYMMETRIES, uniform over the 7 that are not the identity."""
    return torch.randint(1, len(SYMMETRIES), (count,), generator=generator)


@torch.no_grad()
def evaluate(model: CPN, loader: DataLoader, device: torch.device, amp_dtype, pos_weight: float) -> dict:
    """Validation metrics of ``model`` over ``loader`` (every labelled pair of each volume), gathered over
    all processes: the plain keys at the data's class balance, ``balanced_*`` on a balanced resample."""
    model.eval()
    volumes = []  # (sample index, logits, labels) per volume: sorted below, so any process count gives one order
    for batch in loader:
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            out = model(batch["tsdf"].to(device, non_blocking=True), batch["pairs"].to(device, non_blocking=True),
                        _hand_fit(batch, device))
        for i, index in enumerate(batch["index"].tolist()):
            volumes.append((index, out[i].float().cpu().numpy(), batch["labels"][i].numpy()))
    if dist.is_initialized():
        parts = [None] * dist.get_world_size()
        dist.all_gather_object(parts, volumes)
        volumes = [v for part in parts for v in part]
    volumes.sort(key=lambda v: v[0])
    logits = np.concatenate([v[1] for v in volumes]) if volumes else np.zeros(0)
    labels = np.concatenate([v[2] for v in volumes]) if volumes else np.zeros(0)
    return natural_and_balanced(logits, labels, pos_weight)


# What best.pt is chosen by: validation AP over every labelled pair (the data's own class balance).
BEST_METRIC = "val_ap_all_pairs"

# Settings a resumed run may change: the total epochs, and DataLoader processes (they do not change the result).
RESUMABLE = ("train.epochs", "train.num_workers")


def _resume_state(last_path: Path, cfg: Config, data: dict) -> dict:
    """last.pt of a run to continue; InputError if it holds no training state, other settings or other
    scene files (``data``: :func:`data_digest` of the files given now)."""
    state = load_checkpoint(last_path)
    if "train_state" not in state:
        raise InputError(f"{last_path}: holds a model but no training state (a best.pt or a shipped model copied "
                         f"there?), so --resume cannot continue it; to fine-tune a model, start a new --run "
                         f"with --init PT")
    train_config = dict(state["train_state"].get("train_config", {}))
    stored = fill_added({"model": state["config"]["model"], "train": train_config})
    # runs from before symmetry_views had one view, or two with the consistency term (which came with them)
    stored["train"].setdefault("symmetry_views", 2 if stored["train"]["consistency"] > 0 else 1)
    diff = settings_diff(stored, {"model": dataclasses.asdict(cfg.model), "train": dataclasses.asdict(cfg.train)},
                         ignore=RESUMABLE)
    if diff:
        raise ConfigError(f"{last_path}: the run was made with other settings: {'; '.join(diff)}; resume it with "
                          f"its own settings (RUN/config.json) or start a new --run")
    stored_data = state["train_state"].get("data")
    if stored_data is not None and stored_data != data:
        raise ConfigError(f"{last_path}: the run was trained on other scene files ({stored_data['scenes']} scenes "
                          f"then, {data['scenes']} now); resume it with the same --data or start a new --run")
    return state


def data_digest(files: list[Path]) -> dict:
    """{"scenes": count, "sha256": digest of the sorted file names}: which scenes a run trains on
    (names, not paths, so a moved data folder still resumes)."""
    names = sorted(f"{f.parent.parent.name if f.parent.name == 'scenes' else f.parent.name}/{f.name}" for f in files)
    return {"scenes": len(names), "sha256": hashlib.sha256("\n".join(names).encode()).hexdigest()}


def _init_state(init: Path, tsdf_cfg: TsdfConfig) -> dict:
    """A model checkpoint to start from; InputError if its grid spacing is not the training data's."""
    state = load_checkpoint(init)
    _, init_tsdf = model_config(state, init)
    if not math.isclose(init_tsdf.voxel_size, tsdf_cfg.voxel_size, rel_tol=1e-6):
        raise InputError(f"--init {init}: trained on {init_tsdf.voxel_size} m voxels, the data has "
                         f"{tsdf_cfg.voxel_size} m")
    return state


def train(cfg: Config, data: Path | list[Path], run: Path, resume: bool = False, device: str | None = None,
          init: Path | None = None) -> dict:
    """Train the CPN on ``data`` (a folder with scenes/*.h5, or the scenes folder, or a list of them) into ``run``.

    Writes RUN/config.json, RUN/checkpoints/{last,best}.pt (best by validation
    average precision), RUN/metrics.jsonl (one line per epoch), RUN/curves.png.
    ``resume`` continues from RUN/checkpoints/last.pt (with the settings it
    was made with; only ``RESUMABLE`` may change). ``init``: a model
    checkpoint whose network (settings and weights) a new run starts from,
    with a fresh optimizer; a network without the pair-geometry or hand-fit input
    gains it (zero weights: :func:`cpn_train.checkpoint.add_inputs`) when
    ``model.pair_geometry`` or ``model.hand_fit`` asks for it. Returns a summary dict.
    """
    t_start = time.perf_counter()
    tc = cfg.train
    run = Path(run)
    ckpt_dir = run / "checkpoints"
    last_path, best_path, metrics_path = ckpt_dir / "last.pt", ckpt_dir / "best.pt", run / "metrics.jsonl"
    if last_path.exists() and not resume:
        raise CpnError(f"{run}: holds a training run already; pass --resume to continue it or pick another --run")
    if init is not None and last_path.exists():
        raise CpnError(f"--init {init}: {run} holds a training run already; --init starts a new run (pick another "
                       f"--run, or --resume without --init)")
    dev = _device(device)

    # data: split by scene; every file is checked here, before any process group exists
    files = scene_files(data)
    train_files, val_files = split_scenes(files, tc.val_fraction)
    tsdf_cfg = _data_grid(files[0], cfg.tsdf)
    if tc.symmetry_views > 1 and tsdf_cfg.shape[0] != tsdf_cfg.shape[1]:
        raise ConfigError(f"train.symmetry_views = {tc.symmetry_views} needs a grid square in x and y (its views are "
                          f"90-degree turns), the data's is {tsdf_cfg.shape[0]} x {tsdf_cfg.shape[1]}")
    train_set = SceneVolumes(train_files, tc.pairs_per_volume, tc.augment, tc.seed, tsdf_cfg.shape,
                             tc.natural_fraction, tc.graded_positives, (cfg.tsdf.smooth_kernel, cfg.tsdf.smooth_sigma2),
                             quality=tc.quality_loss > 0)
    val_set = SceneVolumes(val_files or train_files, None, False, tc.seed, tsdf_cfg.shape)  # every pair
    leaked = [f for f in files if held_out_names(scene_object_names(f))]
    digest = data_digest(files)

    # processes: torchrun sets WORLD_SIZE, RANK and LOCAL_RANK
    world = int(os.environ.get("WORLD_SIZE", "1"))
    own_group = world > 1 and not dist.is_initialized()
    if world > 1:
        if dev.type == "cuda":
            dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(dev)
        if own_group:
            dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    rank = dist.get_rank() if dist.is_initialized() else 0
    main = rank == 0
    try:
        # model, optimizer, schedule; a resumed run takes all of them from last.pt
        state = _resume_state(last_path, cfg, digest) if resume and last_path.exists() else None
        start_from = state or (_init_state(Path(init), tsdf_cfg) if init is not None else None)
        model_cfg = model_config(start_from, init or last_path)[0] if start_from else cfg.model
        if init is not None and not state:  # inputs the profile asks for and the model lacks
            weights, model_cfg = add_inputs(start_from["model"], model_cfg, cfg.model.pair_geometry, cfg.model.hand_fit,
                                            cfg.model.pair_normals, cfg.model.hand_fit_clearances)
            weights, model_cfg = add_quality_head(weights, model_cfg, cfg.model.quality_head)
            start_from = {**start_from, "model": weights}
        torch.manual_seed(tc.seed)
        model = CPN(model_cfg).to(dev)
        if model_cfg.hand_fit:
            train_set.hand_fit = val_set.hand_fit = HandFit.of_model(model_cfg, cfg)
        optimizer = torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=tc.lr_decay)
        amp_dtype = None
        if dev.type == "cuda" and tc.amp:
            amp_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        scaler = torch.amp.GradScaler(dev.type, enabled=amp_dtype == torch.float16)
        start, best, rows = 0, -float("inf"), []
        if start_from:
            load_weights(model, start_from, init or last_path)
        if state:
            ts = state["train_state"]
            optimizer.load_state_dict(ts["optimizer"])
            scheduler.load_state_dict(ts["scheduler"])
            scaler.load_state_dict(ts["scaler"])
            _set_rng_state(ts["rng"])
            start = int(state["epoch"])
            # a run from before validation scored every pair kept a balanced AP as its best: start afresh
            best = float(ts["best"]) if ts.get("best_metric") == BEST_METRIC else -float("inf")
            if metrics_path.exists():
                rows = [r for r in _metric_rows(metrics_path) if r["epoch"] <= start]
        unused = model_cfg.quality_head and tc.quality_loss == 0  # a quality head the loss does not train
        net = DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None,
                                      find_unused_parameters=unused) if dist.is_initialized() else model

        per_rank = max(1, tc.batch_size // world)
        sampler = DistributedSampler(train_set, num_replicas=world, rank=rank, shuffle=True, seed=tc.seed)
        val_loader = _loader(Subset(val_set, range(rank, len(val_set), world)), 1, tc.num_workers,
                             cuda=dev.type == "cuda")  # one volume per step: pair counts differ
        pos_weight = torch.tensor(tc.pos_weight, device=dev)
        if main:
            run.mkdir(parents=True, exist_ok=True)
            write_text_atomic(run / "config.json", json.dumps(
                cfg.to_dict() | {"model": dataclasses.asdict(model_cfg), "tsdf": dataclasses.asdict(tsdf_cfg)},
                indent=1))
            write_text_atomic(metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
            if not val_files:
                tqdm.write(f"note: {len(files)} scene(s), none held out: validating on the training scenes",
                           file=sys.stderr)
            if leaked:
                tqdm.write(f"warning: {len(leaked)} scene(s) hold procedural-test objects, the set the figures "
                           f"are reported on (first: {leaked[0]}); keep them out of training", file=sys.stderr)
        metrics = rows[-1] if rows else {}

        for epoch in range(start, tc.epochs):
            # one pass over the training scenes
            t0 = time.perf_counter()
            sampler.set_epoch(epoch)
            train_set.set_epoch(epoch)
            net.train()
            loss_sum, correct, seen = 0.0, 0, 0
            bar = tqdm(_loader(train_set, per_rank, tc.num_workers, sampler, dev.type == "cuda"),
                       desc=f"epoch {epoch + 1}/{tc.epochs}", disable=not main, leave=False)
            views = torch.Generator().manual_seed(tc.seed * 100_003 + epoch * 1_009 + rank)  # the second views
            for batch in bar:
                tsdf = batch["tsdf"].to(dev, non_blocking=True)  # (B, 1, nx, ny, nz)
                pairs = batch["pairs"].to(dev, non_blocking=True)  # (B, P, 2, 3)
                labels = batch["labels"].to(dev, non_blocking=True)  # (B, P) 0/1
                targets = batch["targets"].to(dev, non_blocking=True) if "targets" in batch else labels  # graded
                which = other_symmetries(len(tsdf), views) if tc.symmetry_views == 2 else None
                quality = batch["quality"].to(dev, non_blocking=True) if "quality" in batch else None
                loss, logits = step_loss(net, tsdf, pairs, targets, _hand_fit(batch, dev), pos_weight, which,
                                         tc.consistency, amp_dtype, quality, tc.quality_loss)
                value = loss.item()
                diverged = not np.isfinite(value)
                if dist.is_initialized():  # every rank stops, or the others would wait in backward's all-reduce
                    flag = torch.tensor([float(diverged)], device=dev)
                    dist.all_reduce(flag)
                    diverged = bool(flag.item())
                if diverged:  # stop before the weights take it: the checkpoints keep the last epoch
                    if dist.is_initialized():  # every rank is here (the flag is shared): the last collective
                        dist.barrier()  # is a barrier, as in a finished run, not the flag's all-reduce
                    raise CpnError(f"training diverged: a loss that is not finite (NaN or inf) in epoch {epoch + 1}; "
                                   f"{run} keeps the checkpoints of the epochs before it (try a lower train.lr)")
                optimizer.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scaler.step(optimizer)
                scaler.update()
                loss_sum += value * len(tsdf)
                correct += int(((logits > 0) == (labels > 0.5)).sum())
                seen += len(tsdf)
                bar.set_postfix(loss=f"{loss_sum / seen:.4f}")
            scheduler.step()
            t_train = time.perf_counter() - t0

            # validation, gathered over all processes
            val = evaluate(unwrap(net), val_loader, dev, amp_dtype, tc.pos_weight)
            totals = torch.tensor([loss_sum, correct, seen], dtype=torch.float64, device=dev)
            if dist.is_initialized():
                dist.all_reduce(totals)
            metrics = {"epoch": epoch + 1, "train_loss": totals[0].item() / max(totals[2].item(), 1),
                       "train_accuracy": totals[1].item() / max(totals[2].item() * tc.pairs_per_volume, 1),
                       **{f"val_{k}": v for k, v in val.items()}, "lr": optimizer.param_groups[0]["lr"],
                       "samples_per_s": totals[2].item() / t_train, "seconds": time.perf_counter() - t0}
            metrics = json_safe(metrics)
            score = val["ap"] if np.isfinite(val["ap"]) else -val["loss"]
            is_best, best = score > best, max(best, score)

            # checkpoints and records, written once (rank 0)
            if main:
                if is_best:
                    save_checkpoint(best_path, net, tsdf_cfg, epoch + 1, metrics)
                train_state = {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                               "scaler": scaler.state_dict(), "rng": _rng_state(), "best": best,
                               "best_metric": BEST_METRIC, "data": digest,
                               "train_config": dataclasses.asdict(tc)}
                save_checkpoint(last_path, net, tsdf_cfg, epoch + 1, metrics, train_state)
                rows.append(metrics)
                with metrics_path.open("a") as f:
                    f.write(json.dumps(metrics) + "\n")
                plot_curves(rows, run / "curves.png")
                tqdm.write(f"epoch {epoch + 1}/{tc.epochs}: train loss {metrics['train_loss']:.4f}, "
                           f"val loss {val['loss']:.4f}, acc {val['accuracy']:.3f}, AP {val['ap']:.3f} "
                           f"(balanced: acc {val['balanced_accuracy']:.3f}, AP {val['balanced_ap']:.3f})",
                           file=sys.stderr)

        if dist.is_initialized():
            dist.barrier()
        return {"run": str(run), "epochs": metrics.get("epoch", start), "last": metrics,
                "best_checkpoint": str(best_path), "last_checkpoint": str(last_path),
                "train_scenes": len(train_files), "val_scenes": len(val_files), "train_samples": len(train_set),
                "val_samples": len(val_set), "device": str(dev), "world_size": world, "rank": rank,
                "weights_sha256": weights_digest(net), "seconds": round(time.perf_counter() - t_start, 2)}
    except CpnError as exc:
        raise _loader_error(exc) from None
    finally:
        if own_group:
            # the wrapper holds the group: with it gone the group's gloo threads end here, not while the
            # interpreter exits (where one still releasing a tensor of the last collective aborts the process)
            net = loss = logits = flag = None  # noqa: F841
            gc.collect()
            dist.destroy_process_group()
