"""Self-contained checkpoints: weights, model and TSDF settings, epoch, metrics.

A checkpoint (DESIGN.md section 4) is a dict saved with ``torch.save``::

    {"format_version": 1,
     "model": state_dict (CPU tensors),
     "config": {"model": ModelConfig fields, "tsdf": TsdfConfig fields},
     "epoch": completed epochs,
     "metrics": validation metrics of that epoch,
     "train_state": optimizer, scheduler, scaler, RNG states (last.pt only; for --resume)}

It holds only tensors and plain Python values, so it loads with
``torch.load(weights_only=True)`` and never needs the training config file.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch

from cpn_data.config import ModelConfig, TsdfConfig, config_from_dict
from cpn_data.errors import ConfigError, InputError
from cpn_train.model import CPN, HAND_FIT_FEATURES, NORMAL_FEATURES

CHECKPOINT_FORMAT = 1


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The CPN inside a DistributedDataParallel wrapper (or the model itself)."""
    return model.module if hasattr(model, "module") else model


def save_checkpoint(path: Path, model: torch.nn.Module, tsdf_cfg: TsdfConfig, epoch: int, metrics: dict,
                    train_state: dict | None = None) -> None:
    """Write a checkpoint to ``path`` (via a temporary file, renamed when complete)."""
    net = unwrap(model)
    state = {
        "format_version": CHECKPOINT_FORMAT,
        "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
        "config": {"model": dataclasses.asdict(net.cfg), "tsdf": dataclasses.asdict(tsdf_cfg)},
        "epoch": int(epoch),
        "metrics": dict(metrics),
    }
    if train_state is not None:
        state["train_state"] = train_state
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, device: str | torch.device = "cpu") -> dict:
    """The raw checkpoint dict; InputError naming the file if it is missing or not a cpn checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint file not found")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises many kinds for a damaged file
        raise InputError(f"{path}: not a readable checkpoint ({exc.__class__.__name__})") from None
    if not isinstance(state, dict) or not {"model", "config", "epoch"} <= set(state):
        raise InputError(f"{path}: not a cpn checkpoint (needs 'model', 'config', 'epoch')")
    model = state["model"]
    if not isinstance(model, dict) or not all(isinstance(v, torch.Tensor) for v in model.values()):
        raise InputError(f"{path}: not a cpn checkpoint (its 'model' entry is not a state dict of tensors)")
    if state.get("format_version", CHECKPOINT_FORMAT) != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: checkpoint format_version {state['format_version']} is not {CHECKPOINT_FORMAT}")
    return state


def model_config(state: dict, path: Path):
    """The ModelConfig and TsdfConfig stored in a checkpoint dict; InputError naming the file if they are bad."""
    try:
        model = dict(state["config"]["model"])
        model.setdefault("pair_geometry", False)  # checkpoints from before the settings read only the features
        model.setdefault("hand_fit", 0)
        model.setdefault("pair_normals", False)
        model.setdefault("hand_fit_clearances", [])
        cfg = config_from_dict({"model": model, "tsdf": state["config"]["tsdf"]})
    except (ConfigError, KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: checkpoint has bad settings ({exc})") from None
    return cfg.model, cfg.tsdf


def load_weights(model: torch.nn.Module, state: dict, path: Path) -> None:
    """Load a checkpoint's weights into ``model``; InputError naming the file and the first bad tensor."""
    for name, value in state["model"].items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise InputError(f"{path}: weights hold non-finite values (NaN or inf) in '{name}'")
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        lines = [line.strip() for line in str(exc).splitlines()[1:] if line.strip()]
        first = lines[0] if lines else str(exc).strip()
        raise InputError(f"{path}: weights do not match the stored model settings ({first})") from None


def add_inputs(weights: dict, cfg: ModelConfig, pair_geometry: bool, hand_fit: int,
               pair_normals: bool = False, hand_fit_clearances=()) -> tuple[dict, ModelConfig]:
    """A checkpoint's weights and ModelConfig, given the extra inputs a profile asks for.

    For each input the weights lack and the arguments ask for (``pair_geometry``,
    ``pair_normals``; ``hand_fit`` > 0 approaches; the clear shares of
    ``hand_fit_clearances``, given to a model whose hand fit has none), the first MLP layer gains
    zero weights in that input's place (:meth:`cpn_train.model.CPN.classify`:
    features, then the 4 geometry numbers, the 3 normal angles, the 3 hand-fit
    numbers, one per clearance), so the network scores every pair exactly as before and learns to
    use the input when trained on. Inputs the weights have already stay as they are.
    """
    w0 = w = weights["mlp.0.fc.weight"]  # (width, inputs)
    at = 2 * cfg.feature_dim  # where the next input's columns go
    clearances = tuple(float(c) for c in hand_fit_clearances) if hand_fit or cfg.hand_fit else ()
    for name, value, size in (("pair_geometry", bool(pair_geometry), 4), ("pair_normals", bool(pair_normals),
                              NORMAL_FEATURES), ("hand_fit", int(hand_fit), HAND_FIT_FEATURES),
                              ("hand_fit_clearances", clearances, len(clearances))):  # column order
        if value and not getattr(cfg, name):
            w = torch.cat([w[:, :at], w.new_zeros(w.shape[0], size), w[:, at:]], dim=1)
            cfg = dataclasses.replace(cfg, **{name: value})
        at += size * bool(getattr(cfg, name))  # (the clear shares come last: nothing reads past them)
    if w is w0:
        return weights, cfg
    return {**weights, "mlp.0.fc.weight": w}, cfg


def add_quality_head(weights: dict, cfg: ModelConfig, quality_head: bool) -> tuple[dict, ModelConfig]:
    """A checkpoint's weights and ModelConfig with the quality head a profile asks for.

    When ``quality_head`` is asked for and the weights lack it, the new head
    starts as a copy of the graspability head (``head.*`` to ``quality.*``),
    so the estimated quality starts at the score and is trained from there;
    the graspability logits do not change. Otherwise nothing changes.
    """
    if not quality_head or cfg.quality_head:
        return weights, cfg
    copied = {"quality.weight": weights["head.weight"].clone(), "quality.bias": weights["head.bias"].clone()}
    return {**weights, **copied}, dataclasses.replace(cfg, quality_head=True)


def load_model(path: Path, device: str | torch.device = "cpu") -> tuple[CPN, dict]:
    """Rebuild the CPN of a checkpoint, in eval mode on ``device``.

    Returns (model, meta); meta holds ``model_config`` (ModelConfig),
    ``tsdf_config`` (TsdfConfig: the grid the net was trained on), ``config``
    (both as plain dicts), ``epoch``, ``metrics`` and ``path``.
    """
    state = load_checkpoint(path, device)
    model_cfg, tsdf_cfg = model_config(state, path)
    model = CPN(model_cfg)
    load_weights(model, state, path)
    model.to(device).eval()
    meta = {"model_config": model_cfg, "tsdf_config": tsdf_cfg, "config": state["config"],
            "epoch": state["epoch"], "metrics": state.get("metrics", {}), "path": str(path)}
    return model, meta
