"""Resource limits on what an input may ask for: the pixels per image (``HDFD_MAX_PIXELS``)
and the memory of the sgm guard's cost volume (``HDFD_SGM_MAX_GIB``).

An image header, a ``--size`` or ``--patch`` option and a RAW file's sensor size are all
checked against :func:`max_pixels` before anything is allocated, so a 1 MB file declaring
30000×30000 px (or ``--size 100000x100000``) is refused at once with one line instead of
exhausting memory. The limit is per image; raise it with the environment variable.

Layer 0: standard library only (the CLI imports it at start-up).
"""

from __future__ import annotations

import math
import os

from hdfd_cli.errors import InputError

MAX_PIXELS_ENV = "HDFD_MAX_PIXELS"
"""Environment variable that overrides the per-image pixel limit."""
DEFAULT_MAX_PIXELS = 2**27
"""134,217,728 px per image (16384×8192; a 100 Mpx medium-format frame fits): one such image
is 1.5 GiB as float32 RGB. Pillow refuses images from 179 Mpx for the same reason."""


def max_pixels() -> int:
    """The pixel limit per image: ``HDFD_MAX_PIXELS`` when set, else `DEFAULT_MAX_PIXELS`.

    Raises:
        InputError: the variable is set to something that is not a positive whole number.
    """
    text = os.environ.get(MAX_PIXELS_ENV, "").strip().replace("_", "")
    if not text:
        return DEFAULT_MAX_PIXELS
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 1 and value == int(value)):
        raise InputError(f"{MAX_PIXELS_ENV}={text!r}: expected a positive whole number of pixels")
    return int(value)


def pixel_limit_problem(width: int, height: int, limit: int | None = None) -> str | None:
    """Why ``width × height`` is refused (None when within ``limit``, default
    :func:`max_pixels`)."""
    limit = max_pixels() if limit is None else limit
    if width * height <= limit:
        return None
    return (
        f"{width}×{height} px ({width * height / 1e6:.1f} Mpx) is above the limit of "
        f"{limit / 1e6:.1f} Mpx per image (set {MAX_PIXELS_ENV} to raise it)"
    )


def check_pixel_count(what: object, width: int, height: int) -> None:
    """Refuse ``width × height`` above :func:`max_pixels`, naming ``what`` and the override.

    Raises:
        InputError: too many pixels.
    """
    problem = pixel_limit_problem(width, height)
    if problem is not None:
        raise InputError(f"{what}: {problem}")


NOISE_PEAK_PHOTONS = (1e-3, 1e16)
"""The photon peaks (at white) shot noise accepts: below 1e-3 photons the scale 1/peak
overflows to inf (a denormal peak gave NaN pixels); above 1e16 the noise is far below float32
resolution and the float32 counts overflow for peaks past 3.4e38."""


SGM_MAX_GIB_ENV = "HDFD_SGM_MAX_GIB"
"""Environment variable that overrides the memory budget of the sgm guard's cost volume."""
DEFAULT_SGM_MAX_GIB = 8.0
"""GiB the sgm guard's volumes may take (`prior_sgm.volume_gib`: 1920×1080 with a 212 px
range needs 3.7, 3840×2160 with 424 px 29)."""


def sgm_max_gib() -> float:
    """The sgm guard's memory budget, GiB: ``HDFD_SGM_MAX_GIB`` when set, else
    `DEFAULT_SGM_MAX_GIB`.

    Raises:
        InputError: the variable is set to something that is not a positive number.
    """
    text = os.environ.get(SGM_MAX_GIB_ENV, "").strip()
    if not text:
        return DEFAULT_SGM_MAX_GIB
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"{SGM_MAX_GIB_ENV}={text!r}: expected a positive number of GiB")
    return value
