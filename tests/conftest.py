"""Fixtures shared by every test module."""

from __future__ import annotations

import collections
from pathlib import Path

import pytest
import torch
from ops_samples import BACKENDS_ON_CPU, require_cpp

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


def pytest_collection_modifyitems(config, items):
    """Files with more ``slow`` tests first, the order otherwise kept. ``make test`` hands whole
    files to its pytest-xdist workers in this order, so the longest file (the learning tests,
    about 13 of the suite's 33 CPU minutes) starts at once instead of after the rest."""
    slow = collections.Counter(
        item.nodeid.split("::")[0] for item in items if item.get_closest_marker("slow")
    )
    items.sort(key=lambda item: -slow[item.nodeid.split("::")[0]])


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real sample data folder (``../shared/data``); skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real sample data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(params=BACKENDS_ON_CPU)
def backend(request, monkeypatch):
    """Each CPU backend of flowdepth_ops in turn, forced for the test (cpp skips when not built,
    and fails instead under FLOWDEPTH_REQUIRE_CPP=1)."""
    if request.param == "cpp":
        require_cpp()
    monkeypatch.setenv("FLOWDEPTH_OPS_BACKEND", request.param)
    return request.param


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a whole module (``pytestmark = pytest.mark.usefixtures("one_thread")``):
    two OpenMP threads on a busy 2-core machine spin against each other (model forward+backward
    measured 10x slower than on one thread)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
