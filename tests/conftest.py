"""Shared test fixtures."""

from pathlib import Path

import pytest

from tools.parity import DATA


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real scans (MOSMAP_DATA, default ../shared/data); tests that need them skip where a clone lacks them."""
    if not DATA.is_dir():
        pytest.skip(f"real scans not found at {DATA} (set MOSMAP_DATA, or keep them in ../shared/data)")
    return DATA
