"""Locate the ALOHA robot model shipped as package data by gym-aloha.

We only read its files; importing gym_aloha itself would pull in dm_control, which we do not need.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

TRANSFER_CUBE_XML = "bimanual_viperx_transfer_cube.xml"


def aloha_assets_dir() -> Path:
    spec = importlib.util.find_spec("gym_aloha")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError(
            "The ALOHA robot model comes from the 'gym-aloha' package's data files, which is not installed. "
            "Install it with: pip install gym-aloha"
        )
    assets = Path(next(iter(spec.submodule_search_locations))) / "assets"
    if not (assets / TRANSFER_CUBE_XML).is_file():
        raise RuntimeError(f"gym-aloha is installed but {assets / TRANSFER_CUBE_XML} is missing")
    return assets


def transfer_cube_xml() -> Path:
    return aloha_assets_dir() / TRANSFER_CUBE_XML
