"""Evaluation reports: the Table 1 rows as JSON, CSV and markdown, and the Fig. 4-style grid.

Pure numpy/OpenCV; no torch, no printing. ``hdfd_cli.steps.evaluate.evaluate`` fills an
:class:`EvaluationReport`; ``cli.py`` renders it (rich table on stderr, ``--format`` on stdout).
"""

from __future__ import annotations

import csv
import io as _stringio
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import io, pictures
from hdfd_cli.choices import FIGURE_LAYOUTS as FIGURE_LAYOUTS
from hdfd_cli.steps import metrics

COLUMNS = (
    ("method", "Method"),
    ("bad_1px_pct", ">1 px (%)"),
    ("bad_3px_pct", ">3 px (%)"),
    ("bad_5px_pct", ">5 px (%)"),
    ("mae_px", "MAE (px)"),
    ("seconds_per_image", "Time (s)"),
)
"""(key, heading) of the table columns, as in the paper's Table 1."""

ERROR_MAP_MAX_PX = 5.0
"""Error maps in the figure saturate at this error (the largest Table 1 threshold)."""
TILE_WIDTH_PX = 240
"""Width of one tile of the figure (its height keeps the triplets' aspect ratio)."""
HEADER_HEIGHT_PX = 24
"""Height of the figure's heading strip (the column names) above the first row."""
LABEL_PAD_PX = 6
"""Space left and right of the row names of a ``tall`` figure."""


@dataclass(frozen=True)
class MethodResult:
    """One method's scores on the test set.

    Attributes:
        name: display name (checkpoint stem or baseline name).
        description: JSON-ready parameters (arch, checkpoint, precision... or SGBM settings).
        summary: metrics aggregated with the report's averaging mode.
        pooled: the same metrics pooled over all pixels (always computed, for reference).
        seconds_per_image: mean prediction time per image, s (no file I/O).
        per_image: one JSON-ready dict per triplet.
    """

    name: str
    description: dict[str, Any]
    summary: metrics.Summary
    pooled: metrics.Summary
    seconds_per_image: float
    per_image: list[dict[str, Any]] = field(default_factory=list)

    def row(self) -> dict[str, Any]:
        """The table row: COLUMNS keys → values (floats unrounded)."""
        bad = self.summary.bad_percent
        return {
            "method": self.name,
            "bad_1px_pct": bad[0],
            "bad_3px_pct": bad[1],
            "bad_5px_pct": bad[2],
            "mae_px": self.summary.mae_px,
            "seconds_per_image": self.seconds_per_image,
        }


@dataclass(frozen=True)
class EvaluationReport:
    """Everything ``hdfd evaluate`` found.

    Attributes:
        data: the dataset paths given.
        triplets: number of test triplets.
        policy: the scoring rules (``metrics.policy`` plus the timing rule).
        methods: one result per method, in the order given.
    """

    data: list[str]
    triplets: int
    policy: dict[str, Any]
    methods: list[MethodResult]

    def rows(self) -> list[dict[str, Any]]:
        """Table rows, one per method."""
        return [m.row() for m in self.methods]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready report: rows, policy, per-method details and per-image scores."""
        return _json_safe(
            {
                "data": self.data,
                "triplets": self.triplets,
                "policy": self.policy,
                "rows": self.rows(),
                "methods": [
                    {
                        "name": m.name,
                        "description": m.description,
                        "images": m.summary.images,
                        "images_without_ground_truth": m.summary.images_without_ground_truth,
                        "valid_pixels": m.summary.valid_pixels,
                        "pooled": m.pooled.__dict__ | {"bad_percent": list(m.pooled.bad_percent)},
                        "per_image": m.per_image,
                    }
                    for m in self.methods
                ],
            }
        )


def _json_safe(obj: Any) -> Any:
    """Replace NaN/inf by None (JSON has no NaN); tuples become lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


def format_value(key: str, value: Any) -> str:
    """Table text of one cell: % with 2 decimals, MAE 3, time 3 significant; NaN as '-'."""
    if key == "method":
        return str(value)
    if value is None or not math.isfinite(value):
        return "-"
    if key == "seconds_per_image":
        return f"{value:.3g}"
    return f"{value:.3f}" if key == "mae_px" else f"{value:.2f}"


def render_json(report: EvaluationReport) -> str:
    """The report as pretty JSON (sorted keys)."""
    return json.dumps(report.as_dict(), indent=2, sort_keys=True, allow_nan=False)


def render_csv(report: EvaluationReport) -> str:
    """One header line and one line per method; full-precision numbers, empty for NaN.

    Two extra columns carry the policy: ``averaging`` and ``mask``.
    """
    buffer = _stringio.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    keys = [k for k, _ in COLUMNS]
    writer.writerow([*keys, "images", "valid_pixels", "averaging", "mask"])
    for result, row in zip(report.methods, report.rows()):
        values = [
            "" if isinstance(row[k], float) and not math.isfinite(row[k]) else row[k] for k in keys
        ]
        writer.writerow(
            [
                *values,
                result.summary.images,
                result.summary.valid_pixels,
                result.summary.averaging,
                report.policy["mask"],
            ]
        )
    return buffer.getvalue()


