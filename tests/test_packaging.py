"""The installed wheel: profiles and the default checkpoint ship as package data.

Builds the wheel from a copy of the sources (no network, no build isolation),
installs it with ``--no-deps --target`` into a folder outside the checkout and
runs the installed ``cpn`` from there with only that folder on the path (the
dependencies come from the interpreter running the tests).
"""
import json
import os
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from cpn_data.resources import PROJECT_ROOT
from cpn_data.store import SceneData, write_scene
from tests.eval.synthetic import cube_on_table, grid_for

SOURCES = ("pyproject.toml", "README.md", "LICENSE", "cli.py", "cpn_data", "cpn_train", "cpn_eval", "configs", "assets")


def _run(args, cwd, env=None, timeout=120):
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(folder holding the installed packages, environment that sees only it)."""
    setuptools = pytest.importorskip("setuptools", reason="building the wheel without build isolation needs setuptools")
    if int(setuptools.__version__.split(".")[0]) < 77:
        pytest.skip("pyproject.toml's SPDX license needs setuptools 77 or newer to build without isolation")
    src, wheels, target = (tmp_path_factory.mktemp(n) for n in ("src", "wheels", "site"))
    for name in SOURCES:
        copy = shutil.copytree if (PROJECT_ROOT / name).is_dir() else shutil.copy2
        copy(PROJECT_ROOT / name, src / name, **({"ignore": shutil.ignore_patterns("__pycache__")}
                                                 if (PROJECT_ROOT / name).is_dir() else {}))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    res = _run(pip + ["wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q", "-w", str(wheels), "."], src)
    assert res.returncode == 0, res.stderr
    wheel = next(wheels.glob("cpn-*.whl"))
    with zipfile.ZipFile(wheel) as whl:
        info = "-".join(wheel.name.split("-")[:2]) + ".dist-info"  # cpn-<version>.dist-info
        assert "License-Expression: MIT" in whl.read(f"{info}/METADATA").decode()
        assert f"{info}/licenses/LICENSE" in whl.namelist()
    res = _run(pip + ["install", "--no-deps", "--no-index", "-q", "--target", str(target), str(wheel)], wheels)
    assert res.returncode == 0, res.stderr
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"PYTHONPATH": str(target)}
    return target, env


def _cpn(installed, *args, cwd):
    target, env = installed
    return _run([sys.executable, str(target / "bin" / "cpn"), *args], cwd, env)


def test_the_wheel_carries_the_profiles_and_the_checkpoint(installed, tmp_path):
    target, env = installed
    res = _run([sys.executable, "-c", "import cpn_data.config as c, cpn_eval.detect as d; "
                "print(c.DEFAULT_CONFIG); print(d.DEFAULT_CHECKPOINT)"], tmp_path, env)
    assert res.returncode == 0, res.stderr
    config, checkpoint = res.stdout.split()
    assert config.startswith(str(target)) and checkpoint.startswith(str(target))
    assert (target / "cpn_data" / "configs" / "paper.toml").is_file()


def test_installed_commands_run_outside_the_checkout(installed, tmp_path):
    res = _cpn(installed, "objects", "primitives", cwd=tmp_path)
    assert res.returncode == 0 and "191 objects" in res.stdout, res.stderr
    res = _cpn(installed, "label-meshes", "--objects", "primitives", "--out", "out", "--limit", "2",
               "--max-pairs", "50", "--no-png", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout[res.stdout.index("{"):])["labelled"] == 2

    grid = grid_for()
    vol = cube_on_table(0.04, grid)
    write_scene(tmp_path / "cube.h5", SceneData(
        voxel_size=grid.voxel_size, origin=np.asarray(grid.origin), truncation=vol.truncation, seed=0,
        num_objects=1, tsdf={4: vol.tsdf}, tsdf_clean=vol.tsdf, names=["cube"],
        poses=np.eye(4, dtype=np.float32)[None], scales=np.ones(1, np.float32),
        pos=np.zeros((0, 2, 3), np.float32), neg=np.zeros((0, 2, 3), np.float32),
        intrinsics=np.eye(3, dtype=np.float32), extrinsics=np.tile(np.eye(4, dtype=np.float32), (4, 1, 1))))
    res = _cpn(installed, "detect", "cube.h5", "--scorer", "cpn", "--out", "g.json", "--device", "cpu",
               "--config", str(installed[0] / "cpn_data" / "configs" / "paper.toml"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    grasps = json.loads((tmp_path / "g.json").read_text())
    assert grasps["checkpoint"].startswith(str(installed[0])) and grasps["grasps"]


def test_the_constraints_pin_every_dependency_exactly():
    """constraints.txt (``make install CONSTRAINTS=constraints.txt``) names one exact version of each
    dependency in pyproject.toml, torch the Makefile's."""
    import re

    from cpn_data.config import tomllib  # tomli before Python 3.11

    project = tomllib.loads((PROJECT_ROOT / "pyproject.toml").read_text())["project"]
    wanted = project["dependencies"] + project["optional-dependencies"]["test"]
    names = {re.split(r"[<>=;!~ \[]", d, maxsplit=1)[0].lower() for d in wanted if "python_version < '3.11'" not in d}
    pins = {}
    for line in (PROJECT_ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, sep, version = line.partition("==")
            assert sep and re.fullmatch(r"[0-9][0-9a-z.+]*", version), line
            pins[name.lower()] = version
    assert set(pins) == names
    torch = re.search(r"^TORCH\s*:=\s*torch==(\S+)", (PROJECT_ROOT / "Makefile").read_text(), re.M).group(1)
    assert pins["torch"] == torch
