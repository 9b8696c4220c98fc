"""Fixtures of the training tests; the factory itself is in train_fixtures.py."""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.train.train_fixtures import TINY_TOML, write_scenes


@pytest.fixture(scope="session")
def scenes(tmp_path_factory) -> Path:
    """A data folder OUT with OUT/scenes/ holding four tiny scenes (two volumes each)."""
    out = tmp_path_factory.mktemp("data")
    write_scenes(out, 4)
    return out


@pytest.fixture
def tiny_toml(tmp_path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_TOML)
    return path
