"""Drawing for the pictures hdfd writes: readable labels and colour bars with a scale.

Pure numpy/OpenCV on uint8 (H, W, 3) RGB arrays; no files, no printing. Used by
``hdfd_cli.steps.report`` (the evaluate grid) and ``hdfd_cli.steps.infer``
(``disparity_legend.png``, and the preview with its bar inside, :func:`legend_inside`).
The disparity bar is drawn with ``io.disparity_preview`` itself, so its colours are exactly
those of the maps it explains.
"""

from __future__ import annotations

import math

import numpy as np

from hdfd_cli import io

FONT_SCALE = 0.45
PLATE_ALPHA = 0.6
"""Opacity of the dark plate under a label (0: none, 1: opaque black)."""
WHITE = (255, 255, 255)
BLACK = (0, 0, 0)


def ascii_text(text: str) -> str:
    """OpenCV's Hershey fonts draw ASCII only: anything else becomes ``?``."""
    return text.encode("ascii", "replace").decode("ascii")


def draw_label(
    image: np.ndarray, text: str, origin_xy: tuple[int, int], scale: float = FONT_SCALE
) -> None:
    """Write ``text`` in place, readable on any background: white letters, outlined in black,
    on a translucent dark plate. ``origin_xy``: the text's bottom-left corner, px."""
    import cv2

    if not text:
        return
    text = ascii_text(text)
    font = cv2.FONT_HERSHEY_SIMPLEX
    (w, h), base = cv2.getTextSize(text, font, scale, 1)
    x, y = origin_xy
    top, bottom = max(0, y - h - 3), min(image.shape[0], y + base)
    left, right = max(0, x - 3), min(image.shape[1], x + w + 3)
    plate = image[top:bottom, left:right].astype(np.float32) * (1.0 - PLATE_ALPHA)
    image[top:bottom, left:right] = np.rint(plate).astype(np.uint8)
    cv2.putText(image, text, (x, y), font, scale, BLACK, 3, cv2.LINE_AA)
    cv2.putText(image, text, (x, y), font, scale, WHITE, 1, cv2.LINE_AA)


def draw_text(
    image: np.ndarray,
    text: str,
    origin_xy: tuple[int, int],
    scale: float = FONT_SCALE,
    color: tuple[int, int, int] = BLACK,
) -> None:
    """Plain text in place (for white strips): ``origin_xy`` is its bottom-left corner."""
    import cv2

    if text:
        cv2.putText(
            image,
            ascii_text(text),
            origin_xy,
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            color,
            1,
            cv2.LINE_AA,
        )


def text_width(text: str, scale: float = FONT_SCALE) -> int:
    """Width in px of ``text`` as :func:`draw_text` draws it."""
    import cv2

    return cv2.getTextSize(ascii_text(text), cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]


def nice_ticks(low: float, high: float, max_ticks: int = 6) -> list[float]:
    """Round tick values (steps of 1, 2 or 5 × 10^k) inside [low, high], at most ``max_ticks``."""
    span = high - low
    if not span > 0 or not math.isfinite(span):
        return [low]
    for step_ in _steps(span / max(1, max_ticks - 1)):
        first = math.ceil(low / step_ - 1e-9) * step_
        ticks = [first + i * step_ for i in range(int((high - first) / step_ + 1e-9) + 1)]
        if len(ticks) <= max_ticks:
            return [round(t, 10) for t in ticks]
    return [low, high]


def _steps(raw_step: float):
    exponent = math.floor(math.log10(raw_step))
    for e in (exponent, exponent + 1, exponent + 2):
        for mantissa in (1, 2, 5):
            yield mantissa * 10.0**e


def disparity_bar(
    value_range_px: tuple[float, float], length_px: int, thickness_px: int = 12
) -> np.ndarray:
    """Turbo ramp from low (left) to high (right) px, uint8 (thickness, length, 3) RGB, in
    the colours of ``io.disparity_preview`` with the same range."""
    low, high = value_range_px
    ramp = np.linspace(low, high, length_px, dtype=np.float64).astype(np.float32)
    return io.disparity_preview(np.tile(ramp, (thickness_px, 1)), (low, high))


