"""Shared fixtures: the real datasets in ../shared/data (tests skip cleanly when absent)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("FGO_NAV_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_path(*parts: str) -> Path:
    """Path inside ../shared/data; skips the calling test when it is not there."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared dataset not available: {p}")
    return p


@pytest.fixture
def ucr_dir() -> Path:
    return shared_path("ucr_riverside_rtk")


@pytest.fixture
def hk_dir() -> Path:
    return shared_path("urbannav_hk_static")


@pytest.fixture
def matrtk_dir() -> Path:
    return shared_path("matrtklib_static_rtk")


@pytest.fixture
def drive_dir() -> Path:
    return shared_path("rtklibexplorer_drive")


@pytest.fixture(autouse=True)
def _restore_fgo_nav_log_level():
    """Some tests quieten the package logger; later tests assert on its warnings (caplog)."""
    logger = logging.getLogger("fgo_nav")
    level = logger.level
    yield
    logger.setLevel(level)
