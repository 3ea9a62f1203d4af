"""Process-level settings the `hdfd` entry point applies: huge pages for torch (before it is
imported) and SIGTERM handled like Ctrl-C.

Kept free of heavy imports: it runs at CLI start-up.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator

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


@contextlib.contextmanager
def terminate_gracefully() -> Iterator[None]:
    """While the block runs, SIGTERM raises `hdfd_cli.errors.Terminated` in the main thread.

    The command then unwinds as on Ctrl-C: ``with`` blocks release the output folder's lock
    and remove temporaries, and the entry point prints one line and exits 143 (128 + 15).
    A second SIGTERM during that unwinding is ignored, so the clean-up finishes. The
    previous handler is restored afterwards; outside the main thread nothing changes.
    """
    import signal
    import threading

    from hdfd_cli.errors import Terminated

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        _quiet_pool_teardown()
        _TERMINATION.append(signum)  # if the raise below is swallowed, the next check sees it
        raise Terminated()

    _TERMINATION.clear()
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
        stop_if_terminated()  # the block ended normally: was a SIGTERM swallowed on the way?
    finally:
        signal.signal(signal.SIGTERM, previous)
        _TERMINATION.clear()


_TERMINATION: list[int] = []
"""Signals `terminate_gracefully`'s handler received (its exception can be lost: raised
while the interpreter runs a weakref callback or ``__del__``, e.g. inside an import's module
lock, Python prints "Exception ignored" and goes on)."""


def stop_if_terminated() -> None:
    """Raise `hdfd_cli.errors.Terminated` when a SIGTERM arrived whose exception was lost:
    long loops call it at their safe points (a finished triplet, a training step)."""
    if _TERMINATION:
        from hdfd_cli.errors import Terminated

        raise Terminated()


def _quiet_pool_teardown() -> None:
    """From now on, a worker pool's manager thread that trips over a future the unwinding
    already cancelled stays silent: CPython 3.11's ``ProcessPoolExecutor`` then raises
    ``InvalidStateError`` in its thread (``terminate_broken`` sets an exception on a cancelled
    future) and the default hook would print its traceback after the one-line message.
    Every other thread exception still goes to the previous hook."""
    import concurrent.futures
    import threading

    previous = threading.excepthook

    def hook(args: threading.ExceptHookArgs) -> None:
        if isinstance(args.exc_value, concurrent.futures.InvalidStateError):
            return
        previous(args)

    threading.excepthook = hook
