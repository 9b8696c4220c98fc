"""Configuration: nested dataclasses loaded from TOML and validated.

Every command reads one TOML profile (``configs/default.toml`` by default,
``configs/paper.toml`` for the paper's settings). Each section of the file maps
to one dataclass below; a key the dataclass does not know, or a value of the
wrong type, raises :class:`ConfigError` naming the file and the key. Each
stage owns its section; fields carry a comment with unit and meaning.

The dataclass defaults *are* the default profile (``default.toml`` spells them
out; a test keeps the two equal), so a file that sets only some keys means
"the default profile except these keys".
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from cpn_data.errors import ConfigError
from cpn_data.resources import PROJECT_ROOT, shipped

DEFAULT_CONFIG = shipped("configs/default.toml")
# Memory a TSDF grid takes per voxel while a scene is made (clean and noisy fusion, TSDF and weight in
# float32 each, plus the saved copies); a grid that cannot fit in this machine's memory is refused up front.
BYTES_PER_VOXEL = 32
# The most objects a scene or clutter round takes: the default tray holds a few dozen, and a count in the
# hundreds (a typing slip) would only simulate for hours.
MAX_OBJECTS = 100


@dataclass(frozen=True)
class ObjectsConfig:
    scale: float = 1.0  # extra scale applied to meshes from a directory (use 0.001 for millimetres)
    procedural_scale: float = 0.7  # extra scale on pybullet's random_urdfs (their raw extent is ~0.09 m)
    mm_extent: float = 2.0  # a mesh whose largest extent exceeds this (m) is taken to be in millimetres
    min_extent: float = 0.005  # smallest accepted object extent (m)
    # A mesh's closed parts are joined into their union, convex parts grown by this much first (m), so that parts
    # a few micrometres apart (pybullet's procedural objects) become one surface without the faces between them
    # (cpn_data.mesh); 0 repairs the mesh as one piece and keeps those faces.
    merge_gap: float = 2e-5

    def __post_init__(self):
        _positive(self, "objects", "scale", "procedural_scale", "mm_extent", "min_extent")
        _nonnegative(self, "objects", "merge_gap")


@dataclass(frozen=True)
class GripperConfig:
    # The hand opens to min(width + margin, MAX_WIDTH) before closing, in the object labels and the scene
    # labels alike (m); 0.02 as the paper's code (its detector opens the hand this way).
    width_margin: float = 0.02

    def __post_init__(self):
        _nonnegative(self, "gripper", "width_margin")


@dataclass(frozen=True)
class LabelsConfig:
    max_edge: float = 0.004  # subdivision: maximum edge length (m)
    max_pairs: int = 1000  # contact pairs sampled per object (vertices drawn by surface area)
    friction: float = 0.3  # Coulomb friction coefficient; cone half-angle atan(0.3) = 16.7 deg
    approach_angles: int = 64  # approach directions tested around each grasp vector, over 2*pi
    ray_length: float = 0.1  # opposite-contact search length (m); pairs wider than the gripper are negatives
    ray_offset: float = 1e-4  # rays start this far inside the surface (m)
    # a pair is graspable only if the centre of mass lies within torque_ratio * width of its contact line
    # (narrow pairs far from the centre of mass slip under the weight's torque; 0: no such test)
    torque_ratio: float = 3.0
    png: bool = True  # write labels/<object>.png

    def __post_init__(self):
        _positive(self, "labels", "max_edge", "max_pairs", "friction", "approach_angles",
                  "ray_length", "ray_offset")
        _nonnegative(self, "labels", "torque_ratio")


@dataclass(frozen=True)
class TsdfConfig:
    shape: tuple[int, int, int] = (128, 128, 96)  # voxels (nx, ny, nz)
    voxel_size: float = 0.003  # metres per voxel
    origin: tuple[float, float, float] = (0.0, 0.0, -0.012)  # world position of the grid's min corner (m)
    truncation: float = 0.005  # truncation distance (m)
    weight_cap: float = 64.0  # running-average weight cap per voxel
    smooth_kernel: int = 3  # Gaussian smoothing kernel size (voxels); 0 or 1 disables
    smooth_sigma2: float = 0.7  # Gaussian smoothing variance (voxels^2)

    def __post_init__(self):
        _positive(self, "tsdf", "voxel_size", "truncation", "weight_cap")
        if len(self.shape) != 3 or min(self.shape) <= 0:
            raise ConfigError(f"tsdf.shape must be three positive integers, got {list(self.shape)}")
        if len(self.origin) != 3:
            raise ConfigError(f"tsdf.origin must have three values, got {list(self.origin)}")
        need, have = math.prod(self.shape) * BYTES_PER_VOXEL, _physical_memory()
        if have and need > have:
            raise ConfigError(f"tsdf.shape {list(self.shape)} is {math.prod(self.shape):.3g} voxels: about "
                              f"{need / 2**30:.3g} GiB to fuse, more than this machine's {have / 2**30:.3g} GiB")

    @property
    def size(self) -> tuple[float, float, float]:
        """Grid extent (m) along x, y, z."""
        return tuple(n * self.voxel_size for n in self.shape)


@dataclass(frozen=True)
class SceneConfig:
    mode: str = "pile"  # pile | packed | stacked
    num_objects: tuple[int, ...] = (5, 10, 15, 20)  # object counts, cycled over scenes
    views: int = 6  # camera views per scene (the paper: 20)
    save_views: tuple[int, ...] = (2, 4, 6)  # write tsdf/<n> after fusing the first n views
    radius: tuple[float, float] = (0.5, 0.7)  # camera distance to the workspace centre (m)
    polar: tuple[float, float] = (0.0, 45.0)  # camera polar angle range (deg)
    width: int = 640  # image width (px)
    height: int = 480  # image height (px)
    fov_y: float = 42.0  # vertical field of view (deg)
    near: float = 0.05  # render clip plane (m)
    far: float = 2.0  # render clip plane (m); nothing beyond it is seen
    surface_threshold: float = 0.5  # keep a pair if |clean TSDF| < this at both contacts (TSDF units)
    mismatch_angle: float = 17.0  # re-paired contacts must turn the grasp vector by more than this (deg)
    mismatch_ratio: float = 1.0  # mismatched negatives made per positive
    hard_mismatch_ratio: float = 1.0  # hard mismatched negatives (p2 slid on its own surface) per positive
    hard_mismatch_angle: float = 40.0  # ... whose grasp vector turns by mismatch_angle to this (deg)
    min_pairs: int = 10  # skip a scene (leave out a tsdf/<n>) with fewer positives or negatives (in its own pairs)
    save_depth: bool = False  # store depth/clean and depth/noisy
    hand_spacing: float = 0.005  # hand check: other objects' mesh edges split to this (m); boxes grow by it / sqrt(3)
    depth_rule: bool = True  # hand check at the detector's grasp depth (detect.table_clearance, detect.pad_margin)
    # tray (centred on the TSDF grid's x-y centre; its floor is the table top z = 0)
    tray_size: float = 0.384  # floor side (m)
    tray_depth: float = 0.1  # wall height (m)
    tray_wall_angle: float = 70.0  # wall slope from the floor (deg; 90 = upright walls)
    # physics (PyBullet)
    time_step: float = 0.004166667  # simulation step (s), 1/240
    friction: float = 0.5  # lateral friction of objects, tray and table in the simulation
    density: float = 400.0  # object density for masses (kg/m^3)
    min_mass: float = 0.02  # lightest object (kg)
    drop_gap: float = 0.03  # a dropped object starts this far (m) above the highest body
    drop_interval: float = 0.25  # simulated time (s) between two drops (pile, stacked)
    stacked_region: float = 0.4  # stacked: objects drop in a central square of this fraction of the floor side
    packed_tries: int = 20  # packed: placements tried per object before it is left out
    settle_time: float = 4.0  # settling timeout (simulated s)
    rest_speed: float = 0.01  # at rest below this linear speed (m/s)
    rest_angular_speed: float = 0.2  # ... and below this angular speed (rad/s)
    explode_speed: float = 6.0  # a body faster than this (m/s) means the simulation blew up: retry
    max_attempts: int = 3  # tries (new seed each) of a scene whose simulation blows up
    # collision shapes of dynamic bodies (cached next to the labels)
    decomposition: str = "vhacd"  # vhacd (pybullet's) | coacd (needs the coacd package)
    convex_ratio: float = 0.97  # volume / hull volume at or above which an object is its own hull
    vhacd_resolution: int = 200000  # V-HACD voxels for concave objects
    vhacd_concavity: float = 0.001  # V-HACD maximum concavity (smaller: more, tighter parts)
    coacd_threshold: float = 0.05  # CoACD concavity threshold

    def __post_init__(self):
        if self.mode not in ("pile", "packed", "stacked"):
            raise ConfigError(f"scene.mode must be pile, packed or stacked, got '{self.mode}'")
        _positive(self, "scene", "views", "width", "height", "fov_y", "near", "far", "surface_threshold",
                  "tray_size", "tray_depth", "time_step", "density", "settle_time", "rest_speed",
                  "rest_angular_speed", "explode_speed", "max_attempts", "packed_tries", "stacked_region",
                  "convex_ratio", "vhacd_resolution", "vhacd_concavity", "coacd_threshold", "hand_spacing")
        _nonnegative(self, "scene", "mismatch_angle", "mismatch_ratio", "hard_mismatch_ratio", "min_pairs",
                     "min_mass", "drop_gap", "drop_interval")
        if self.hard_mismatch_ratio > 0 and not self.mismatch_angle < self.hard_mismatch_angle <= 90:
            raise ConfigError(f"scene.hard_mismatch_angle must lie in (scene.mismatch_angle, 90] degrees, "
                              f"got {self.hard_mismatch_angle!r}")
        if not self.num_objects or min(self.num_objects) < 1 or max(self.num_objects) > MAX_OBJECTS:
            raise ConfigError(f"scene.num_objects must be a non-empty list of counts from 1 to {MAX_OBJECTS}, "
                              f"got {list(self.num_objects)}")
        if not self.save_views or min(self.save_views) < 1 or list(self.save_views) != sorted(set(self.save_views)):
            raise ConfigError(f"scene.save_views must be increasing positive view counts, got {list(self.save_views)}")
        if self.decomposition not in ("vhacd", "coacd"):
            raise ConfigError(f"scene.decomposition must be vhacd or coacd, got '{self.decomposition}'")
        if not 0 < self.tray_wall_angle <= 90:
            raise ConfigError(f"scene.tray_wall_angle must be in (0, 90] degrees, got {self.tray_wall_angle!r}")
        if self.far <= self.near:
            raise ConfigError(f"scene.far ({self.far}) must be beyond scene.near ({self.near})")
        for key in ("radius", "polar"):
            lo, hi = getattr(self, key)
            if lo > hi:
                raise ConfigError(f"scene.{key} must be (low, high), got {[lo, hi]}")


@dataclass(frozen=True)
class ModelConfig:
    stem: int = 0  # channels of a stride-1 block at full resolution before the encoder (0: none)
    encoder: tuple[int, ...] = (8, 16, 32, 64)  # channels of the stride-2 encoder blocks (strides 2, 4, 8, ...)
    blocks: int = 0  # extra stride-1 blocks after each stride-2 encoder block
    decoder: tuple[int, ...] = (32, 16, 8)  # channels of the decoder levels, coarse to fine; each doubles the resolution
    feature_levels: int = 3  # finest decoder levels read at each contact (their widths add up to the contact feature)
    mlp: tuple[int, ...] = (64, 32)  # widths of the MLP blocks on the concatenated pair feature, before the logit
    groups: int = 4  # GroupNorm groups (0 disables normalisation); must divide every width
    slope: float = 0.01  # LeakyReLU negative slope
    symmetric: bool = True  # score(p1, p2) == score(p2, p1): the pair MLP is averaged over both contact orders
    pair_geometry: bool = False  # the MLP also reads the pair's vector p2 - p1 and its length (grasp axis and width)
    pair_normals: bool = True  # the MLP also reads the angles of the TSDF normals at the contacts with the contact line
    hand_fit: int = 8  # > 0: the MLP also reads along how many of this many approaches the hand fits (cpn_train.hand_fit)
    hand_fit_clearances: tuple[float, ...] = ()  # with hand_fit: also the share of approaches whose hand keeps each
    # of these distances (m) from blocked space (cpn_train.hand_fit)
    antialias: bool = False  # blur each stride-2 block's input (cpn_train.model.Blur3D): scores that do not depend on
    # where an object lies on the strides' lattice
    quality_head: bool = False  # a second output: the pair's antipodal quality on noise-free geometry, learned from
    # the scenes' clean TSDF (train.quality_loss; detect.quality_source = "network" ranks by it)

    def __post_init__(self):
        widths = (self.stem,) * (self.stem > 0) + tuple(self.encoder) + tuple(self.decoder) + tuple(self.mlp)
        if not self.encoder or min(self.encoder) <= 0:
            raise ConfigError(f"model.encoder must be a non-empty list of positive widths, got {list(self.encoder)}")
        if not 1 <= len(self.decoder) <= len(self.encoder) or min(self.decoder) <= 0:
            raise ConfigError(f"model.decoder must have 1 to {len(self.encoder)} positive widths "
                              f"(one per encoder level), got {list(self.decoder)}")
        if not 1 <= self.feature_levels <= len(self.decoder):
            raise ConfigError(f"model.feature_levels must be 1 to {len(self.decoder)}, got {self.feature_levels}")
        if not self.mlp or min(self.mlp) <= 0:
            raise ConfigError(f"model.mlp must be a non-empty list of positive widths, got {list(self.mlp)}")
        _nonnegative(self, "model", "stem", "blocks", "groups", "slope", "hand_fit")
        if self.hand_fit_clearances and (not self.hand_fit or min(self.hand_fit_clearances) <= 0):
            raise ConfigError(f"model.hand_fit_clearances must be positive distances (m) and needs model.hand_fit > 0, "
                              f"got {list(self.hand_fit_clearances)} with hand_fit = {self.hand_fit}")
        if self.groups and any(w % self.groups for w in widths[:len(widths) - len(self.mlp)]):
            raise ConfigError(f"model.groups = {self.groups} must divide every stem, encoder and decoder width")

    @property
    def output_stride(self) -> int:
        """Accumulated stride of the finest decoder level (1 = full resolution)."""
        return 2 ** (len(self.encoder) - len(self.decoder))

    @property
    def feature_dim(self) -> int:
        """Channels of one contact's feature (the widths of the levels read)."""
        return sum(self.decoder[-self.feature_levels:])


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 10  # the paper: 50
    batch_size: int = 4  # volumes per optimisation step, over all processes under torchrun (the paper: 24)
    lr: float = 5e-4  # Adam learning rate
    weight_decay: float = 5e-4  # Adam (L2) weight decay
    lr_decay: float = 0.95  # exponential learning-rate decay per epoch
    pairs_per_volume: int = 2048  # pairs per sample (the paper: 512); 4x costs no more time on a CPU
    pos_weight: float = 1.0  # BCE weight of positives (class weighting)
    natural_fraction: float = 0.5  # share of each volume's pairs drawn from all its pairs at the data's class balance
    # (the rest half positive, half negative); 0 is the paper's balanced draw
    symmetry_views: int = 1  # 2: each volume is also scored under one more of the grid's symmetries, both views
    # in the loss (docs/training_log.md, "Consistency across the symmetries")
    consistency: float = 0.0  # > 0 (needs symmetry_views = 2): the mean squared difference of the two views'
    # scores, times this, joins the loss (0: off)
    graded_positives: float = 1.0  # > 0: a positive pair's target is its antipodal quality on the scene's clean
    # TSDF to this power instead of 1 (0: the binary labels; cpn_train.pair_quality)
    quality_loss: float = 0.0  # > 0 (needs model.quality_head): the BCE of the quality head against every drawn
    # pair's antipodal quality on the scene's clean TSDF, times this, joins the loss (0: off)
    val_fraction: float = 0.1  # share of scenes held out for validation (split by scene, at least one)
    augment: bool = True  # random 90-degree turns about z (square xy grid) and x/y flips
    num_workers: int = 0  # DataLoader worker processes
    amp: bool = True  # mixed precision on CUDA (bfloat16 where supported, else float16); ignored on the CPU
    seed: int = 0  # model init, shuffling, pair sampling and augmentation

    def __post_init__(self):
        _positive(self, "train", "epochs", "batch_size", "lr", "lr_decay", "pairs_per_volume", "pos_weight")
        _nonnegative(self, "train", "weight_decay", "num_workers", "seed", "consistency", "graded_positives",
                     "quality_loss")
        if self.symmetry_views not in (1, 2):
            raise ConfigError(f"train.symmetry_views must be 1 or 2, got {self.symmetry_views!r}")
        if self.consistency > 0 and self.symmetry_views != 2:
            raise ConfigError(f"train.consistency ({self.consistency}) ties the scores of two views of a volume: "
                              f"it needs train.symmetry_views = 2")
        if not 0 <= self.val_fraction < 1:
            raise ConfigError(f"train.val_fraction must be in [0, 1), got {self.val_fraction!r}")
        if not 0 <= self.natural_fraction <= 1:
            raise ConfigError(f"train.natural_fraction must be in [0, 1], got {self.natural_fraction!r}")


