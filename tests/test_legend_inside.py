"""`infer --legend-inside`: the colour bar (px, and m with depth) drawn inside
disparity_color.png, under the map; without the flag the preview stays the raw map."""

from __future__ import annotations

import numpy as np
from click.testing import CliRunner
from fakes import make_triplet

from hdfd_cli import io, pictures
from hdfd_cli.cli import app as cli


def _ramp(h=40, w=200, low=2.0, high=60.0):
    return np.tile(np.linspace(low, high, w, dtype=np.float32), (h, 1))


def test_the_map_keeps_its_pixels_and_the_bar_its_colours():
    disparity = _ramp()
    preview = io.disparity_preview(disparity, (2.0, 60.0))
    picture = pictures.legend_inside(preview, (2.0, 60.0))
    h, w = preview.shape[:2]
    assert picture.shape[1] == max(w, pictures.LEGEND_MIN_WIDTH_PX)
    assert picture.shape[0] > h
    np.testing.assert_array_equal(picture[:h, :w], preview)
    assert (picture[:h, w:] == 255).all()  # a narrow map gets a white margin, not a stretch
    bar_row = picture[h + 8]
    coloured = np.nonzero(np.ptp(bar_row.astype(int), axis=1) > 30)[0]
    np.testing.assert_array_equal(bar_row[coloured[0]], preview[0, 0])
    np.testing.assert_array_equal(bar_row[coloured[-1]], preview[0, -1])


def test_depth_ticks_sit_where_their_disparity_is():
    low, high, scale = 2.0, 60.0, 62.0  # f·B = 620 px × 0.1 m
    width = 640
    x0 = pictures.text_width(f"disparity {low:.2f}-{high:.2f} px") + 14
    length = width - x0 - 40
    strip = pictures.depth_ticks_strip((low, high), scale, x0, length, width)
    ticks = np.nonzero((strip[1] == 0).all(axis=1))[0]
    assert len(ticks) >= 4
    for x in ticks:
        depth_m = scale / (low + (x - x0) / (length - 1) * (high - low))
        neighbours = [scale / (low + (x + s - x0) / (length - 1) * (high - low)) for s in (-1, 1)]
        nearest_round = min(pictures._round_values(1e-3, 1e4), key=lambda v: abs(v - depth_m))
        assert min(neighbours) <= nearest_round <= max(neighbours), (x, depth_m)
    with_depth = pictures.legend_inside(io.disparity_preview(_ramp(), (low, high)), (low, high), 62)
    without = pictures.legend_inside(io.disparity_preview(_ramp(), (low, high)), (low, high))
    assert with_depth.shape[0] == without.shape[0] + strip.shape[0]


def _infer(runner, folder, out, *flags):
    args = ["-q", "infer", str(folder), "--model", "sgbm", "--out", str(out), *flags]
    result = runner.invoke(cli.cli, args)
    assert result.exit_code == 0, result.output
    return result


def test_infer_legend_inside_and_the_raw_default(tmp_path):
    make_triplet(tmp_path / "in" / "t")
    runner = CliRunner()
    _infer(runner, tmp_path / "in", tmp_path / "out")
    raw = io.read_png(tmp_path / "out" / "t" / "disparity_color.png")
    disparity = io.read_pfm(tmp_path / "out" / "t" / "disparity.pfm")
    assert raw.shape[:2] == disparity.shape  # the default: the map, pixel for pixel
    sidecar = io.read_json(tmp_path / "out" / "t" / "disparity.json")
    assert sidecar["outputs"]["preview"]["legend_inside"] is False

    redone = _infer(runner, tmp_path / "in", tmp_path / "out", "--legend-inside")
    assert "disparity_color.png" in redone.stdout  # not skipped: the preview changes
    picture = io.read_png(tmp_path / "out" / "t" / "disparity_color.png")
    sidecar = io.read_json(tmp_path / "out" / "t" / "disparity.json")
    preview = sidecar["outputs"]["preview"]
    assert preview["legend_inside"] is True
    h, w = disparity.shape
    assert picture.shape[0] > h and picture.shape[1] >= w
    np.testing.assert_array_equal(picture[:h, :w], raw)

    again = _infer(runner, tmp_path / "in", tmp_path / "out", "--legend-inside")
    assert again.stdout == redone.stdout  # done: skipped, the same files printed
    back = _infer(runner, tmp_path / "in", tmp_path / "out")
    assert back.stdout == redone.stdout
    assert io.read_png(tmp_path / "out" / "t" / "disparity_color.png").shape == raw.shape


def test_legend_inside_with_depth_has_metres(tmp_path):
    make_triplet(tmp_path / "in" / "t")
    runner = CliRunner()
    depth = ("--depth", "--focal-length", "200", "--baseline", "0.1")
    _infer(runner, tmp_path / "in", tmp_path / "px", "--legend-inside")
    _infer(runner, tmp_path / "in", tmp_path / "m", "--legend-inside", *depth)
    px = io.read_png(tmp_path / "px" / "t" / "disparity_color.png")
    m = io.read_png(tmp_path / "m" / "t" / "disparity_color.png")
    assert m.shape[0] > px.shape[0]  # the depth row
    np.testing.assert_array_equal(m[: px.shape[0]], px)