def render_markdown(report: EvaluationReport) -> str:
    """A GitHub markdown table with the policy as a footnote."""
    lines = [
        "| " + " | ".join(h for _, h in COLUMNS) + " |",
        "|" + "|".join([":---"] + ["---:"] * (len(COLUMNS) - 1)) + "|",
    ]
    for row in report.rows():
        lines.append("| " + " | ".join(format_value(k, row[k]) for k, _ in COLUMNS) + " |")
    lines.append("")
    lines.append(f"{report.triplets} test triplets. {policy_sentence(report.policy)}")
    return "\n".join(lines) + "\n"


def policy_sentence(policy: dict[str, Any]) -> str:
    """The scoring rules in one line (table caption, markdown footnote)."""
    return (
        f"Scored pixels: {policy['mask']}. Averaging: {policy['averaging']}. "
        f"Missing estimates: {policy['missing_estimate']}. Time: {policy['timing']}."
    )


# ----------------------------------------------------------------------------- figure grid


@dataclass(frozen=True)
class FigureSample:
    """One row of the figure: a triplet's inputs, its ground truth and each method's estimate.

    Attributes:
        name: triplet name (written on the first tile).
        inputs: image name → float32 (H, W, 3) sRGB in [0, 1], in display order.
        ground_truth_px: float32 (H, W), NaN/inf where unknown.
        estimates_px: method name → float32 (H, W) px, in column order.
        scored: bool (H, W), the pixels the metrics scored.
    """

    name: str
    inputs: dict[str, np.ndarray]
    ground_truth_px: np.ndarray
    estimates_px: dict[str, np.ndarray]
    scored: np.ndarray


def figure_grid(
    samples: list[FigureSample], tile_width: int = TILE_WIDTH_PX, layout: str = "wide"
) -> np.ndarray:
    """Draw the Fig. 4-style grid: inputs, ground truth, then per method disparity and error.

    ``wide``: each row is one triplet, the image kinds named in a heading strip above.
    ``tall``: each column is one triplet and each row one image kind, named at its left
    (``defocus``, ..., ``ground truth``, ``sgbm``, ``sgbm |error|``); the same tiles, only
    laid out transposed (4 triplets of 240 px: 960 px plus the names). Either way the first
    tile of a triplet carries its name and each error tile its MAE.

    Every disparity tile of the grid shares one range, the scored ground truth's min..max
    over all triplets (turbo colours); error tiles show |estimate − gt|
    from 0 (black) to ``ERROR_MAP_MAX_PX`` px (white, inferno colours), unscored pixels
    blue-grey. A legend closes the picture: the disparity colour bar and the error colour
    bar, each with ticks in px. Labels are white on a translucent dark plate.

    Returns:
        uint8 (H, W, 3) RGB.

    Raises:
        ValueError: no sample, or an unknown ``layout``.
    """
    if not samples:
        raise ValueError("figure_grid needs at least one sample")
    if layout not in FIGURE_LAYOUTS:
        raise ValueError(f"figure layout must be wide or tall, got {layout!r}")
    h0, w0 = samples[0].ground_truth_px.shape
    tile_h = max(1, round(tile_width * h0 / w0))
    headings = _figure_headings(samples[0])
    value_range = _shared_range(samples)
    tiles = [_figure_tiles(s, tile_width, tile_h, value_range) for s in samples]
    if layout == "tall":
        body = _tall_body(headings, tiles, tile_h)
        return np.concatenate([body, _legend_strip(body.shape[1], value_range)], axis=0)
    rows = [_header_strip(headings, tile_width)]
    rows += [np.concatenate(row, axis=1) for row in tiles]
    rows.append(_legend_strip(len(headings) * tile_width, value_range))
    return np.concatenate(rows, axis=0)


def label_column_width(headings: list[str]) -> int:
    """Width in px of a ``tall`` figure's row-name column: the longest name and its margins."""
    return max(pictures.text_width(h) for h in headings) + 2 * LABEL_PAD_PX


