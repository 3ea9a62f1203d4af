"""Shapes of the procedural objects: coverage masks ``(h, w)`` float32 in [0, 1], drawn at 4x
and area-averaged (ellipses, polygons, stars, rings, frames, fences, wheels, sticks,
glyphs).
"""

from __future__ import annotations

import cv2
import numpy as np

from hdfd_cli.errors import InputError

SHAPE_KINDS = ("ellipse", "polygon", "star", "ring", "frame", "fence", "wheel", "stick", "glyph")


_PAD_PX = 3  # empty texels around every object raster (cubic support + margin)


_SUPERSAMPLE = 4  # coverage masks are drawn at 4x and area-averaged


def make_shape(kind: str, seed: int, radius_px: float) -> np.ndarray:
    """Coverage mask of one of `SHAPE_KINDS`, centred in a square raster with empty borders.

    Args:
        kind: shape family (``ring``/``frame``/``wheel``/``glyph`` have holes; ``fence``,
            ``wheel`` and ``stick`` have thin parts 1.5–4 px wide).
        seed: randomises proportions and orientation.
        radius_px: outer radius of the shape (px).

    Returns:
        ``(n, n)`` float32 coverage with n = 2·ceil(radius_px) + 2·pad + 1.
    """
    if kind not in SHAPE_KINDS:
        raise InputError(f"shape: unknown kind {kind!r} (choose from {', '.join(SHAPE_KINDS)})")
    rng = np.random.default_rng(seed)
    n = 2 * (int(np.ceil(radius_px)) + _PAD_PX) + 1
    canvas = np.zeros((n * _SUPERSAMPLE, n * _SUPERSAMPLE), np.uint8)
    centre = n * _SUPERSAMPLE / 2.0
    _DRAWERS[kind](canvas, rng, centre, radius_px * _SUPERSAMPLE)
    return cv2.resize(canvas, (n, n), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


def _pts(centre: float, radii: np.ndarray, angles: np.ndarray) -> np.ndarray:
    xy = centre + np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    return np.round(xy).astype(np.int32)


def _thin_px(rng: np.random.Generator) -> int:
    return max(1, round(rng.uniform(1.5, 4.0) * _SUPERSAMPLE))


def _draw_ellipse(canvas, rng, centre, r) -> None:
    axes = (int(r), int(r * rng.uniform(0.4, 1.0)))
    c = (int(centre), int(centre))
    cv2.ellipse(canvas, c, axes, rng.uniform(0, 180), 0, 360, 255, -1, cv2.LINE_8)


def _draw_polygon(canvas, rng, centre, r) -> None:
    k = int(rng.integers(3, 9))
    angles = np.sort(rng.uniform(0, 2 * np.pi, k))
    cv2.fillPoly(canvas, [_pts(centre, r * rng.uniform(0.75, 1.0, k), angles)], 255)


def _draw_star(canvas, rng, centre, r) -> None:
    k = int(rng.integers(5, 10))
    angles = rng.uniform(0, 2 * np.pi) + np.arange(2 * k) * np.pi / k
    radii = np.where(np.arange(2 * k) % 2 == 0, r, r * rng.uniform(0.35, 0.6))
    cv2.fillPoly(canvas, [_pts(centre, radii, angles)], 255)


def _draw_ring(canvas, rng, centre, r) -> None:
    c, angle = (int(centre), int(centre)), rng.uniform(0, 180)
    ratio, inner = rng.uniform(0.6, 1.0), rng.uniform(0.45, 0.8)
    cv2.ellipse(canvas, c, (int(r), int(r * ratio)), angle, 0, 360, 255, -1)
    cv2.ellipse(canvas, c, (int(r * inner), int(r * ratio * inner)), angle, 0, 360, 0, -1)


def _draw_frame(canvas, rng, centre, r) -> None:
    angle = rng.uniform(0, np.pi / 2)
    corners = angle + np.array([0.25, 0.75, 1.25, 1.75]) * np.pi
    cv2.fillPoly(canvas, [_pts(centre, np.full(4, r), corners)], 255)
    cv2.fillPoly(canvas, [_pts(centre, np.full(4, r * rng.uniform(0.4, 0.8)), corners)], 0)


def _draw_fence(canvas, rng, centre, r) -> None:
    half = r / np.sqrt(2)
    k = int(rng.integers(3, 8))
    pos = np.linspace(centre - half, centre + half, k)
    lo, hi = int(centre - half), int(centre + half)
    for p in pos:
        cv2.line(canvas, (int(p), lo), (int(p), hi), 255, _thin_px(rng))
        if rng.uniform() < 0.7:
            cv2.line(canvas, (lo, int(p)), (hi, int(p)), 255, _thin_px(rng))
    rot = cv2.getRotationMatrix2D((centre, centre), rng.uniform(-30, 30), 1.0)
    canvas[...] = cv2.warpAffine(canvas, rot, canvas.shape[::-1], flags=cv2.INTER_NEAREST)


def _draw_wheel(canvas, rng, centre, r) -> None:
    c = (int(centre), int(centre))
    rim = max(_thin_px(rng), int(r * rng.uniform(0.05, 0.15)))
    cv2.circle(canvas, c, int(r - rim / 2), 255, rim)
    for a in rng.uniform(0, 2 * np.pi) + np.arange(int(rng.integers(3, 13))) * 2 * np.pi / 12:
        end = (int(centre + r * np.cos(a)), int(centre + r * np.sin(a)))
        cv2.line(canvas, c, end, 255, _thin_px(rng))
    cv2.circle(canvas, c, int(r * rng.uniform(0.1, 0.25)), 255, -1)


def _draw_stick(canvas, rng, centre, r) -> None:
    for _ in range(int(rng.integers(1, 4))):
        a = rng.uniform(0, np.pi)
        dx, dy = r * np.cos(a), r * np.sin(a)
        p0 = (int(centre - dx), int(centre - dy))
        p1 = (int(centre + dx), int(centre + dy))
        cv2.line(canvas, p0, p1, 255, _thin_px(rng))


def _draw_glyph(canvas, rng, centre, r) -> None:
    ch = str(rng.choice(list("ABDOPQR08&%#@")))
    thick = max(2, int(r * rng.uniform(0.12, 0.25)))
    font = cv2.FONT_HERSHEY_SIMPLEX
    (w, h), _ = cv2.getTextSize(ch, font, 1.0, thick)
    scale = 1.6 * r / max(w, h)
    thick = max(2, int(thick * scale))
    (w, h), _ = cv2.getTextSize(ch, font, scale, thick)
    org = (int(centre - w / 2), int(centre + h / 2))
    cv2.putText(canvas, ch, org, font, scale, 255, thick, cv2.LINE_8)


_DRAWERS = {
    "ellipse": _draw_ellipse,
    "polygon": _draw_polygon,
    "star": _draw_star,
    "ring": _draw_ring,
    "frame": _draw_frame,
    "fence": _draw_fence,
    "wheel": _draw_wheel,
    "stick": _draw_stick,
    "glyph": _draw_glyph,
}
