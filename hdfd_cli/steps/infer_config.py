"""The options of ``hdfd infer`` (:class:`InferConfig`) and the files a triplet gets.

Split from ``hdfd_cli.steps.infer``, which re-exports every name here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hdfd_cli.choices import RANGE_MODES
from hdfd_cli.errors import InputError
from hdfd_cli.optics import OpticsOverride
from hdfd_cli.steps.confidence import CONFIDENCE_FILE
from hdfd_cli.steps.rectify import POINT_FRAME_TEXT

OUTPUT_FILES = ("disparity.pfm", "disparity.png", "disparity_color.png", "disparity.json")
"""Files written per triplet, in writing order (the sidecar last marks the triplet done)."""
SIDECAR = OUTPUT_FILES[-1]
LEGEND_FILE = "disparity_legend.png"
DEPTH_FILES = ("depth.pfm", "points.ply")
ALL_OUTPUT_FILES = (
    *OUTPUT_FILES[:2],
    CONFIDENCE_FILE,
    *DEPTH_FILES,
    OUTPUT_FILES[2],
    LEGEND_FILE,
    SIDECAR,
)
"""Every file a triplet can get, in writing order (the optional ones when asked for)."""


@dataclass(frozen=True)
class InferConfig:
    """Options of ``steps.infer.infer``.

    Attributes:
        batch_size: triplets per forward pass (only same-size triplets share a batch).
        value_range: preview colour range: ``"auto"`` (each map's own min..max),
            ``"shared"`` (min..max over all maps of this run) or a fixed ``(low, high)`` px.
        overwrite: redo triplets whose outputs exist.
        match_exposure: normalise the defocused image to the all-focus one first.
        workers: threads for decoding and for encoding (each pool).
        keep_going: a triplet that cannot be read or written is logged and left out, the
            run goes on, and ``IncompleteRunError`` is raised at the end (instead of
            stopping at the first bad triplet).
        legend: also write ``disparity_legend.png`` (the preview's colour bar).
        legend_inside: draw the colour bar inside ``disparity_color.png``, under the map
            (px ticks; depth ticks in m too with ``depth``); off, the preview is the raw
            colour-mapped map, pixel for pixel, for pipelines.
        depth: also write ``depth.pfm`` (m) and ``points.ply``.
        focal_length_px: rectified focal length for ``depth`` (None: from ``meta.json``).
        baseline_m: baseline for ``depth`` (None: from ``meta.json``).
        point_frame: frame of ``points.ply``: ``rectified`` (the rectified left camera's)
            or ``camera`` (the left camera's own, through ``meta.json``'s R1), see
            ``steps.rectify.point_cloud``.
        optics: optics given on the command line, for models that use them (see
            ``hdfd_cli.optics``).
        confidence: also write ``confidence.pfm`` (``steps.confidence``: float32 [0, 1],
            left view); it needs the right image whatever the method reads.
        min_confidence: in [0, 1]; ``points.ply`` keeps the pixels whose confidence is at
            least this (0: every finite-depth pixel); above 0 it needs ``depth`` and writes
            ``confidence.pfm`` too.
    """

    batch_size: int = 4
    value_range: str | tuple[float, float] = "auto"
    overwrite: bool = False
    match_exposure: bool = False
    workers: int = 2
    keep_going: bool = False
    legend: bool = False
    legend_inside: bool = False
    depth: bool = False
    focal_length_px: float | None = None
    baseline_m: float | None = None
    point_frame: str = "rectified"
    optics: OpticsOverride = field(default_factory=OpticsOverride)
    confidence: bool = False
    min_confidence: float = 0.0

    def __post_init__(self) -> None:
        if self.point_frame not in POINT_FRAME_TEXT:
            raise InputError(f"point frame must be rectified or camera, got {self.point_frame!r}")
        if self.batch_size < 1 or self.workers < 1:
            raise InputError("batch size and workers must be at least 1")
        for name in ("focal_length_px", "baseline_m"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise InputError(f"{name} must be positive, got {value}")
        if isinstance(self.value_range, str):
            if self.value_range not in RANGE_MODES:
                raise InputError(
                    f"--range must be auto, shared or LOW:HIGH, got {self.value_range!r}"
                )
        elif not self.value_range[0] < self.value_range[1]:
            raise InputError(f"--range needs LOW < HIGH, got {self.value_range}")
        if not (math.isfinite(self.min_confidence) and 0.0 <= self.min_confidence <= 1.0):
            raise InputError(f"--min-confidence must be in [0, 1], got {self.min_confidence}")
        if self.min_confidence > 0 and not self.depth:
            raise InputError("--min-confidence filters points.ply: it needs --depth")

    @property
    def confidence_threshold(self) -> float | None:
        """The threshold of ``points.ply`` when a confidence map is made (``confidence`` or
        ``min_confidence`` above 0), else None."""
        if self.confidence or self.min_confidence > 0:
            return float(self.min_confidence)
        return None

    @property
    def outputs(self) -> tuple[str, ...]:
        """The files each triplet gets with these options, in writing order."""
        wanted = set(OUTPUT_FILES) | ({LEGEND_FILE} if self.legend else set())
        wanted |= set(DEPTH_FILES) if self.depth else set()
        wanted |= {CONFIDENCE_FILE} if self.confidence_threshold is not None else set()
        return tuple(name for name in ALL_OUTPUT_FILES if name in wanted)