@dataclass(frozen=True)
class DetectConfig:
    mc_step: int = 2  # marching-cubes step size (voxels)
    observed_surface: bool = True  # contacts only where the surface's inner band was seen (no view-edge surfaces)
    low_height: float = 0.02  # surface vertices below this world height (m) with tilted normals also search
    #   for the opposite contact along a level ray (low objects are grasped with a level closing axis)
    min_contact_z: float = 0.005  # surface vertices below this world height (m) are skipped: the table, and
    #   contacts so low that even the deepest grasp depth leaves the fingertips on the table
    ray_steps: int = 50  # samples along the inverse normal
    ray_min: float = 0.01  # search start (m) along the inverse normal; the paper's code starts at 0.01
    thin_height: float = 0.008  # surface vertices below this world height (m) also take a crossing between
    #   thin_ray_min and ray_min: thin objects lying on the table (sticks, pencils) under 1 cm across, whose
    #   pairs are tried only when no other pair has a free pose (0: off, the paper's search; README, "Thin objects")
    thin_ray_min: float = 0.004  # their search start (m); at or above ray_min it adds nothing
    ray_max: float = 0.08  # search end (m): the gripper's max width
    top_fraction: float = 0.03  # share of pairs, by score, that go to approach selection (README: why 3 %)
    min_pairs: int = 32  # at least this many pairs go on, whatever the fraction ...
    max_top_pairs: int = 40  # ... and at most this many (each gets `approaches` poses to collision-check)
    max_checked_pairs: int = 320  # when none of those pairs has a free pose, the next ones by score are checked,
    #   as many again each time, until one has or this many pairs in all have been checked (0: off; README)
    symmetries: int = 1  # the CPN's score of a pair averaged over this many of the grid's 8 symmetries
    #   (1, 2, 4 or 8; cpn_train.symmetry): each costs one network pass
    min_quality: float = 0.0  # pairs whose TSDF normals' antipodal quality is below this lose quality_penalty
    #   of their score when the top pairs are picked (0: off; cpn_eval.scorers.antipodal_quality)
    level_quality: float = 0.0  # the same for the pairs of level rays only (low vertices, low_height; 0: off)
    quality_penalty: float = 2.0  # score taken off the pairs under min_quality or level_quality when the top
    #   pairs are picked (1 or more: they go only where too few others are left)
    quality_weight: float = 1.0  # the cpn scorer multiplies the network's score of a pair by its TSDF normals'
    #   antipodal quality to this power (0: the network alone; README, "Normal-quality ranking")
    quality_source: str = "tsdf"  # that quality: "tsdf", from the input TSDF's normals; "network", the model's
    #   quality head (model.quality_head), learned from noise-free geometry
    approaches: int = 32  # approach vectors per pair, spread over the arc not coming from below the table
    max_approach_z: float = 0.0  # approach vectors' z component at most this (0: none pointing up)
    table_clearance: float = 0.002  # grasp depth: the TCP moves back until the hand's lowest point is this far
    #   above the table top (m) ...
    pad_margin: float = 0.002  # ... but the contacts stay at least this far (m) behind the fingertips
    collision_spacing: float = 0.005  # spacing (m) of the hand's collision points on its box faces
    clearance: float = 0.0045  # hand points this close (m) to blocked voxels are near: poses with none go first
    #   (the fused surface lies a voxel or so inside the true one)
    max_occupied: int = 0  # a pose with more hand points in blocked space (TSDF < 0 less speckle and doubtful
    #   space, the table, known obstacles) is dropped
    speckle_radius: int = 1  # never-observed voxels are judged by the 2^3-voxel blocks within this many blocks ...
    speckle_unknown: float = 0.5  # ... speckle (free) where at most this share of it is unknown ...
    speckle_free: float = 0.5  # ... and at least this share of its observed part is free
    doubt_distance: float = 0.015  # other unknown voxels this far (m) from every observed-occupied one: doubtful
    pose_fraction: float = 0.001  # share of collision-checked poses kept (most free points, then score)
    min_poses: int = 64  # at least this many poses go to NMS
    nms_radius: float = 0.02  # NMS: grasps closer than this (m) ...
    nms_angle: float = 30.0  # ... and turned by less than this (deg) are duplicates
    max_grasps: int = 50  # grasps returned at most

    def __post_init__(self):
        _positive(self, "detect", "mc_step", "ray_steps", "ray_max", "top_fraction", "approaches", "max_top_pairs",
                  "collision_spacing", "pose_fraction", "nms_angle", "max_grasps", "doubt_distance")
        _nonnegative(self, "detect", "ray_min", "thin_height", "thin_ray_min", "min_pairs", "max_checked_pairs",
                     "max_occupied", "min_poses", "nms_radius", "low_height", "table_clearance", "pad_margin",
                     "speckle_radius", "clearance", "quality_penalty", "quality_weight")
        if self.quality_source not in ("tsdf", "network"):
            raise ConfigError(f"detect.quality_source must be 'tsdf' or 'network', got {self.quality_source!r}")
        if self.speckle_radius > 1:  # cpn_eval.unknown packs two counts of a neighbourhood into one float32
            raise ConfigError(f"detect.speckle_radius must be 0 or 1, got {self.speckle_radius!r}")
        if self.symmetries not in (1, 2, 4, 8):
            raise ConfigError(f"detect.symmetries must be 1, 2, 4 or 8, got {self.symmetries!r}")
        for name in ("speckle_unknown", "speckle_free", "min_quality", "level_quality"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"detect.{name} must be in [0, 1], got {getattr(self, name)!r}")
        if self.ray_steps < 2 or not self.ray_min < self.ray_max:
            raise ConfigError(f"detect: need ray_steps >= 2 and ray_min < ray_max, got {self.ray_steps}, "
                              f"{self.ray_min}, {self.ray_max}")
        for name in ("top_fraction", "pose_fraction"):
            if getattr(self, name) > 1:
                raise ConfigError(f"detect.{name} must be in (0, 1], got {getattr(self, name)!r}")
        if not -1.0 <= self.max_approach_z <= 1.0:
            raise ConfigError(f"detect.max_approach_z must be in [-1, 1], got {self.max_approach_z!r}")


