"""Report rendering (JSON, CSV, markdown) and the figure grid, on generated scores."""

from __future__ import annotations

import csv
import io as stringio
import json

import numpy as np
import pytest

from hdfd_cli import io, pictures
from hdfd_cli.steps import metrics, report


def _report(nan_method=False):
    rng = np.random.default_rng(0)
    gt = rng.uniform(2, 60, (3, 20, 30)).astype(np.float32)
    gt[:, 0, :] = np.nan
    results = []
    for name, noise in (("good", 0.5), ("noisy", 4.0)):
        per = [metrics.image_errors(g + rng.normal(0, noise, g.shape), g) for g in gt]
        results.append(
            report.MethodResult(
                name=name,
                description={"noise": noise},
                summary=metrics.summarize(per, "image"),
                pooled=metrics.summarize(per, "pixel"),
                seconds_per_image=0.0123,
                per_image=[{"triplet": f"t{i}", "mae_px": e.mae_px} for i, e in enumerate(per)],
            )
        )
    if nan_method:
        empty = metrics.summarize([], "image")
        results.append(report.MethodResult("empty", {}, empty, empty, float("nan")))
    policy = metrics.policy(None, "image") | {"timing": "mean forward time"}
    return report.EvaluationReport(data=["d"], triplets=3, policy=policy, methods=results)


def test_csv_round_trips_the_rows():
    rep = _report(nan_method=True)
    rows = list(csv.DictReader(stringio.StringIO(report.render_csv(rep))))
    assert [r["method"] for r in rows] == ["good", "noisy", "empty"]
    for parsed, row in zip(rows, rep.rows()[:2]):
        for key in ("bad_1px_pct", "bad_3px_pct", "bad_5px_pct", "mae_px"):
            assert float(parsed[key]) == pytest.approx(row[key], abs=1e-9)
        assert parsed["averaging"] == "image" and "finite" in parsed["mask"]
    assert rows[2]["mae_px"] == ""
    assert float(rows[1]["bad_1px_pct"]) > float(rows[0]["bad_1px_pct"])


def test_json_and_markdown():
    rep = _report(nan_method=True)
    data = json.loads(report.render_json(rep))
    assert data["rows"][0]["method"] == "good" and data["rows"][2]["mae_px"] is None
    assert data["policy"]["averaging"].startswith("per image")
    assert len(data["methods"][0]["per_image"]) == 3
    assert data["methods"][0]["valid_pixels"] == 3 * 19 * 30
    md = report.render_markdown(rep)
    lines = md.splitlines()
    assert lines[0].startswith("| Method | >1 px (%) | >3 px (%) | >5 px (%) | MAE (px)")
    assert lines[3].startswith("| noisy |") and "| - |" in lines[4]
    assert "Averaging: per image" in md


def test_figure_grid_layout_and_error_tiles(tmp_path):
    h, w = 30, 40
    gt = np.tile(np.linspace(5, 25, w, dtype=np.float32), (h, 1))
    gt[:3] = np.nan
    scored = metrics.evaluation_mask(gt)
    rgb = np.random.default_rng(1).random((h, w, 3)).astype(np.float32)
    sample = report.FigureSample(
        name="0001",
        inputs={"left": rgb, "right": rgb},
        ground_truth_px=gt,
        estimates_px={"perfect": gt.copy(), "off": gt + 10.0},
        scored=scored,
    )
    grid = report.figure_grid([sample, sample], tile_width=80)
    tile_h = 60
    # 2 inputs + gt + 2 × (disparity, error) = 7 columns; header, 2 rows, legend
    assert grid.shape == (24 + 2 * tile_h + 36, 7 * 80, 3) and grid.dtype == np.uint8
    row0 = grid[24 : 24 + tile_h]
    perfect_err = row0[20:40, 4 * 80 + 10 : 4 * 80 + 70]
    off_err = row0[20:40, 6 * 80 + 10 : 6 * 80 + 70]
    assert perfect_err.max() < 10  # zero error is black
    assert off_err.mean() > 200  # 10 px error saturates near white-yellow
    path = report.write_figure_grid(tmp_path / "grid.png", [sample])
    assert io.read_png(path).shape[1] == 7 * 240
    with pytest.raises(ValueError):
        report.figure_grid([])


