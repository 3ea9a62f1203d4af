"""Pictures for the docs from the demo / paper outputs, at a readable size.

``hdfd evaluate --figure`` draws one row per triplet, every method side by side: 14 to 18
tiles of 240 px, too wide for a page. Here the grid is laid out again in bands of
``--tiles`` columns (default 4: 960 px), one band under the other, each with its own column
names, at the figure's own resolution; the colour bars follow, one under the other. A grid
no wider than :data:`PAGE_WIDTH_PX` (``evaluate --figure-layout tall``, what
``examples/paper/Makefile`` draws: one column per triplet) is copied as it is. The Lytro
strip (left view, defocused view, disparity) gets the disparity colour bar under it.

    python examples/paper/docs_pictures.py --demo build/demo --out docs/img
    python examples/paper/docs_pictures.py --demo build/demo --paper build/paper --out docs/img
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from hdfd_cli import io, pictures
from hdfd_cli.steps import report

WHITE = 255
PAGE_WIDTH_PX = 1400
"""A grid at most this wide is readable on a page as it is (no reflow)."""


def grid_geometry(grid: np.ndarray, rows: int, tile_width: int) -> tuple[int, int]:
    """(tile height, legend top row) of an ``evaluate --figure`` grid of ``rows`` triplets.

    The legend strip starts with white margins where the tiles have picture content: it
    begins at the first row, below the column names, from which the grid's left edge is
    white to the bottom.

    Raises:
        ValueError: the picture does not split into ``rows`` equal rows of tiles.
    """
    header = report.HEADER_HEIGHT_PX
    if grid.shape[1] % tile_width:
        raise ValueError(f"width {grid.shape[1]} is not a multiple of the tile ({tile_width})")
    edge_white = (grid[:, :3] == WHITE).all(axis=(1, 2))
    white_below = np.flip(np.logical_and.accumulate(np.flip(edge_white)))
    candidates = [y for y in range(header + rows, grid.shape[0]) if white_below[y]]
    for top in candidates:
        if (top - header) % rows == 0:
            return (top - header) // rows, top
    raise ValueError(f"cannot find {rows} rows of tiles in a {grid.shape[1]}x{grid.shape[0]} grid")


def reflow_grid(grid: np.ndarray, rows: int, tiles: int = 4, show_rows: int | None = None):
    """The grid in bands of ``tiles`` columns, one under the other (see the module text).

    Args:
        grid: uint8 (H, W, 3), as ``hdfd evaluate --figure`` writes it.
        rows: triplets (rows of tiles) in the grid.
        tiles: columns per band.
        show_rows: keep only the first rows (None: all).

    Returns:
        uint8 (H', tiles × tile width, 3) RGB.
    """
    tile_w = report.TILE_WIDTH_PX
    tile_h, legend_top = grid_geometry(grid, rows, tile_w)
    header = report.HEADER_HEIGHT_PX
    shown = rows if show_rows is None else min(rows, show_rows)
    band_w = tiles * tile_w
    bands = []
    for left in range(0, grid.shape[1], band_w):
        right = min(left + band_w, grid.shape[1])
        band = np.full((header + shown * tile_h, band_w, 3), WHITE, np.uint8)
        band[:, : right - left] = grid[: header + shown * tile_h, left:right]
        bands.append(band)
        bands.append(np.full((8, band_w, 3), WHITE, np.uint8))
    bands += _legend_rows(grid[legend_top:], band_w)
    return np.concatenate(bands, axis=0)


def docs_grid(grid: np.ndarray, rows: int, tiles: int = 4, show_rows: int | None = None):
    """The docs copy of an ``evaluate --figure`` grid: itself when it fits a page (a tall
    grid), else :func:`reflow_grid`."""
    if grid.shape[1] <= PAGE_WIDTH_PX:
        return grid
    return reflow_grid(grid, rows, tiles, show_rows)


def _legend_rows(legend: np.ndarray, width: int) -> list[np.ndarray]:
    """The grid's colour bars (side by side in two halves, or one under the other), each
    cut to ``width`` and stacked."""
    full_w = legend.shape[1]
    if legend.shape[0] >= 72:  # already one under the other
        parts = [legend[: legend.shape[0] // 2], legend[legend.shape[0] // 2 :]]
    else:
        parts = [legend[:, : full_w // 2], legend[:, full_w // 2 :]]
    rows = []
    for part in parts:
        row = np.full((part.shape[0], width, 3), WHITE, np.uint8)
        row[:, : min(width, part.shape[1])] = part[:, :width]
        rows.append(row)
    return rows


def lytro_strip(demo: Path, tile_height: int = 200) -> np.ndarray:
    """Left view, defocused view and the predicted disparity of the Lytro triplet, and the
    disparity colour bar (px) under them."""
    tiles = [io.read_png(demo / "lytro" / "triplet" / f"{n}.png") for n in ("left", "defocus")]
    tiles = [(t / 257).astype(np.uint8) if t.dtype == np.uint16 else t for t in tiles]
    predicted = demo / "infer" / "triplet"
    shown = tuple(io.read_json(predicted / "disparity.json")["outputs"]["preview"]["range_px"])
    tiles.append(io.disparity_preview(io.read_pfm(predicted / "disparity.pfm"), shown))
    scaled = [
        cv2.resize(
            t[..., :3],
            (round(t.shape[1] * tile_height / t.shape[0]), tile_height),
            interpolation=cv2.INTER_NEAREST,
        )
        for t in tiles
    ]
    gap = np.full((tile_height, 6, 3), WHITE, np.uint8)
    strip = np.concatenate([x for t in scaled for x in (t, gap)][:-1], axis=1)
    legend = pictures.disparity_legend(shown, width_px=min(strip.shape[1], 520))
    under = np.full((legend.shape[0], strip.shape[1], 3), WHITE, np.uint8)
    under[:, strip.shape[1] - legend.shape[1] :] = legend  # under the disparity tile
    return np.concatenate([strip, under], axis=0)


def write_small_png(path: Path, rgb: np.ndarray) -> Path:
    """Write an 8-bit RGB PNG at zlib's strongest compression (lossless; the colours stay
    those of the colour bars)."""
    ok, data = cv2.imencode(
        ".png",
        cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
        [cv2.IMWRITE_PNG_COMPRESSION, 9],
    )
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the picture")
    return io.write_bytes(path, data.tobytes())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="make demo's folder")
    ap.add_argument("--paper", type=Path, default=None, help="examples/paper's build folder")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tiles", type=int, default=4, help="tiles per band (240 px each)")
    ap.add_argument("--rows", type=int, default=4, help="triplets in each grid (--figure-rows)")
    ap.add_argument("--show-rows", type=int, default=2, help="keep the first N triplets (0: all)")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    grid = io.read_png(args.demo / "grid.png")[..., :3]
    pictures_ = {
        "demo-lytro.png": lytro_strip(args.demo),
        "demo-grid.png": reflow_grid(grid, args.rows, args.tiles, args.show_rows or None),
    }
    if args.paper is not None:
        for name in ("fig5b-grid.png", "table1-grid.png", "camera-grid.png"):
            if (args.paper / "figures" / name).is_file():
                grid = io.read_png(args.paper / "figures" / name)[..., :3]
                pictures_[f"paper-{name}"] = docs_grid(
                    grid, args.rows, args.tiles, args.show_rows or None
                )
    for name, image in pictures_.items():
        write_small_png(args.out / name, image)
        print(
            f"{args.out / name}  {image.shape[1]}x{image.shape[0]}  "
            f"{(args.out / name).stat().st_size // 1024} KB"
        )


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "docs_pictures.py")