@dataclass(frozen=True)
class EvalConfig:
    # the protocol (cpn eval-clutter; README "cpn eval-clutter")
    rounds: int = 10  # rounds per run (round k is seeded with [seed, k])
    num_objects: tuple[int, ...] = (5,)  # objects placed per round, cycled over the rounds
    mode: str = "pile"  # pile | packed | stacked
    robot: str = "arm"  # arm (closed loop on the Panda arm) | hand (the VGN protocol, a floating Panda hand)
    arm_noise: bool = True  # Kinect noise on the wrist camera's depth (--robot arm)
    hand_noise: bool = False  # Kinect noise on the six views of --robot hand (the VGN protocol renders clean depth)
    max_failures: int = 2  # consecutive failed attempts that end a round
    max_attempts_factor: int = 2  # a round ends after factor * objects attempts (a bound, rarely reached)
    single_trials: int = 10  # --single: trials per object, each from a new random pose
    max_width: float = 0.08  # gripper opening limit (m); the EGAD study of the paper uses 0.07
    pile_scale: tuple[float, float] = (0.8, 1.0)  # pile/stacked: object scale ~ U(lo, hi) (VGN)
    packed_scale: tuple[float, float] = (0.7, 0.9)  # packed: object scale ~ U(lo, hi) (VGN)
    png_attempts: int = 3  # PNGs of the first attempts of each round file (scene, TSDF surface, grasp)
    # physics of grasping (README: why these values)
    finger_friction: float = 1.5  # lateral friction of the finger pads
    finger_force: float = 20.0  # N per finger, position control: the finger joints' rated effort (panda.urdf)
    finger_speed: float = 0.1  # m/s per finger while opening/closing
    close_time: float = 0.5  # s allowed for the fingers to close on the object
    pregrasp_distance: float = 0.05  # the pre-grasp is this far back along the approach (m)
    lift_height: float = 0.1  # retreat / lift distance (m)
    side_angle: float = 60.0  # approaches more than this from vertical lift straight up (deg, VGN)
    success_opening: float = 0.1  # held when the fingers stay open by more than this share of max_width
    # --robot hand: the VGN workspace and cameras
    workspace: float = 0.3  # cube side (m), centred on the TSDF grid's x-y centre, table 0.05 m above its floor
    hand_views: int = 6  # views on a circle ...
    hand_radius: float = 0.6  # ... of this radius (m) ...
    hand_polar: float = 30.0  # ... at this angle from the vertical (deg), around the workspace's floor centre
    hand_width: int = 640  # image size (px)
    hand_height: int = 480
    hand_focal: float = 540.0  # fx = fy (px)
    hand_step: float = 0.002  # the floating hand moves in steps of this length (m)
    hand_force: float = 300.0  # N, the constraint that moves the floating hand
    # --robot arm: the Panda arm, its wrist camera and the controller (paper appendix, Eq. 1)
    arm_reach: float = 0.55  # the arm base stands this far (m) from the tray centre along -x
    home_height: float = 0.45  # TCP height (m) above the table at the start of an attempt
    camera_offset: tuple[float, float, float] = (0.06, 0.0, 0.0)  # wrist camera in the hand frame (m)
    camera_width: int = 320  # wrist camera image (px)
    camera_height: int = 240
    camera_fov: float = 42.0  # vertical field of view (deg)
    camera_min_depth: float = 0.15  # nearer depth is dropped: the fingers are in the wrist camera's view (m)
    render_rate: float = 8.0  # wrist camera frames fused per simulated second
    plan_rate: float = 4.0  # detector calls per simulated second while approaching
    control_rate: float = 60.0  # controller updates per simulated second
    gain: float = 4.0  # lambda of Eq. 1 (1/s)
    damping: float = 0.01  # damping of the least squares (J^T J + damping I)
    nullspace_gain: float = 1.0  # joints drift to mid-range in the Jacobian's null space at this rate (1/s)
    max_speed: float = 0.3  # TCP speed limit (m/s)
    max_angular_speed: float = 1.5  # TCP angular speed limit (rad/s)
    search_radius: float = 0.12  # before a first grasp the TCP circles home at this radius (m), once
    min_height: float = 0.25  # below this TCP height (m) the target becomes the pre-grasp pose
    tolerance: float = 0.002  # a target pose is reached within this distance (m) ...
    angle_tolerance: float = 2.0  # ... and this angle (deg)
    move_timeout: float = 4.0  # simulated seconds allowed to reach one target
    attempt_timeout: float = 15.0  # simulated seconds allowed for one attempt
    joint_margin: float = 0.01  # a joint closer than this to its limit (rad) ends the attempt
    reach_check: bool = True  # take the best grasp whose pre-grasp and grasp the arm reaches clear of the cell
    reach_clearance: float = 0.005  # ... with every arm link and the palm this far (m) from the table and tray
    reach_candidates: int = 10  # ... among this many best grasps (none reachable: no grasp)

    def __post_init__(self):
        if self.mode not in ("pile", "packed", "stacked"):
            raise ConfigError(f"eval.mode must be pile, packed or stacked, got '{self.mode}'")
        if self.robot not in ("arm", "hand"):
            raise ConfigError(f"eval.robot must be arm or hand, got '{self.robot}'")
        if not self.num_objects or min(self.num_objects) < 1 or max(self.num_objects) > MAX_OBJECTS:
            raise ConfigError(f"eval.num_objects must be counts from 1 to {MAX_OBJECTS}, got {list(self.num_objects)}")
        _positive(self, "eval", "rounds", "max_failures", "max_attempts_factor", "single_trials", "max_width",
                  "finger_friction", "finger_force", "finger_speed", "close_time", "lift_height", "side_angle",
                  "workspace", "hand_views", "hand_radius", "hand_width", "hand_height", "hand_focal", "hand_step",
                  "hand_force", "arm_reach", "home_height", "camera_width", "camera_height", "camera_fov",
                  "render_rate", "plan_rate", "control_rate", "gain", "damping", "max_speed",
                  "max_angular_speed", "search_radius", "min_height", "tolerance", "angle_tolerance", "move_timeout",
                  "attempt_timeout", "reach_candidates")
        _nonnegative(self, "eval", "png_attempts", "nullspace_gain", "pregrasp_distance", "success_opening", "hand_polar",
                     "camera_min_depth", "joint_margin", "reach_clearance")
        if self.max_width > 0.08 + 1e-9:
            raise ConfigError(f"eval.max_width must be at most the Panda's 0.08 m, got {self.max_width!r}")
        for key in ("pile_scale", "packed_scale"):
            lo, hi = getattr(self, key)
            if not 0 < lo <= hi:
                raise ConfigError(f"eval.{key} must be (low, high) with 0 < low <= high, got {[lo, hi]}")