def test_figure_grid_shares_one_disparity_range_with_a_colour_bar():
    h, w = 30, 40
    near = np.tile(np.linspace(5, 45, w, dtype=np.float32), (h, 1))
    far = np.clip(near, None, 25.0)
    rgb = np.full((h, w, 3), 0.95, np.float32)  # a bright tile: labels must stay readable
    samples = [
        report.FigureSample(
            name=f"row{i}",
            inputs={"left": rgb},
            ground_truth_px=gt,
            estimates_px={"m": gt},
            scored=np.isfinite(gt),
        )
        for i, gt in enumerate((far, near))
    ]
    grid = report.figure_grid(samples, tile_width=80)
    tile_h, top = 60, 24
    far_gt = grid[top : top + tile_h, 80:160]
    near_gt = grid[top + tile_h : top + 2 * tile_h, 80:160]
    # one range for the grid: 25 px is not drawn as the top colour in the far row
    assert not np.array_equal(far_gt[30, -2], near_gt[30, -2])
    np.testing.assert_array_equal(far_gt[30, 2], near_gt[30, 2])
    legend = grid[top + 2 * tile_h :]
    top_colour = io.disparity_preview(np.full((1, 1), 45.0, np.float32), (5.0, 45.0))[0, 0]
    assert (legend == top_colour).all(axis=2).any()  # the bar reaches the top colour
    label = grid[top + tile_h - 16 : top + tile_h - 4, 2:40]  # "row0" on the bright tile
    assert label.mean() < 0.6 * 0.95 * 255  # on a dark plate


def _grid_samples(count=3, h=30, w=60):
    rng = np.random.default_rng(2)
    samples = []
    for i in range(count):
        gt = np.tile(np.linspace(4 + i, 30, w, dtype=np.float32), (h, 1))
        gt[:2] = np.nan
        images = {n: rng.random((h, w, 3)).astype(np.float32) for n in ("defocus", "left")}
        estimates = {"sgbm": gt + 1.0, "fusion-identity": gt + rng.normal(0, 3, gt.shape)}
        samples.append(
            report.FigureSample(f"t{i}", images, gt, estimates, metrics.evaluation_mask(gt))
        )
    return samples


def test_tall_grid_is_the_wide_grid_transposed():
    """Every tile of the tall grid is the wide grid's tile of the same triplet and image
    kind; the row names are drawn at the left, the colour bars at the bottom."""
    samples = _grid_samples()
    tile_w, tile_h = 80, 40
    wide = report.figure_grid(samples, tile_width=tile_w)
    tall = report.figure_grid(samples, tile_width=tile_w, layout="tall")
    kinds = ["defocus", "left", "ground truth", "sgbm", "sgbm |error|"]
    kinds += ["fusion-identity", "fusion-identity |error|"]
    label_w = report.label_column_width(kinds)
    assert label_w == max(pictures.text_width(k) for k in kinds) + 2 * report.LABEL_PAD_PX
    assert tall.dtype == np.uint8 and tall.shape[1] == label_w + len(samples) * tile_w
    assert wide.shape[1] == len(kinds) * tile_w
    for k, kind in enumerate(kinds):
        for j in range(len(samples)):
            got = tall[k * tile_h : (k + 1) * tile_h, label_w + j * tile_w :][:, :tile_w]
            top = report.HEADER_HEIGHT_PX + j * tile_h
            want = wide[top : top + tile_h, k * tile_w : (k + 1) * tile_w]
            np.testing.assert_array_equal(got, want, err_msg=f"{kind}, triplet {j}")
        label = np.full((tile_h, label_w, 3), 255, np.uint8)
        pictures.draw_text(label, kind, (report.LABEL_PAD_PX, tile_h // 2 + 5))
        np.testing.assert_array_equal(tall[k * tile_h : (k + 1) * tile_h, :label_w], label)
    legend = tall[len(kinds) * tile_h :]
    assert 0 < legend.shape[0] < 80 and (legend != 255).any()
    top_colour = io.disparity_preview(np.full((1, 1), 30.0, np.float32), (4.0, 30.0))[0, 0]
    assert (legend == top_colour).all(axis=2).any()  # the shared disparity bar


def test_tall_grid_of_four_triplets_fits_a_page():
    samples = _grid_samples(count=4, h=64, w=128)
    tall = report.figure_grid(samples, layout="tall")
    assert 4 * 240 < tall.shape[1] < 1150
    with pytest.raises(ValueError, match="wide or tall"):
        report.figure_grid(samples, layout="square")


def test_the_wide_layout_is_the_default():
    samples = _grid_samples(count=2)
    np.testing.assert_array_equal(
        report.figure_grid(samples, 80), report.figure_grid(samples, 80, layout="wide")
    )
