"""Files that ship with cpn: the TOML profiles and the default checkpoint.

In a checkout they are ``configs/*.toml`` and ``assets/cpn.pt`` at the
project root; an installed wheel carries the same files as package data of
``cpn_data`` (``cpn_data/configs``, ``cpn_data/assets``; see pyproject.toml),
read through :mod:`importlib.resources`.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent


def shipped(relative: str) -> Path:
    """Path of a shipped file, e.g. ``shipped("configs/default.toml")``.

    The installed package data wins; in a checkout (or an editable install)
    the file is taken from the project root. The path may not exist.
    """
    packaged = resources.files("cpn_data").joinpath(relative)
    if packaged.is_file():
        return Path(str(packaged))
    return PROJECT_ROOT / relative