@dataclass(frozen=True)
class Config:
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    labels: LabelsConfig = field(default_factory=LabelsConfig)
    tsdf: TsdfConfig = field(default_factory=TsdfConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self):
        if self.train.quality_loss > 0 and not self.model.quality_head:
            raise ConfigError(f"train.quality_loss ({self.train.quality_loss}) trains the quality head: it needs "
                              f"model.quality_head = true")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def _physical_memory() -> int:
    """Bytes of RAM of this machine (0 where the system does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return 0


def _positive(obj, section: str, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ConfigError(f"{section}.{name} must be positive, got {value!r}")


def _nonnegative(obj, section: str, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if value < 0:
            raise ConfigError(f"{section}.{name} must be >= 0, got {value!r}")


def _coerce(value, hint, key: str):
    """Check ``value`` against the type ``hint``; return it converted (lists to tuples)."""
    origin = typing.get_origin(hint)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], key) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{key} must have {len(args)} values, got {list(value)}")
        return tuple(_coerce(v, a, key) for v, a in zip(value, args))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key} must be a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {hint}")  # pragma: no cover


# Keys that moved: old name -> new name (named in the error for an old config file).
MOVED_KEYS = {"labels.width_margin": "gripper.width_margin", "detect.width_margin": "gripper.width_margin"}


def _build(cls, data: dict, prefix: str):
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if full in MOVED_KEYS:
            raise ConfigError(f"'{full}' is now '{MOVED_KEYS[full]}'")
        if key not in hints:
            raise ConfigError(f"unknown key '{full}'")
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(f"'{full}' must be a table")
            kwargs[key] = _build(hint, value, full + ".")
        else:
            kwargs[key] = _coerce(value, hint, full)
    return cls(**kwargs)


def config_from_dict(data: dict) -> Config:
    """Validate a nested dict (as TOML gives it) into a :class:`Config`."""
    return _build(Config, data, "")


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a TOML profile; ``None`` loads ``configs/default.toml``.

    Raises ConfigError with the file name and the bad key for any mistake.
    """
    path = Path(path) if path is not None else DEFAULT_CONFIG
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = tomllib.loads(path.read_text())
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a TOML file (not UTF-8 text)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


