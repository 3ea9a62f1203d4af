"""The confidence of a disparity map (`hdfd_cli.steps.confidence`) on a synthetic occlusion
scene, and `hdfd infer --confidence / --min-confidence` (confidence.pfm, the filtered
points.ply, the sidecar, reruns)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from fakes import FLAT_COLS, FLAT_ROWS, occlusion_scene, write_occlusion_triplet

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import InputError
from hdfd_cli.methods.baselines import SGBMBaseline
from hdfd_cli.steps import confidence as conf
from hdfd_cli.steps import infer

DEPTH = ("--depth", "--focal-length", "100", "--baseline", "0.1")


@pytest.fixture(scope="module")
def scene():
    return occlusion_scene()


def test_occluded_and_outside_pixels_get_zero(scene):
    left, right, disparity, regions = scene
    confidence = conf.confidence_map(left, right, disparity)
    assert confidence.dtype == np.float32 and confidence.shape == disparity.shape
    assert confidence.min() >= 0.0 and confidence.max() <= 1.0
    assert confidence[regions["occluded"]].max() == 0.0  # hidden by the box in the right view
    assert confidence[regions["outside"]].max() == 0.0  # x - d < 0
    visible = conf.visibility(disparity)
    np.testing.assert_array_equal(visible, ~(regions["occluded"] | regions["outside"]))


def test_invalid_pixels_get_zero(scene):
    left, right, disparity, _ = scene
    holed = disparity.copy()
    holed[:, -10:] = np.nan  # rectify's black border
    confidence = conf.confidence_map(left, right, holed)
    assert confidence[:, -10:].max() == 0.0
    assert np.isfinite(confidence).all()


def test_a_flat_patch_is_not_confident(scene):
    left, right, disparity, regions = scene
    confidence = conf.confidence_map(left, right, disparity)
    (y0, y1), (x0, x1) = FLAT_ROWS, FLAT_COLS
    inner = confidence[y0 + 3 : y1 - 3, x0 + 3 : x1 - 3]  # windows wholly inside the patch
    assert inner.max() < 0.2
    assert confidence[regions["flat"]].mean() < 0.35


def test_true_disparity_is_confident_and_a_wrong_one_is_not(scene):
    left, right, disparity, regions = scene
    confidence = conf.confidence_map(left, right, disparity)
    assert np.median(confidence[regions["visible"]]) > 0.9
    assert np.percentile(confidence[regions["visible"]], 5) > 0.8
    wrong = disparity.copy()
    wrong[5:25, 150:190] += 3.0  # plane, textured, off by 3 px
    bad = conf.confidence_map(left, right, wrong)[8:22, 153:187]  # away from the seams
    assert bad.mean() < 0.25
    assert confidence[8:22, 153:187].mean() > 0.9


def test_a_nearer_pixel_occludes_only_when_clearly_nearer():
    """A slanted surface (0.4 px of disparity more per px) occludes nothing; a spike of > 1 px
    more disparity hides the pixel that lands on the same right column."""
    row = 2.0 + 0.4 * np.arange(40, dtype=np.float32)[None, :]
    assert conf.visibility(row)[0, 4:].all() and not conf.visibility(row)[0, :3].any()
    spike = np.full((1, 40), 10.0, np.float32)
    spike[0, 25] = 13.0  # lands at 12, where pixel 22 (d = 10) lands
    visible = conf.visibility(spike)[0]
    assert not visible[22] and visible[25] and visible[20] and visible[24]


def test_sgbm_errors_are_lower_where_kept(scene):
    """SGBM's own disparity on the scene: the kept pixels (confidence >= 0.5) have clearly
    smaller errors than the dropped ones."""
    left, right, disparity, regions = scene
    sgbm_px = SGBMBaseline(max_disparity_px=40.0).predict({"left": left, "right": right})
    error = np.abs(sgbm_px - disparity)
    kept = conf.kept_points(conf.confidence_map(left, right, sgbm_px), 0.5)
    assert kept is not None
    assert 0.8 < kept.mean() < 0.95
    assert error[kept].mean() < 0.35 * error[~kept].mean()
    assert (error[kept] > 1).mean() < 0.5 * (error[~kept] > 1).mean()
    assert kept[regions["occluded"]].mean() < 0.15 and kept[regions["flat"]].mean() < 0.4


def test_kept_points_without_threshold_is_everything():
    assert conf.kept_points(None, 0.5) is None
    assert conf.kept_points(np.zeros((2, 2), np.float32), 0.0) is None


def _run(args):
    result = CliRunner().invoke(cli.cli, ["-q", "infer", *map(str, args)])
    return result


def _ply_count(path):
    head = path.read_bytes().split(b"end_header\n", 1)[0]
    return int(head.split(b"element vertex ")[1].split(b"\n")[0])


def test_min_confidence_filters_the_point_cloud_only(tmp_path):
    write_occlusion_triplet(tmp_path / "in" / "box")
    out = tmp_path / "out"
    result = _run(
        [tmp_path / "in", "--out", out, "--model", "sgbm", *DEPTH, "--min-confidence", "0.5"]
    )
    assert result.exit_code == 0, result.output
    names = [line.rsplit("/", 1)[1] for line in result.stdout.splitlines()]
    assert names == [
        "disparity.pfm",
        "disparity.png",
        "confidence.pfm",
        "depth.pfm",
        "points.ply",
        "disparity_color.png",
        "disparity.json",
    ]
    folder = out / "box"
    confidence = io.read_pfm(folder / "confidence.pfm")
    depth = io.read_pfm(folder / "depth.pfm")
    assert confidence.dtype == np.float32 and confidence.min() >= 0 and confidence.max() <= 1
    kept = int((np.isfinite(depth) & (confidence >= 0.5)).sum())
    assert _ply_count(folder / "points.ply") == kept < np.isfinite(depth).sum()
    assert np.isfinite(depth).mean() > 0.99  # depth.pfm stays dense
    outputs = io.read_json(folder / "disparity.json")["outputs"]
    assert outputs["confidence_pfm"]["file"] == "confidence.pfm"
    assert outputs["points_ply"]["min_confidence"] == 0.5
    assert outputs["points_ply"]["points"] == kept
    assert outputs["points_ply"]["frame"].startswith("rectified")
    # the file is the library's map of the written disparity and the triplet's views
    views = infer.load_triplet(tmp_path / "in" / "box", ("left", "right")).images
    expected = conf.confidence_map(
        views["left"], views["right"], io.read_pfm(folder / "disparity.pfm")
    )
    np.testing.assert_array_equal(confidence, expected)


def _without_times(path):
    side = json.loads(path.read_text())
    side.pop("time")
    return side


def test_min_confidence_zero_changes_nothing(tmp_path):
    write_occlusion_triplet(tmp_path / "in" / "box")
    base = [tmp_path / "in", "--model", "sgbm", *DEPTH]
    assert _run([*base, "--out", tmp_path / "plain"]).exit_code == 0
    assert _run([*base, "--out", tmp_path / "zero", "--min-confidence", "0"]).exit_code == 0
    plain, zero = tmp_path / "plain" / "box", tmp_path / "zero" / "box"
    assert sorted(p.name for p in plain.iterdir()) == sorted(p.name for p in zero.iterdir())
    for path in plain.iterdir():
        if path.name != "disparity.json":
            assert path.read_bytes() == (zero / path.name).read_bytes(), path.name
    assert _without_times(plain / "disparity.json") == _without_times(zero / "disparity.json")
    # --confidence alone (threshold 0) writes confidence.pfm and the very same point cloud
    assert _run([*base, "--out", tmp_path / "conf", "--confidence"]).exit_code == 0
    written = tmp_path / "conf" / "box"
    assert (written / "points.ply").read_bytes() == (plain / "points.ply").read_bytes()
    assert (written / "confidence.pfm").is_file()


def test_reruns_redo_what_the_confidence_options_change(tmp_path):
    write_occlusion_triplet(tmp_path / "in" / "box")
    out, folder = tmp_path / "out", tmp_path / "out" / "box"
    base = [tmp_path / "in", "--out", out, "--model", "sgbm", *DEPTH]
    assert len(_run(base).stdout.splitlines()) == 6
    full = _ply_count(folder / "points.ply")
    stamp = (folder / "disparity.json").stat().st_mtime_ns

    def redone():
        return (folder / "disparity.json").stat().st_mtime_ns != stamp

    again = _run([*base, "--confidence"])  # confidence.pfm missing: redone
    assert "confidence.pfm" in again.stdout and redone()
    stamp = (folder / "disparity.json").stat().st_mtime_ns
    same = _run([*base, "--confidence"])
    assert same.stdout == again.stdout and not redone()  # done: skipped, same listing
    assert not redone() and len(_run(base).stdout.splitlines()) == 6  # a subset: skipped
    filtered = _run([*base, "--min-confidence", "0.5"])  # another threshold: redone
    assert redone() and _ply_count(folder / "points.ply") < full
    assert filtered.exit_code == 0
    stamp = (folder / "disparity.json").stat().st_mtime_ns
    plain = [tmp_path / "in", "--out", out, "--model", "sgbm"]
    assert _run(plain).exit_code == 0 and not redone()  # no point cloud asked for: skipped
    assert _run(base).exit_code == 0 and redone()  # the full point cloud again
    assert _ply_count(folder / "points.ply") == full


def test_a_shared_range_records_the_points_kept(tmp_path):
    write_occlusion_triplet(tmp_path / "in" / "box")
    folder = tmp_path / "out" / "box"
    args = [tmp_path / "in", "--out", tmp_path / "out", "--model", "sgbm", *DEPTH]
    result = _run([*args, "--min-confidence", "0.5", "--range", "shared"])
    assert result.exit_code == 0, result.output
    points = io.read_json(folder / "disparity.json")["outputs"]["points_ply"]["points"]
    assert points == _ply_count(folder / "points.ply") > 0


def test_confidence_reads_the_right_view_for_a_method_that_does_not(tmp_path):
    write_occlusion_triplet(tmp_path / "in" / "box")
    out = tmp_path / "out"
    result = _run([tmp_path / "in", "--out", out, "--model", "dfd", "--confidence"])
    assert result.exit_code == 0, result.output
    folder = out / "box"
    views = infer.load_triplet(tmp_path / "in" / "box", ("left", "right")).images
    expected = conf.confidence_map(
        views["left"], views["right"], io.read_pfm(folder / "disparity.pfm")
    )
    np.testing.assert_array_equal(io.read_pfm(folder / "confidence.pfm"), expected)
    side = io.read_json(folder / "disparity.json")
    assert sorted(side["inputs"]) == ["defocus", "left"]  # what the method read
    assert "points_ply" not in side["outputs"]


def test_confidence_needs_a_right_view(tmp_path):
    write_occlusion_triplet(tmp_path / "in" / "box", right=False)
    result = _run([tmp_path / "in", "--out", tmp_path / "out", "--model", "dfd", "--confidence"])
    assert isinstance(result.exception, InputError)
    assert "missing right image, which the confidence needs" in str(result.exception)
    assert str(tmp_path / "in" / "box") in str(result.exception)


def test_min_confidence_needs_depth_and_a_range(tmp_path):
    write_occlusion_triplet(tmp_path / "in" / "box")
    base = [tmp_path / "in", "--out", tmp_path / "out", "--model", "sgbm"]
    result = _run([*base, "--min-confidence", "0.5"])
    assert isinstance(result.exception, InputError)
    assert "needs --depth" in str(result.exception)
    assert _run([*base, *DEPTH, "--min-confidence", "1.5"]).exit_code == 2
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        infer.InferConfig(depth=True, min_confidence=float("nan"))
    assert not (tmp_path / "out").exists()
