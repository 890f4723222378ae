"""Shared fixtures. Compiled solvers go to a cache made for this test session, so the suite
exercises the real generate-compile-load path and never reads a stale cache."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

_CACHE = Path(tempfile.mkdtemp(prefix="ndmpc-test-cache-"))
os.environ["NDMPC_CACHE_DIR"] = str(_CACHE)

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="session")
def solver_cache() -> Path:
    return _CACHE


@pytest.fixture(scope="session")
def configs() -> Path:
    return CONFIGS
