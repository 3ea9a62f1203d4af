"""examples/paper/docs_pictures.py: an evaluate grid laid out again in bands of readable
width, at the grid's own resolution; a tall grid copied as it is."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from hdfd_cli.steps import report

SCRIPT = Path(__file__).resolve().parent.parent / "examples" / "paper" / "docs_pictures.py"


def _module():
    spec = importlib.util.spec_from_file_location("docs_pictures", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _samples(rows: int, methods: int, h: int = 64, w: int = 128):
    rng = np.random.default_rng(0)
    samples = []
    for i in range(rows):
        gt = np.tile(np.linspace(2, 30, w, dtype=np.float32), (h, 1))
        images = {n: rng.random((h, w, 3)).astype(np.float32) for n in ("defocus", "left", "right")}
        estimates = {
            f"m{j}": gt + rng.normal(0, j + 1, gt.shape).astype(np.float32) for j in range(methods)
        }
        samples.append(report.FigureSample(f"{i:06d}", images, gt, estimates, np.isfinite(gt)))
    return samples


@pytest.mark.parametrize(("rows", "methods"), [(4, 5), (2, 7), (3, 1)])
def test_reflow_keeps_every_tile_at_full_size(rows, methods):
    docs = _module()
    grid = report.figure_grid(_samples(rows, methods))
    tile_w = report.TILE_WIDTH_PX
    tile_h, legend_top = docs.grid_geometry(grid, rows, tile_w)
    assert tile_h == tile_w // 2  # the triplets' 2:1 aspect
    assert legend_top == report.HEADER_HEIGHT_PX + rows * tile_h

    reflowed = docs.reflow_grid(grid, rows, tiles=4)
    assert reflowed.shape[1] == 4 * tile_w
    columns = grid.shape[1] // tile_w
    band_h = report.HEADER_HEIGHT_PX + rows * tile_h
    for band in range(-(-columns // 4)):
        top = band * (band_h + 8)
        got = reflowed[top : top + band_h]
        want = grid[:band_h, band * 4 * tile_w : (band + 1) * 4 * tile_w]
        np.testing.assert_array_equal(got[:, : want.shape[1]], want)
    # both colour bars follow, one under the other, and nothing is cut off or left out
    legend = reflowed[-(-columns // 4) * (band_h + 8) :]
    assert legend.shape[0] == 2 * (grid.shape[0] - legend_top) or legend.shape[0] == (
        grid.shape[0] - legend_top
    )
    assert (legend != 255).any(axis=2).sum() > 0


def test_show_rows_keeps_the_first_triplets():
    docs = _module()
    grid = report.figure_grid(_samples(4, 2))
    few = docs.reflow_grid(grid, 4, tiles=4, show_rows=2)
    full = docs.reflow_grid(grid, 4, tiles=4)
    assert few.shape[1] == full.shape[1] and few.shape[0] < full.shape[0]
    top = report.HEADER_HEIGHT_PX + 2 * (report.TILE_WIDTH_PX // 2)
    np.testing.assert_array_equal(few[:top], full[:top])


def test_a_picture_that_is_no_grid_is_refused():
    docs = _module()
    with pytest.raises(ValueError, match="rows of tiles|multiple of the tile"):
        docs.grid_geometry(np.zeros((300, 480, 3), np.uint8), 4, report.TILE_WIDTH_PX)


def test_a_tall_grid_is_copied_as_it_is():
    docs = _module()
    tall = report.figure_grid(_samples(4, 4), layout="tall")
    assert tall.shape[1] <= docs.PAGE_WIDTH_PX
    assert docs.docs_grid(tall, 4) is tall
    wide = report.figure_grid(_samples(4, 4))
    np.testing.assert_array_equal(docs.docs_grid(wide, 4), docs.reflow_grid(wide, 4))
