"""The disparity range a method searches when none is given (torch-free, no imports).

Used by the models (`methods.model`) and the training-free hybrid (`methods.classical`), so
both search the same range on the same image.
"""

from __future__ import annotations

import math


def default_search_range_px(width_px: int) -> float:
    """The hypothesis range a cost-volume model searches when none is given: 20 % of the
    image width (192 px at 960 px, 56 px at 256 px), at least 32 px, rounded up to a
    multiple of 8. (A range below the network's matched 96 px is matched on an enlarged
    image, up to its ``max_upscale``, with finer hypotheses.)"""
    return float(max(32, 8 * math.ceil(0.2 * width_px / 8)))


def searched_range_px(requested_px: float | None, width_px: int) -> float:
    """The range a method searches on an image ``width_px`` wide: the one requested (None:
    :func:`default_search_range_px`), at most the width. No point seen in both views lies
    farther apart than the image is wide, and a larger range (``--max-disparity 1e300``)
    would only size a cost volume beyond memory or a C integer."""
    requested = default_search_range_px(width_px) if requested_px is None else requested_px
    return float(min(requested, max(width_px, 1)))


NETWORK_MIN_RANGE_PX = 192.0
"""The smallest default range a large image's network search is cut to (the default at
960 px wide, where the shipped networks work: a 96-px matched range at scale 0.5)."""


def network_range_px(default_px: float, scene_px: float | None) -> float:
    """The range a network searches on an image whose default range is ``default_px`` and
    whose scene spans ``scene_px`` (None: unknown): ``1.25·scene + 8`` rounded up to a
    multiple of 8, between `NETWORK_MIN_RANGE_PX` and the default.

    At 1920×1080 the default (384 px) matches on a quarter-size image, and a shipped network
    there was 20× worse than at its scene's range (procedural seed 411: 66.5 px MAE at 384,
    3.0 px at 192); below 960 px wide the default is kept as it is."""
    if scene_px is None or default_px <= NETWORK_MIN_RANGE_PX:
        return default_px
    wanted = 8.0 * math.ceil((1.25 * scene_px + 8.0) / 8.0)
    return float(min(default_px, max(NETWORK_MIN_RANGE_PX, wanted)))
