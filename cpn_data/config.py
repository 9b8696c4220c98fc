"""Configuration: nested dataclasses loaded from TOML and validated.

Every command reads one TOML profile (``configs/default.toml`` by default,
``configs/paper.toml`` for the paper's settings). Each section of the file maps
to one dataclass below; a key the dataclass does not know, or a value of the
wrong type, raises :class:`ConfigError` naming the file and the key. Each
stage owns its section; fields carry a comment with unit and meaning.
"""
from __future__ import annotations

import dataclasses
import json
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from cpn_data.errors import ConfigError

PROJECT_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = PROJECT_ROOT / "configs" / "default.toml"


@dataclass(frozen=True)
class ObjectsConfig:
    scale: float = 1.0  # extra scale applied to meshes from a directory (use 0.001 for millimetres)
    procedural_scale: float = 0.7  # extra scale on pybullet's random_urdfs (their raw extent is ~0.09 m)
    mm_extent: float = 2.0  # a mesh whose largest extent exceeds this (m) is taken to be in millimetres
    min_extent: float = 0.005  # smallest accepted object extent (m)

    def __post_init__(self):
        _positive(self, "objects", "scale", "procedural_scale", "mm_extent", "min_extent")


@dataclass(frozen=True)
class LabelsConfig:
    max_edge: float = 0.004  # subdivision: maximum edge length (m)
    max_pairs: int = 1500  # contact pairs sampled per object (vertices drawn by surface area)
    friction: float = 0.3  # Coulomb friction coefficient; cone half-angle atan(0.3) = 16.7 deg
    approach_angles: int = 64  # approach directions tested around each grasp vector, over 2*pi
    width_margin: float = 0.01  # the hand opens to width + margin (capped at the max width) before closing (m)
    ray_length: float = 0.1  # opposite-contact search length (m); pairs wider than the gripper are negatives
    ray_offset: float = 1e-4  # rays start this far inside the surface (m)
    png: bool = True  # write labels/<object>.png

    def __post_init__(self):
        _positive(self, "labels", "max_edge", "max_pairs", "friction", "approach_angles",
                  "ray_length", "ray_offset")
        _nonnegative(self, "labels", "width_margin")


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

    @property
    def size(self) -> tuple[float, float, float]:
        """Grid extent (m) along x, y, z."""
        return tuple(n * self.voxel_size for n in self.shape)


@dataclass(frozen=True)
class SceneConfig:
    mode: str = "pile"  # pile | packed | stacked
    num_objects: tuple[int, ...] = (5, 10, 15, 20)  # object counts, cycled over scenes
    views: int = 20  # camera views per scene
    save_views: tuple[int, ...] = (6, 11, 15, 20)  # write tsdf/<n> after fusing the first n views
    radius: tuple[float, float] = (0.5, 0.7)  # camera distance to the workspace centre (m)
    polar: tuple[float, float] = (0.0, 45.0)  # camera polar angle range (deg)
    width: int = 640  # image width (px)
    height: int = 480  # image height (px)
    fov_y: float = 42.0  # vertical field of view (deg)
    surface_threshold: float = 0.5  # keep a pair if |clean TSDF| < this at both contacts (TSDF units)
    mismatch_angle: float = 17.0  # re-paired contacts must turn the grasp vector by more than this (deg)
    min_pairs: int = 10  # skip a scene with fewer positives or negatives
    save_depth: bool = False  # store depth/clean and depth/noisy

    def __post_init__(self):
        if self.mode not in ("pile", "packed", "stacked"):
            raise ConfigError(f"scene.mode must be pile, packed or stacked, got '{self.mode}'")
        _positive(self, "scene", "views", "width", "height", "fov_y")


@dataclass(frozen=True)
class ModelConfig:
    encoder: tuple[int, ...] = (16, 32, 64, 128)  # channels of the stride-2 encoder levels
    decoder: tuple[int, ...] = (64, 32, 16)  # channels of the decoder levels, coarse to fine
    feature_levels: int = 3  # decoder levels read at each contact (finest last)
    mlp: tuple[int, ...] = (128, 64)  # hidden widths of the pair MLP
    groups: int = 4  # GroupNorm groups (0 disables normalisation)


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 50
    batch_size: int = 24
    lr: float = 5e-4
    weight_decay: float = 5e-4
    lr_decay: float = 0.95  # exponential learning-rate decay per epoch
    pairs_per_volume: int = 512
    pos_weight: float = 1.0  # BCE weight of positives
    val_fraction: float = 0.1  # share of scenes held out (split by scene)
    num_workers: int = 0  # DataLoader workers
    seed: int = 0


@dataclass(frozen=True)
class DetectConfig:
    mc_step: int = 2  # marching-cubes step size (voxels)
    ray_steps: int = 50  # samples along the inverse normal
    ray_min: float = 0.01  # search start (m)
    ray_max: float = 0.08  # search end (m): the gripper's max width
    top_fraction: float = 0.03  # share of pairs, by score, that go to approach selection
    min_pairs: int = 32  # at least this many pairs go on, whatever the fraction
    approaches: int = 32  # approach vectors per pair
    pose_fraction: float = 0.001  # share of collision-checked poses kept (most free points first)
    min_poses: int = 16
    nms_radius: float = 0.02  # metres
    nms_angle: float = 30.0  # degrees
    max_grasps: int = 50


@dataclass(frozen=True)
class EvalConfig:
    rounds: int = 10
    num_objects: int = 5
    mode: str = "pile"
    robot: str = "arm"  # arm | hand
    max_attempts_factor: int = 2  # attempts per round = factor * objects
    max_failures: int = 2  # consecutive failures that end a round


@dataclass(frozen=True)
class Config:
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    labels: LabelsConfig = field(default_factory=LabelsConfig)
    tsdf: TsdfConfig = field(default_factory=TsdfConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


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
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {hint}")  # pragma: no cover


def _build(cls, data: dict, prefix: str):
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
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
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def override(cfg: Config, **settings) -> Config:
    """Return a copy of ``cfg`` with dotted settings replaced, skipping ``None`` values.

    Example: ``override(cfg, **{"labels.max_pairs": 500})``.
    """
    for dotted, value in settings.items():
        if value is None:
            continue
        section, name = dotted.split(".")
        sub = getattr(cfg, section)
        hint = typing.get_type_hints(type(sub))[name]
        sub = dataclasses.replace(sub, **{name: _coerce(value, hint, dotted)})
        cfg = dataclasses.replace(cfg, **{section: sub})
    return cfg