def error_bar(max_px: float, length_px: int, thickness_px: int = 12) -> np.ndarray:
    """Inferno ramp 0 → ``max_px`` (the evaluate error tiles), uint8 (thickness, length, 3)."""
    import cv2

    levels = np.tile(np.rint(np.linspace(0, 255, length_px)).astype(np.uint8), (thickness_px, 1))
    return cv2.cvtColor(cv2.applyColorMap(levels, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def colorbar_strip(
    bar: np.ndarray,
    value_range: tuple[float, float],
    title: str,
    unit: str = "px",
    width_px: int | None = None,
    top_label: str | None = None,
) -> np.ndarray:
    """A white strip: ``title`` on the left, ``bar`` with tick marks and values below it.

    Args:
        bar: uint8 (t, L, 3) colour ramp, ``value_range[0]`` at its left end.
        value_range: values at the bar's two ends.
        title: text left of the bar (``"disparity (px)"``).
        unit: appended to the last tick label.
        width_px: strip width (default: just wide enough).
        top_label: the label of the high end when it is not just the value (``"5+"``).

    Returns:
        uint8 (36, width, 3) RGB.
    """
    thickness, length = bar.shape[:2]
    x0 = text_width(title) + 14
    width = width_px if width_px is not None else x0 + length + 40
    strip = np.full((max(36, thickness + 24), width, 3), 255, np.uint8)
    shown = min(length, max(0, width - x0 - 4))
    strip[4 : 4 + thickness, x0 : x0 + shown] = bar[:, :shown]
    draw_text(strip, title, (4, 4 + thickness))
    low, high = value_range
    ticks = nice_ticks(low, high)
    for i, value in enumerate(ticks):
        frac = 0.0 if high == low else (value - low) / (high - low)
        x = x0 + int(round(frac * (length - 1)))
        if x >= x0 + shown:
            break
        strip[4 + thickness : 8 + thickness, x] = BLACK
        text = _tick_text(value, ticks)
        if i == len(ticks) - 1:
            text = f"{top_label or text} {unit}"
        draw_text(
            strip,
            text,
            (max(0, x - text_width(text.split(" ")[0]) // 2), thickness + 21),
            scale=0.4,
        )
    return strip


def _tick_text(value: float, ticks: list[float]) -> str:
    step_ = ticks[1] - ticks[0] if len(ticks) > 1 else 1.0
    decimals = max(0, -math.floor(math.log10(step_))) if step_ > 0 else 2
    return f"{value:.{decimals}f}"


def disparity_legend(value_range_px: tuple[float, float], width_px: int = 420) -> np.ndarray:
    """The colour bar of a disparity preview (``disparity_legend.png``): uint8 RGB with the
    range used written in its title, ticks in px."""
    low, high = value_range_px
    title = f"disparity {low:.2f}-{high:.2f} px"
    probe = text_width(title) + 14
    bar = disparity_bar(value_range_px, max(32, width_px - probe - 40))
    return colorbar_strip(bar, value_range_px, title, width_px=width_px)


LEGEND_MIN_WIDTH_PX = 360
"""A picture with its colour bar inside is at least this wide (narrower maps get a white
margin on the right), so the tick labels stay readable."""


def legend_inside(
    preview: np.ndarray,
    value_range_px: tuple[float, float],
    depth_scale_px_m: float | None = None,
) -> np.ndarray:
    """A disparity preview with its colour bar drawn under the map, in the same picture.

    The map keeps its pixels (rows ``0..H-1``, columns ``0..W-1``, unscaled); below it a
    white strip carries the bar in the preview's own colours, ticks in px and the range in
    its title. With ``depth_scale_px_m`` (f·B: rectified focal length px × baseline m) a
    second row of ticks gives the depth ``Z = f·B/d`` in metres at the same colours.

    Args:
        preview: uint8 (H, W, 3) RGB, ``io.disparity_preview`` of the map with
            ``value_range_px``.
        value_range_px: (low, high) px the preview's colours span.
        depth_scale_px_m: f·B for the depth ticks, or None (no depth row).

    Returns:
        uint8 (H + strip, max(W, LEGEND_MIN_WIDTH_PX), 3) RGB.
    """
    h, w = preview.shape[:2]
    width = max(w, LEGEND_MIN_WIDTH_PX)
    low, high = value_range_px
    title = f"disparity {low:.2f}-{high:.2f} px"
    x0 = text_width(title) + 14
    bar = disparity_bar(value_range_px, max(32, width - x0 - 40))
    strips = [colorbar_strip(bar, value_range_px, title, width_px=width)]
    if depth_scale_px_m is not None:
        strips.append(depth_ticks_strip(value_range_px, depth_scale_px_m, x0, bar.shape[1], width))
    picture = np.full((h + sum(s.shape[0] for s in strips), width, 3), 255, np.uint8)
    picture[:h, :w] = preview[..., :3]
    np.concatenate(strips, axis=0, out=picture[h:])
    return picture


def depth_ticks_strip(
    value_range_px: tuple[float, float],
    depth_scale_px_m: float,
    x0: int,
    length_px: int,
    width_px: int,
) -> np.ndarray:
    """Depth labels (m) for a disparity bar drawn from ``x0`` over ``length_px`` columns.

    Round depths (1, 1.5, 2, 3, 5, 7 × 10^k m) between the nearest and the farthest depth of the
    range are placed where their disparity ``f·B/Z`` sits on the bar, the nearest first,
    dropping any that would touch a neighbour's label.

    Returns:
        uint8 (22, width_px, 3) RGB: ``depth (m)`` on the left, then the labels.
    """
    import cv2

    strip = np.full((22, width_px, 3), 255, np.uint8)
    draw_text(strip, "depth (m)", (4, 15))
    low, high = value_range_px
    span = high - low
    if not (high > 0 and span > 0 and depth_scale_px_m > 0):
        return strip
    near_m = depth_scale_px_m / high
    far_m = depth_scale_px_m / low if low > 0 else near_m * 1e3
    taken: list[tuple[int, int]] = []
    for depth_m in _round_values(near_m, far_m):
        x = x0 + int(round((depth_scale_px_m / depth_m - low) / span * (length_px - 1)))
        text = _depth_text(depth_m)
        half = text_width(text, 0.4) // 2
        left, right = x - half, x + half
        if left < x0 - 4 or right > width_px - 2:
            continue
        if any(left < b + 8 and right > a - 8 for a, b in taken):
            continue
        taken.append((left, right))
        cv2.line(strip, (x, 0), (x, 3), BLACK, 1)
        draw_text(strip, text, (left, 16), scale=0.4)
    return strip


def _round_values(near: float, far: float) -> list[float]:
    """Round values (1, 1.5, 2, 3, 5, 7 × 10^k) in [near, far], nearest first."""
    values = []
    for exponent in range(math.floor(math.log10(near)), math.ceil(math.log10(far)) + 1):
        for mantissa in (1, 1.5, 2, 3, 5, 7):
            value = mantissa * 10.0**exponent
            if near <= value <= far:
                values.append(value)
    return values


def _depth_text(depth_m: float) -> str:
    return f"{depth_m:g}" if depth_m >= 0.01 else f"{depth_m:.3g}"
