"""``disparity_color.png``: the preview ``hdfd infer`` writes, bare or with its colour bar.

Bare (the default) it is the turbo colour map of the disparity, pixel for pixel, for
programs. With ``legend_inside`` the colour bar is drawn under the map
(:func:`hdfd_cli.pictures.legend_inside`: ticks in px, and in metres when the rectified camera
is known), for people; the sidecar records which (``outputs.preview.legend_inside``), so a
rerun asking for the other redoes the preview.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import io


def write_preview(
    path: Path,
    disparity_px: np.ndarray,
    shown: tuple[float, float],
    legend_inside: bool = False,
    camera=None,
    compress: bool = False,
) -> Path:
    """Write the preview of ``disparity_px`` (float32 (H, W) px) in the colours of ``shown``
    (low, high) px; with ``legend_inside`` its colour bar under the map, depth ticks in m when
    ``camera`` (a ``steps.rectify.RectifiedCamera``) is given."""
    if not legend_inside:
        return io.write_disparity_preview(path, disparity_px, shown, compress)
    from hdfd_cli import pictures

    scale = None if camera is None else camera.focal_length_px * camera.baseline_m
    picture = pictures.legend_inside(io.disparity_preview(disparity_px, shown), shown, scale)
    return io.write_png(path, picture, compress)


def legend_inside_of(sidecar: dict[str, Any] | None) -> bool:
    """Whether the preview a parsed sidecar describes has its colour bar inside (a sidecar
    from before the option, or none: False)."""
    try:
        return bool(sidecar["outputs"]["preview"].get("legend_inside", False))
    except (KeyError, TypeError, AttributeError):
        return False