def _tall_body(headings: list[str], tiles: list[list[np.ndarray]], tile_h: int) -> np.ndarray:
    """One row per image kind: its name on white at the left, then that tile of every
    triplet (``tiles``: per triplet, per kind)."""
    label_w = label_column_width(headings)
    rows = []
    for kind, heading in enumerate(headings):
        label = np.full((tile_h, label_w, 3), 255, np.uint8)
        pictures.draw_text(label, heading, (LABEL_PAD_PX, tile_h // 2 + 5))
        rows.append(np.concatenate([label, *(sample[kind] for sample in tiles)], axis=1))
    return np.concatenate(rows, axis=0)


def _shared_range(samples: list[FigureSample]) -> tuple[float, float]:
    """min..max px of the scored ground truth over every sample (one colour bar for all)."""
    ranges = [
        io.disparity_range(np.where(s.scored, s.ground_truth_px, np.nan))
        for s in samples
        if s.scored.any()
    ]
    if not ranges:
        return 0.0, 1.0
    return min(r[0] for r in ranges), max(r[1] for r in ranges)


def write_figure_grid(
    path: str | Path,
    samples: list[FigureSample],
    tile_width: int = TILE_WIDTH_PX,
    layout: str = "wide",
):
    """Write :func:`figure_grid` as an 8-bit PNG, atomically; returns the path."""
    return io.write_png(path, figure_grid(samples, tile_width, layout))


def _figure_headings(sample: FigureSample) -> list[str]:
    names = [*sample.inputs, "ground truth"]
    for method in sample.estimates_px:
        names += [method, f"{method} |error|"]
    return names


def _figure_tiles(
    sample: FigureSample, tile_w: int, tile_h: int, value_range: tuple[float, float]
) -> list[np.ndarray]:
    """One triplet's tiles, in heading order, uint8 (tile_h, tile_w, 3) each, captioned."""
    tiles = [_to_uint8(image) for image in sample.inputs.values()]
    gt_shown = np.where(sample.scored, sample.ground_truth_px, np.nan)
    tiles.append(io.disparity_preview(gt_shown, value_range))
    captions = [""] * len(tiles)
    captions[0] = sample.name
    for estimate in sample.estimates_px.values():
        err = metrics.absolute_error_px(estimate, sample.ground_truth_px)
        mae = float(err[sample.scored].mean()) if sample.scored.any() else float("nan")
        tiles += [io.disparity_preview(estimate, value_range), _error_map(err, sample.scored)]
        captions += ["", f"MAE {mae:.2f} px"]
    resized = [_fit_tile(t, tile_w, tile_h) for t in tiles]
    for tile, caption in zip(resized, captions):
        pictures.draw_label(tile, caption, (5, tile_h - 6))
    return resized


def _to_uint8(rgb01: np.ndarray) -> np.ndarray:
    return np.rint(np.clip(rgb01, 0.0, 1.0) * 255.0).astype(np.uint8)


def _error_map(abs_error_px: np.ndarray, scored: np.ndarray) -> np.ndarray:
    import cv2

    norm = np.nan_to_num(abs_error_px / ERROR_MAP_MAX_PX, nan=0.0, posinf=1.0)
    levels = np.rint(np.clip(norm, 0, 1) * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(levels, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)
    rgb[~scored] = (70, 80, 100)
    return rgb


def _fit_tile(image: np.ndarray, tile_w: int, tile_h: int) -> np.ndarray:
    import cv2

    interp = cv2.INTER_AREA if image.shape[1] > tile_w else cv2.INTER_NEAREST
    return np.ascontiguousarray(cv2.resize(image, (tile_w, tile_h), interpolation=interp))


def _header_strip(headings: list[str], tile_w: int) -> np.ndarray:
    strip = np.full((HEADER_HEIGHT_PX, tile_w * len(headings), 3), 255, np.uint8)
    for i, heading in enumerate(headings):
        pictures.draw_text(strip, heading, (i * tile_w + 4, 17))
    return strip


def _legend_strip(width: int, value_range: tuple[float, float]) -> np.ndarray:
    """The disparity colour bar (the grid's shared range) and the error colour bar, side by
    side on white when both fit, else one above the other; ticks in px."""
    low, high = value_range
    bars = [
        (
            f"disparity {low:.1f}-{high:.1f} px",
            lambda n: pictures.disparity_bar(value_range, n),
            value_range,
            None,
        ),
        (
            "|error|",
            lambda n: pictures.error_bar(ERROR_MAP_MAX_PX, n),
            (0.0, ERROR_MAP_MAX_PX),
            f"{ERROR_MAP_MAX_PX:g}+",
        ),
    ]
    half = width // 2
    side_by_side = all(_bar_room(title, half) >= MIN_BAR_PX for title, *_ in bars)
    widths = [half, width - half] if side_by_side else [width, width]
    strips = []
    for (title, draw, bar_range, top_label), strip_w in zip(bars, widths):
        length = max(MIN_BAR_PX // 2, min(320, _bar_room(title, strip_w)))
        strips.append(
            pictures.colorbar_strip(
                draw(length), bar_range, title, width_px=strip_w, top_label=top_label
            )
        )
    return np.concatenate(strips, axis=1 if side_by_side else 0)


MIN_BAR_PX = 64


def _bar_room(title: str, strip_w: int) -> int:
    """Bar length that fits in a strip after the title and the last tick's label."""
    return strip_w - pictures.text_width(title) - 14 - 40
