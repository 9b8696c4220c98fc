"""What a measurement ran on (machine, Python, package versions), and a short fingerprint of it.

Clutter rounds repeat exactly within one environment: a cell run twice on one
machine gives the same grasps and outcomes round by round. They do not repeat
across package versions, nor across machines with the same versions: pile
rounds settle differently on another machine (README "Results", "One environment"). So two cells
compared round by round (:func:`cpn_eval.eval_metrics.paired_difference`)
share their rounds' draws always, but their settling only when their
records carry the same fingerprint.
"""
from __future__ import annotations

import copy
import functools
import hashlib
import json
import platform
from importlib import metadata
from pathlib import Path

# the packages whose arithmetic reaches a clutter round or a scene (physics, TSDF, meshes, the network)
PACKAGES = ("numpy", "torch", "pybullet", "trimesh", "manifold3d", "scipy", "scikit-image",
            "opencv-python-headless", "embreex")


def _cpu() -> str:
    """The CPU's model name, family, model and stepping (Linux), else what :mod:`platform` says."""
    info = Path("/proc/cpuinfo")
    if info.is_file():
        fields = {}
        for line in info.read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("vendor_id", "model name", "cpu family", "model", "stepping") and key not in fields:
                fields[key] = value.strip()
            if not line.strip() and fields:
                break  # the first processor's block is enough
        if fields:
            return ", ".join(f"{k} {v}" for k, v in fields.items())
    return platform.processor() or platform.machine()


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


@functools.lru_cache(maxsize=1)
def _describe() -> dict:
    return {"python": platform.python_version(), "system": platform.system(), "machine": platform.machine(),
            "cpu": _cpu(), "packages": {name: _version(name) for name in PACKAGES}}


def describe() -> dict:
    """This machine's environment: python, system, machine, cpu (str), packages ({name: version or None}).

    Not the thread count: batch workers run torch on one thread each whatever the machine.
    """
    return copy.deepcopy(_describe())


def fingerprint(desc: dict | None = None) -> str:
    """12 hex digits naming ``desc`` (default: :func:`describe`); equal environments give equal digits."""
    desc = describe() if desc is None else desc
    return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()[:12]
