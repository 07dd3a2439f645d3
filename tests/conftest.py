"""Shared pytest setup: x64 off by default (the package runs float32); shared/ locator."""

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} is absent (it holds research-licensed data that a user's clone lacks)")
    return SHARED