# Settings added after files of the stages were first written, each with the value that does what was done before
# it existed (its off value). A file written before a key existed lacks it and reads as holding this value
# (fill_added): eval-clutter into its OUT, label-meshes into its labels folder, or train --resume of its run, is
# not refused for the key alone. A key
# added with a value that changes results does not belong here.
ADDED_SETTINGS = {
    "objects.merge_gap": 0.0,
    "detect.thin_height": 0.0, "detect.thin_ray_min": 0.004,
    "model.pair_geometry": False, "model.pair_normals": False, "model.hand_fit": 0, "model.hand_fit_clearances": (),
    "model.antialias": False,
    "model.quality_head": False,
    "train.natural_fraction": 0.0, "train.consistency": 0.0, "train.graded_positives": 0.0, "train.quality_loss": 0.0,
}


def fill_added(stored: dict) -> dict:
    """A copy of ``stored`` (a config as a dict of sections, as ``Config.to_dict`` writes it) where every key of
    :data:`ADDED_SETTINGS` missing from a section it has holds its off value; sections it lacks stay absent."""
    out = {name: dict(values) if isinstance(values, dict) else values for name, values in stored.items()}
    for dotted, value in ADDED_SETTINGS.items():
        section, key = dotted.split(".")
        if isinstance(out.get(section), dict):
            out[section].setdefault(key, value)
    return out


