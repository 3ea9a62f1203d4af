"""Textures of the procedural scenes: sRGB float32 ``(h, w, 3)`` in [0, 1], each deterministic
from its seed (smooth and fractal noise, stripes, checkers, glyph fields).
"""

from __future__ import annotations

import cv2
import numpy as np

from hdfd_cli.errors import InputError

TEXTURE_KINDS = ("noise", "fractal", "stripes", "checkers", "glyphs")


def band_limited_texture(
    seed: int, height: int, width: int, sigma_px: float = 2.5, contrast: float = 0.15
) -> np.ndarray:
    """Colour noise low-passed by a Gaussian of ``sigma_px`` (spectrum ≈ 0 above 0.25 cycles/px).

    Mean 0.5, per-channel standard deviation ``contrast``; linear in the noise (no squashing),
    so it stays band-limited. Returns ``(height, width, 3)`` float32 sRGB.
    """
    rng = np.random.default_rng(seed)
    chans = [_smooth_noise(rng, height, width, sigma_px) for _ in range(3)]
    return np.clip(0.5 + contrast * np.dstack(chans), 0.0, 1.0).astype(np.float32)


def make_texture(kind: str, seed: int, height: int, width: int) -> np.ndarray:
    """A random texture of one of `TEXTURE_KINDS`, ``(height, width, 3)`` float32 sRGB."""
    rng = np.random.default_rng(seed)
    if kind == "noise":
        t = 0.5 + 0.5 * np.tanh(0.8 * _smooth_noise(rng, height, width, rng.uniform(1.2, 6.0)))
    elif kind == "fractal":
        t = 0.5 + 0.5 * np.tanh(0.9 * _fractal_noise(rng, height, width))
    elif kind == "stripes":
        t = stripes(rng, height, width, rng.uniform(0, np.pi))
    elif kind == "checkers":
        t = checkers(rng, height, width)
    elif kind == "glyphs":
        t = _glyph_field(rng, height, width)
    else:
        raise InputError(f"texture: unknown kind {kind!r} (choose from {', '.join(TEXTURE_KINDS)})")
    return colourise(rng, t.astype(np.float32))


def _smooth_noise(rng: np.random.Generator, h: int, w: int, sigma_px: float) -> np.ndarray:
    """Zero-mean unit-variance Gaussian-filtered white noise ``(h, w)`` float32."""
    step = max(1, int(sigma_px // 3))  # coarse noise is made small, filtered, then upsampled
    hs, ws = -(-h // step) + 2, -(-w // step) + 2
    n = rng.standard_normal((hs, ws)).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), sigma_px / step, borderType=cv2.BORDER_REFLECT)
    if step > 1:
        n = cv2.resize(n, (ws * step, hs * step), interpolation=cv2.INTER_CUBIC)
    n = n[:h, :w]
    return (n - n.mean()) / (n.std() + 1e-12)


def _fractal_noise(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """1/f^beta-like noise: octaves of smooth noise from 1.2 px to ~1/4 of the raster."""
    beta = rng.uniform(0.6, 1.2)
    total = np.zeros((h, w), np.float32)
    sigma = 1.2
    while sigma < max(h, w) / 4:
        total += sigma**beta * _smooth_noise(rng, h, w, sigma)
        sigma *= 2.0
    return (total - total.mean()) / (total.std() + 1e-12)


def _grid(h: int, w: int, theta: float) -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    c, s = np.cos(theta), np.sin(theta)
    return x * c + y * s, -x * s + y * c


def stripes(
    rng: np.random.Generator, h: int, w: int, theta: float, period: float | None = None
) -> np.ndarray:
    """Soft square-wave stripes varying along direction theta (0 = along x, i.e. vertical
    stripes; pi/2 = horizontal stripes); edges ≥ ~1.5 px wide (anti-aliased)."""
    period = rng.uniform(6.0, 40.0) if period is None else period
    sharp = min(rng.uniform(0.8, 4.0), period / (1.5 * np.pi))
    u, _ = _grid(h, w, theta)
    return 0.5 + 0.5 * np.tanh(sharp * np.sin(2 * np.pi * u / period + rng.uniform(0, 6.3)))


def checkers(rng: np.random.Generator, h: int, w: int, period: float | None = None) -> np.ndarray:
    period = rng.uniform(8.0, 48.0) if period is None else period
    sharp = min(rng.uniform(1.0, 4.0), period / (1.5 * np.pi))
    u, v = _grid(h, w, rng.uniform(0, np.pi / 2))
    su = np.tanh(sharp * np.sin(np.pi * u / (period / 2)))
    sv = np.tanh(sharp * np.sin(np.pi * v / (period / 2)))
    return 0.5 + 0.5 * su * sv


def _glyph_field(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Rows of random anti-aliased characters (text-like texture), values in [0, 1]."""
    canvas = np.zeros((h, w), np.uint8)
    scale = rng.uniform(0.35, 1.4)
    thick = int(rng.integers(1, 3))
    (_, line_h), _ = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    pitch = int(line_h * rng.uniform(1.4, 2.2)) + 2
    chars = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789"))
    for y in range(line_h + 1, h + line_h, pitch):
        text = "".join(rng.choice(chars, size=max(4, w // max(4, line_h // 2))))
        x = int(rng.integers(-line_h, 1))
        cv2.putText(canvas, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, 255, thick, cv2.LINE_AA)
    return cv2.GaussianBlur(canvas.astype(np.float32) / 255.0, (0, 0), 0.5)


def colourise(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """Map a scalar field t in [0, 1] to a blend of two random sRGB colours."""
    c0, c1 = rng.uniform(0.05, 0.95, size=(2, 3)).astype(np.float32)
    if np.abs(c1 - c0).max() < 0.3:
        c1 = np.where(c0 > 0.5, c0 - 0.4, c0 + 0.4).astype(np.float32)
    return np.clip(c0 + t[..., None] * (c1 - c0), 0.0, 1.0).astype(np.float32)
