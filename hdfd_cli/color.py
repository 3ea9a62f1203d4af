"""sRGB transfer functions (IEC 61966-2-1) on numpy arrays or torch tensors.

Images on disk (PNG triplets, FlyingThings3D frames) are sRGB-encoded. Physical operations —
averaging light over an aperture, shot noise — happen on linear intensities. These two
functions are the only conversion points; both accept values in [0, 1] and are exact
inverses of each other (to float32 rounding).
"""

from __future__ import annotations

from typing import TypeVar

T = TypeVar("T")

_A = 0.055
_THRESH_ENCODED = 0.04045
_THRESH_LINEAR = 0.0031308


def srgb_to_linear(encoded: T) -> T:
    """Decode sRGB values in [0, 1] to linear intensities in [0, 1].

    Works on numpy arrays and torch tensors of any shape (element-wise).
    """
    x = encoded.clip(0.0, 1.0)
    low = x / 12.92
    high = ((x + _A) / (1.0 + _A)) ** 2.4
    return _where(x <= _THRESH_ENCODED, low, high)


def linear_to_srgb(linear: T) -> T:
    """Encode linear intensities in [0, 1] as sRGB values in [0, 1] (element-wise)."""
    x = linear.clip(0.0, 1.0)
    low = x * 12.92
    high = (1.0 + _A) * x ** (1.0 / 2.4) - _A
    return _where(x <= _THRESH_LINEAR, low, high)


def _where(cond, a, b):
    if hasattr(cond, "dtype") and type(cond).__module__.startswith("torch"):
        import torch

        return torch.where(cond, a, b)
    import numpy as np

    return np.where(cond, a, b).astype(a.dtype, copy=False)
