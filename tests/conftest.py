"""Shared test fixtures, and the ``gpu`` marker's skip.

Markers (declared in pyproject.toml): ``slow`` (long CPU runs), ``fuzz`` (hypothesis runs of
1000+ cases), ``quality`` (the shipped weights' quality gates) and ``gpu`` (skipped without
CUDA). ``make test`` runs everything, ``make test-fast`` none of the first three.
"""

from __future__ import annotations

import pytest


def pytest_collection_modifyitems(config, items):
    """Skip ``gpu`` tests where CUDA is not available (torch is imported only if any)."""
    gpu_items = [item for item in items if item.get_closest_marker("gpu")]
    if not gpu_items:
        return
    import torch

    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs CUDA (torch.cuda.is_available() is false)")
    for item in gpu_items:
        item.add_marker(skip)


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a test module: the tiny networks of the tests run far
    faster (and reproducibly) with one thread than with two on a shared 2-core machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def _restore_root_logging():
    """The CLI configures the root logger (its handler, its level: `-q` sets ERROR); restore
    it after each test, so a CLI test cannot hide the next test's warnings from caplog."""
    import logging

    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
