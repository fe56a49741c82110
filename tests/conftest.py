"""Shared fixtures: where the real data lives, and a skip when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("LVIO_SHARED_DATA", REPO.parent / "shared" / "data"))

os.environ.setdefault("LVIO_NO_PROGRESS", "1")


def shared_path(*parts: str) -> Path:
    """Path inside ../shared/data, skipping the test (with the reason) when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} (see ../shared/data/README.md)")
    return p


@pytest.fixture
def shared():
    return shared_path
