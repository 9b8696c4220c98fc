"""Pair scorers: one interface, three implementations.

A scorer maps contact pairs on a TSDF to scores in [0, 1], higher is better:

- ``cpn``: the Contact-Point Network from a checkpoint (sigmoid of its logits,
  times the normals' antipodal quality to the power ``detect.quality_weight``);
- ``antipodal``: no learning, how well the two TSDF-gradient normals line up
  with the contact line (the normal-based baseline of the paper);
- ``random``: uniform scores from a seeded generator (a lower bound).

``score(tsdf, contacts)`` takes the raw TSDF (the network's input, as in
training) and :class:`cpn_eval.contacts.Contacts`; everything stays on the
TSDF's device.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Protocol

import torch

from cpn_data.config import load_config
from cpn_data.errors import ConfigError, InputError
from cpn_eval.contacts import Contacts

SCORERS = ("cpn", "antipodal", "random")


class Scorer(Protocol):
    name: str

    def score(self, tsdf: torch.Tensor, contacts: Contacts) -> torch.Tensor:
        """tsdf: (nx, ny, nz) float32; returns (N,) float32 scores in [0, 1]."""


class AntipodalScorer:
    """Antipodal quality of the TSDF normals, as the object labels define it.

    With g = (p2 - p1) / |p2 - p1| and outward normals n1, n2, a finger
    pushing at p1 along g meets the inward normal -n1 at angle a1
    (cos a1 = -n1 . g), and at p2 along -g meets -n2 at a2 (cos a2 = n2 . g).
    Score = 1 - max(a1, a2) / (pi / 2), clipped to [0, 1]: 1 when both normals
    lie on the contact line, 0 when either is 90 degrees or more off (the
    ``pairs/quality`` of labels/<object>.h5).
    """

    name = "antipodal"

    def score(self, tsdf: torch.Tensor, contacts: Contacts) -> torch.Tensor:
        return antipodal_quality(contacts)


def antipodal_quality(contacts: Contacts) -> torch.Tensor:
    """(N,) float32 in [0, 1]: 1 - (the larger angle between a normal and the contact line) / 90 deg.

    The :class:`AntipodalScorer`'s score; the detector's ``detect.min_quality``
    and ``detect.level_quality`` read it whatever the scorer.
    """
    g = contacts.grasp_vector
    c1 = -(contacts.n1 * g).sum(dim=-1)
    c2 = (contacts.n2 * g).sum(dim=-1)
    worst = torch.arccos(torch.minimum(c1, c2).clamp(-1.0, 1.0))  # the larger of the two angles
    return (1.0 - worst / (math.pi / 2)).clamp(min=0.0, max=1.0)


class RandomScorer:
    """Uniform random scores; ``seed`` makes a run repeatable (one generator per scorer)."""

    name = "random"

    def __init__(self, seed: int = 0):
        self._gen = torch.Generator().manual_seed(int(seed))

    def score(self, tsdf: torch.Tensor, contacts: Contacts) -> torch.Tensor:
        return torch.rand(len(contacts), generator=self._gen).to(tsdf.device)


class CpnScorer:
    """The Contact-Point Network: sigmoid of ``CPN.forward(tsdf (1, 1, nx, ny, nz), pairs (1, P, 2, 3))``,
    times the pairs' :func:`antipodal_quality` to the power ``detect.quality_weight`` (0: the network alone),
    or with ``detect.quality_source = "network"`` times the model's own estimate of that quality (its
    quality head, learned on noise-free geometry) to that power.

    checkpoint: a ``*.pt`` written by training (loaded with
    ``cpn_train.checkpoint.load_model``); device: where the model runs; cfg:
    the :class:`cpn_data.config.Config` whose ``detect`` and ``gripper``
    settings give a model with the hand-fit input its numbers
    (:mod:`cpn_train.hand_fit`, on the contacts' grid) and ``detect.symmetries``
    the number of the grid's symmetries its scores are averaged over
    (:func:`cpn_train.symmetry.symmetric_scores`) and ``detect.quality_weight``
    the power of the normals' quality its scores are multiplied by (the
    network calls a pair anywhere inside the friction cone positive; the
    quality puts the pairs deepest inside it first; README, "Normal-quality
    ranking"); default the default profile.
    """

    name = "cpn"

    def __init__(self, checkpoint, device="cpu", cfg=None):
        path = Path(checkpoint)
        if not path.is_file():
            raise InputError(f"{path}: checkpoint not found")
        from cpn_train.checkpoint import load_model  # lazy: torch model code only when scoring with it

        self.device = torch.device(device)
        self.model, self.meta = load_model(path, self.device)
        self.model.eval()
        # channels-last 3D convolutions are ~40 % faster on the CPU (oneDNN), same values to 1e-5
        self._format = torch.channels_last_3d if self.device.type == "cpu" else torch.contiguous_format
        self.model.to(memory_format=self._format)
        self.checkpoint = str(path)
        cfg = cfg if cfg is not None else load_config(None)
        self.symmetries = cfg.detect.symmetries
        self.quality_weight = cfg.detect.quality_weight
        self.learned_quality = cfg.detect.quality_source == "network" and self.quality_weight > 0
        if self.learned_quality and not self.model.cfg.quality_head:
            raise InputError(f"{path}: detect.quality_source = 'network' needs a model with a quality head "
                             f"(model.quality_head, trained with train.quality_loss); this one has none")
        self.hand_fit = None
        if self.model.cfg.hand_fit:
            from cpn_train.hand_fit import HandFit

            self.hand_fit = HandFit.of_model(self.model.cfg, cfg)

    def check_volume(self, volume) -> None:
        """InputError when the volume's voxel size or truncation differ from the training grid's, or when
        ``detect.symmetries`` > 1 asks for turns of a grid that is not square in x and y."""
        nx, ny = volume.grid.shape[:2]
        if self.symmetries > 1 and nx != ny:
            raise InputError(f"detect.symmetries = {self.symmetries} turns the grid about z, which needs as many "
                             f"voxels in x as in y; the volume has {nx} x {ny} (set detect.symmetries = 1)")
        tsdf_cfg = self.meta.get("tsdf_config")
        if tsdf_cfg is None:
            return
        for name, have, want in (("voxel_size", volume.grid.voxel_size, tsdf_cfg.voxel_size),
                                 ("truncation", volume.truncation, tsdf_cfg.truncation)):
            if abs(have - want) > 1e-3 * want:
                raise InputError(f"{self.checkpoint}: trained on TSDFs with {name} {want} m, "
                                 f"the volume has {have} m")

    def score(self, tsdf: torch.Tensor, contacts: Contacts) -> torch.Tensor:
        if len(contacts) == 0:
            return torch.zeros(0, device=tsdf.device)
        from cpn_train.symmetry import symmetric_scores

        with torch.inference_mode():
            x = tsdf.to(self.device, torch.float32)  # (nx, ny, nz)
            pairs = contacts.pairs().to(self.device, torch.float32)  # (P, 2, 3)
            fit = None
            if self.hand_fit is not None:
                if contacts.grid is None:
                    raise ValueError("a model with the hand-fit input needs the contacts' grid")
                fit = self.hand_fit(x, contacts.grid, pairs)  # (P, H)
            if self.learned_quality:
                scores, quality = symmetric_scores(self.model, x, pairs, fit, self.symmetries, self._format,
                                                   quality=True)
                return (scores * quality.pow(self.quality_weight)).to(tsdf.device)
            scores = symmetric_scores(self.model, x, pairs, fit, self.symmetries, self._format).to(tsdf.device)
            if self.quality_weight > 0:
                scores = scores * antipodal_quality(contacts).to(scores.device).pow(self.quality_weight)
            return scores


def make_scorer(name: str, checkpoint=None, device="cpu", seed: int = 0, cfg=None) -> Scorer:
    """A scorer by name: ``cpn`` (needs ``checkpoint``; ``cfg`` as :class:`CpnScorer`), ``antipodal`` or
    ``random``."""
    if name == "cpn":
        if checkpoint is None:
            raise ConfigError("scorer 'cpn' needs a checkpoint (--checkpoint PT)")
        return CpnScorer(checkpoint, device, cfg)
    if name == "antipodal":
        return AntipodalScorer()
    if name == "random":
        return RandomScorer(seed)
    raise ConfigError(f"unknown scorer '{name}': choose one of {', '.join(SCORERS)}")
