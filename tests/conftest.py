"""Shared test fixtures."""

from __future__ import annotations

import pytest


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