def settings_diff(stored: dict, current: dict, prefix: str = "", ignore: tuple[str, ...] = ()) -> list[str]:
    """Dotted keys whose values differ between two nested settings dicts, as 'key (A before, B now)'.

    Lists and tuples compare equal element by element; keys in ``ignore``
    (dotted, e.g. ``"labels.png"``) are skipped.
    """
    stored, current = json.loads(json.dumps(stored)), json.loads(json.dumps(current))
    out = []
    for key in sorted(set(stored) | set(current)):
        full = f"{prefix}{key}"
        if full in ignore:
            continue
        a, b = stored.get(key, "unset"), current.get(key, "unset")
        if isinstance(a, dict) and isinstance(b, dict):
            out += settings_diff(a, b, full + ".", ignore)
        elif a != b:
            out.append(f"{full} ({json.dumps(a)} before, {json.dumps(b)} now)")
    return out


def parse_setting(item: str) -> tuple[str, object]:
    """One ``SECTION.KEY=VALUE`` of a command line (VALUE in TOML: ``0.004``, ``true``, ``"coacd"``,
    ``[5, 10]``) as ``("SECTION.KEY", value)`` for :func:`override`.

    Raises ConfigError naming the item when it is not of that form, names no
    setting, or holds a value of the wrong type. Checks that need the other
    settings (``ray_min < ray_max``) are :func:`override`'s, on the config it
    is applied to.
    """
    key, sep, text = item.partition("=")
    key = key.strip()
    section, _, name = key.partition(".")
    if not sep or not name or "." in name:
        raise ConfigError(f"{item!r}: give SECTION.KEY=VALUE, e.g. detect.ray_min=0.004")
    sections = typing.get_type_hints(Config)
    hints = typing.get_type_hints(sections[section]) if section in sections else {}
    if name not in hints:
        raise ConfigError(f"{item!r}: no setting {key}")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        raise ConfigError(f"{item!r}: {text.strip()!r} is not a TOML value (strings need quotes)") from None
    try:
        _coerce(value, hints[name], key)
    except ConfigError as exc:
        raise ConfigError(f"{item!r}: {exc}") from None
    return key, value


def override(cfg: Config, **settings) -> Config:
    """Return a copy of ``cfg`` with dotted settings replaced, skipping ``None`` values.

    Example: ``override(cfg, **{"labels.max_pairs": 500})``. A section's
    checks across its settings (``ray_min < ray_max``) run once all of its
    new values are in, so their order does not matter.
    """
    sections: dict[str, dict] = {}
    for dotted, value in settings.items():
        if value is None:
            continue
        section, name = dotted.split(".")
        hint = typing.get_type_hints(type(getattr(cfg, section)))[name]
        sections.setdefault(section, {})[name] = _coerce(value, hint, dotted)
    for section, values in sections.items():
        cfg = dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **values)})
    return cfg
