"""Process-level settings the `hdfd` entry point applies before torch is imported.

Kept free of heavy imports: it runs at CLI start-up.
"""

from __future__ import annotations

import os
import sys

THP_ENV = "THP_MEM_ALLOC_ENABLE"


def enable_huge_page_tensors() -> bool:
    """Ask PyTorch to back large CPU tensors by transparent huge pages (2 MiB pages).

    A forward pass of the paper-size networks allocates a few GB of fresh activations; with
    4 KiB pages every one is a page fault on first write (measured 0.9 M faults, ~2 s of
    system time per 960x540 fp32 Fusion-Net forward on the project's VM; 50 k faults and
    ~40 % less system time with huge pages, peak RSS +4 %). PyTorch reads the variable once,
    at its first allocation, so this must run before torch is imported; an explicit setting
    in the environment wins. Where the kernel's THP mode is "never", it changes nothing.

    Returns:
        True when the setting can still take effect (torch not imported yet).
    """
    os.environ.setdefault(THP_ENV, "1")
    return "torch" not in sys.modules
