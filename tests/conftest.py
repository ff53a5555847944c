"""Shared test fixtures."""

from pathlib import Path

import pytest
import torch

from tools.parity import DATA


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real scans (MOSMAP_DATA, default ../shared/data); tests that need them skip where a clone lacks them."""
    if not DATA.is_dir():
        pytest.skip(f"real scans not found at {DATA} (set MOSMAP_DATA, or keep them in ../shared/data)")
    return DATA


@pytest.fixture(params=[1, 2], ids=["one thread", "two threads"])
def torch_threads(request):
    """torch on one thread (as the pipeline runs the network by default), then on two."""
    threads = torch.get_num_threads()
    torch.set_num_threads(request.param)
    yield request.param
    torch.set_num_threads(threads)
