"""Sensor shot noise: Poisson in linear light, exact for small counts and a skew-corrected
normal approximation above (:func:`add_poisson_noise`).
"""

from __future__ import annotations

import numpy as np

from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.errors import InputError
from hdfd_cli.limits import NOISE_PEAK_PHOTONS

_EXACT_POISSON_BELOW = 20.0
"""Expected photon counts below this are drawn exactly; above, by the skew-corrected normal."""


def add_poisson_noise(
    image_linear: np.ndarray, peak_photons: float, rng: np.random.Generator
) -> np.ndarray:
    """Shot noise: ``Poisson(λ·x)/λ`` for linear x in [0, 1], λ = photons at full scale.

    Counts with mean ``μ = λ·x < _EXACT_POISSON_BELOW`` are exact Poisson draws
    (`numpy.random.Generator.poisson`, slow for large means). Larger means use the normal
    approximation with the first Cornish–Fisher (skewness) term, rounded to an integer:
    ``⌊μ + √μ·z + (z² − 1)/6 + ½⌋`` with z standard normal. From μ = 20 up this matches the
    Poisson mean, variance (+0.8 % at μ = 20, less above) and skewness, and its total
    variation distance to the Poisson law is ≈ 0.001 (the plain normal approximation: 0.03
    at μ = 20, 0.005 at μ = 1000). One normal per pixel is drawn first, then the exact draws,
    so the result is deterministic for a given ``rng`` state.

    Returns float32 linear RGB clipped to [0, 1].
    """
    low, high = NOISE_PEAK_PHOTONS
    if not low <= peak_photons <= high:
        raise InputError(f"noise peak must be {low:g} to {high:g} photons, got {peak_photons}")
    mean = np.clip(np.asarray(image_linear, dtype=np.float32), 0.0, 1.0)
    mean *= np.float32(peak_photons)
    z = rng.standard_normal(mean.shape, dtype=np.float32)
    counts = np.sqrt(mean) * z
    counts += mean
    z *= z
    z -= np.float32(1.0)
    z *= np.float32(1.0 / 6.0)
    counts += z
    counts += np.float32(0.5)
    np.floor(counts, out=counts)
    small = mean < _EXACT_POISSON_BELOW
    counts[small] = rng.poisson(mean[small])
    counts *= np.float32(1.0 / peak_photons)
    return np.clip(counts, 0.0, 1.0, out=counts)


def add_poisson_noise_srgb(
    image_srgb: np.ndarray, peak_photons: float, rng: np.random.Generator
) -> np.ndarray:
    """`add_poisson_noise` on an sRGB image (decode, noise in linear light, re-encode)."""
    linear = srgb_to_linear(np.asarray(image_srgb, dtype=np.float32))
    return linear_to_srgb(add_poisson_noise(linear, peak_photons, rng)).astype(np.float32)
