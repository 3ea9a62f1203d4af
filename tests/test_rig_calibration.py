"""Calibration files for `hdfd rectify`: every bad matrix refused with one line, OpenCV's
two-file layout, photos at another resolution, black borders with a validity mask, optics
from the lens in a photographer's units, and a finished folder skipped."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.steps import calibration as cal
from hdfd_cli.steps import rectify as rig

W, H = 160, 120
K1 = np.array([[150.0, 0, 80.5], [0, 150.0, 59.5], [0, 0, 1]])
K2 = np.array([[152.0, 0, 79.0], [0, 151.0, 61.0], [0, 0, 1]])
D = np.zeros(5)
R = cv2.Rodrigues(np.array([0.01, -0.02, 0.01]))[0]
T = np.array([-0.1, 0.002, 0.0])


def _plain(**changes):
    entries = {"K1": K1, "D1": D, "K2": K2, "D2": D, "R": R, "T": T}
    entries = {k: np.asarray(v).tolist() for k, v in entries.items()}
    entries.update(changes)
    return entries


def _write_json(path, entries):
    path.write_text(json.dumps(entries))
    return path


def _write_yaml(path, entries):
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in entries.items():
        storage.write(key, np.asarray(value, np.float64))
    storage.release()
    return path


@pytest.fixture
def photos(tmp_path):
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.random((H, W + 12)).astype(np.float32), (0, 0), 1.0)
    left = np.repeat(texture[:, 12:, None], 3, axis=2)
    right = np.repeat(texture[:, :-12, None], 3, axis=2)
    paths = {}
    for name, image in (("L", left), ("R", right), ("B", cv2.GaussianBlur(left, (0, 0), 1.0))):
        paths[name] = str(io.write_image(tmp_path / f"{name}.png", image))
    return paths


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"K1": np.zeros((3, 3)).tolist()}, "K1 is not a camera matrix"),
        ({"K1": [[150.0, 0, 80], [0, 0.0, 60], [0, 0, 1]]}, "K1 has focal lengths"),
        ({"R": np.zeros((3, 3)).tolist()}, "R is not a rotation"),
        ({"R": (2 * np.eye(3)).tolist()}, "R is not a rotation"),
        ({"R": np.diag([1.0, 1.0, -1.0]).tolist()}, "R is not a rotation"),
        ({"T": [0.0, 0.0, 0.0]}, "T is zero"),
        ({"K2": [[1, 2, 3], [4, 5]]}, "K2 is not a matrix of numbers"),
        ({"K2": "identity"}, "calibration has no K2"),
        ({"K2": [["a", "b", "c"], [0, 1, 2], [0, 0, 1]]}, "K2 is not a matrix of numbers"),
        ({"T": {"rows": 3, "cols": 2, "data": [0.1, 0, 0]}}, "T: 3 values for a 3x2 matrix"),
        ({"T": {"rows": "3", "cols": 1, "data": [0.1, 0, 0]}}, "rows and cols must be integers"),
        ({"D1": [0.1, 0.2, 0.3]}, "D1 must have 4, 5, 8, 12 or 14"),
        ({"K1": [[150.0, 0, 80], [0, 150, 60], [0, 0, float("nan")]]}, "NaN"),
    ],
)
def test_bad_matrices_are_refused_by_name(tmp_path, changes, message):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(_plain(**changes)).replace("NaN", "NaN"))
    with pytest.raises(InputError, match=message):
        cal.read_calibration(path)


def test_unreadable_opencv_files_give_one_line(tmp_path, photos):
    (tmp_path / "empty.yml").write_text("")
    (tmp_path / "header.yml").write_text("%YAML:1.0\n---\n")
    bad_dt = "%YAML:1.0\nK1: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: q\n   data: [1]\n"
    (tmp_path / "bad_dt.yml").write_text(bad_dt)
    bad_rows = "%YAML:1.0\nK1: !!opencv-matrix\n   rows: 2\n   cols: 3\n   dt: d\n   data: [1, 2]\n"
    (tmp_path / "bad_rows.yml").write_text(bad_rows)
    for name in ("empty.yml", "header.yml", "bad_dt.yml", "bad_rows.yml"):
        with pytest.raises((FormatError, InputError)) as caught:
            rig.rectify_triplet(
                tmp_path / name, photos["L"], photos["R"], photos["B"], tmp_path / "out"
            )
        assert str(caught.value).startswith(str(tmp_path / name)), caught.value
        assert "\n" not in str(caught.value) and "<class" not in str(caught.value)
        assert not (tmp_path / "out").exists()


def test_two_file_layout_folder_and_extrinsics_option(tmp_path, photos):
    folder = tmp_path / "calib"
    folder.mkdir()
    _write_yaml(folder / "intrinsics.yml", {"M1": K1, "D1": D[None], "M2": K2, "D2": D[None]})
    _write_yaml(folder / "extrinsics.yml", {"R": R, "T": T[:, None], "R1": np.eye(3)})
    from_folder = cal.read_calibration(folder)
    from_files = cal.read_calibration(folder / "intrinsics.yml", folder / "extrinsics.yml")
    for got in (from_folder, from_files):
        np.testing.assert_allclose(got.K2, K2)
        np.testing.assert_allclose(got.T, T)
    with pytest.raises(InputError, match="--extrinsics FILE"):
        cal.read_calibration(folder / "intrinsics.yml")
    result = CliRunner().invoke(
        cli.cli,
        [
            "rectify",
            str(folder / "intrinsics.yml"),
            photos["L"],
            photos["R"],
            photos["B"],
            "--extrinsics",
            str(folder / "extrinsics.yml"),
            "--out",
            str(tmp_path / "t"),
        ],
    )
    assert result.exit_code == 0, result.output
    meta = json.loads((tmp_path / "t" / "meta.json").read_text())
    for name in rig.RECTIFICATION_MATRICES:
        assert np.isfinite(np.array(meta["rectification"][name])).all()
    assert np.array(meta["rectification"]["Q"]).shape == (4, 4)


def test_photos_of_another_resolution(tmp_path, photos):
    path = _write_json(tmp_path / "c.json", _plain(image_width=2 * W, image_height=2 * H))
    calibration = cal.read_calibration(path)
    assert calibration.size_wh == (2 * W, 2 * H)
    with pytest.raises(InputError, match=rf"calibrated at {2 * W}x{2 * H} but the photos are"):
        rig.rectify_triplet(path, photos["L"], photos["R"], photos["B"], tmp_path / "a")
    assert not (tmp_path / "a").exists()
    # without a stated size the principal point gives it away (K for 2x the photos)
    doubled = _plain(K1=(K1 * [[2], [2], [1]]).tolist(), K2=(K2 * [[2], [2], [1]]).tolist())
    big = _write_json(tmp_path / "big.json", doubled)
    with pytest.raises(InputError, match="principal point .* --calibration-size"):
        rig.rectify_triplet(big, photos["L"], photos["R"], photos["B"], tmp_path / "b")
    config = rig.RectifyConfig(calibration_size_wh=(2 * W, 2 * H), scale_intrinsics=True)
    result = rig.rectify_triplet(big, photos["L"], photos["R"], photos["B"], tmp_path / "c", config)
    reference = rig.rectify_triplet(
        _write_json(tmp_path / "small.json", _plain()),
        photos["L"],
        photos["R"],
        photos["B"],
        tmp_path / "d",
    )
    assert result.camera.focal_length_px == pytest.approx(reference.camera.focal_length_px, 1e-2)
    meta = json.loads((tmp_path / "c" / "meta.json").read_text())
    assert meta["rectification"]["intrinsics_scaled"] == [0.5, 0.5]


def test_black_border_and_validity_mask_reach_infer(tmp_path, photos):
    path = _write_json(tmp_path / "c.json", _plain())
    runner = CliRunner()
    result = runner.invoke(
        cli.cli,
        [
            "rectify",
            str(path),
            photos["L"],
            photos["R"],
            photos["B"],
            "--alpha",
            "1",
            "--out",
            str(tmp_path / "t"),
        ],
    )
    assert result.exit_code == 0, result.output
    valid = io.read_png(tmp_path / "t" / "valid.png") > 0
    left = io.read_image(tmp_path / "t" / "left.png")
    assert 0.5 < valid.mean() < 0.999  # alpha 1 keeps every source pixel: black corners
    black = (left[~valid] == 0).all(axis=-1).mean()
    assert black > 0.3  # black borders, not replicated streaks a matcher takes for texture
    inferred = runner.invoke(
        cli.cli,
        ["--quiet", "infer", str(tmp_path / "t"), "--model", "sgbm", "--out", str(tmp_path / "p")],
    )
    assert inferred.exit_code == 0, inferred.output
    disparity = io.read_pfm(tmp_path / "p" / "t" / "disparity.pfm")
    assert np.isnan(disparity[~valid]).all()
    assert np.isfinite(disparity[valid]).mean() > 0.5


def test_finished_folder_is_skipped(tmp_path, photos):
    path = _write_json(tmp_path / "c.json", _plain())
    args = [
        "rectify",
        str(path),
        photos["L"],
        photos["R"],
        photos["B"],
        "--out",
        str(tmp_path / "t"),
    ]
    first = CliRunner().invoke(cli.cli, args)
    stamp = (tmp_path / "t" / "left.png").stat().st_mtime_ns
    second = CliRunner().invoke(cli.cli, args)
    assert first.exit_code == second.exit_code == 0, second.output
    assert first.stdout == second.stdout
    assert (tmp_path / "t" / "left.png").stat().st_mtime_ns == stamp


def test_lens_in_camera_units_matches_the_thin_lens():
    """Thin lens from first principles: sensor at the image distance of the focus plane,
    blur circle of the cone from the aperture, disparity of the chief rays."""
    focal_m, f_number, focus_m, pitch_m, baseline_m = 0.05, 2.8, 2.5, 4.3e-6, 0.12
    sensor_m = focal_m * focus_m / (focus_m - focal_m)
    focal_px = sensor_m / pitch_m  # what a calibration at this focus measures
    camera = rig.RectifiedCamera(focal_px, baseline_m)
    lens = rig.LensSettings(focus_m, f_number, focal_m * 1000)
    focus_px, k = rig.optics_from_lens(lens, camera)
    aperture_m = focal_m / f_number
    for depth_m in (0.8, 1.5, 2.5, 4.0, 20.0):
        image_m = focal_m * depth_m / (depth_m - focal_m)
        radius_px = aperture_m * abs(sensor_m - image_m) / image_m / 2 / pitch_m
        disparity_px = focal_px * baseline_m / depth_m
        assert k * abs(disparity_px - focus_px) == pytest.approx(radius_px, rel=0.01, abs=1e-6)
    with pytest.raises(InputError, match="must exceed the focal length"):
        rig.optics_from_lens(rig.LensSettings(0.04, 2.8, 50), camera)


def test_lens_options_write_the_optics(tmp_path, photos):
    path = _write_json(tmp_path / "c.json", _plain())
    base = ["rectify", str(path), photos["L"], photos["R"], photos["B"]]
    partial = CliRunner().invoke(cli.cli, [*base, "--out", str(tmp_path / "x"), "--f-number", "2"])
    assert partial.exit_code == 2 and "needs all of --focus-distance" in partial.output
    result = CliRunner().invoke(
        cli.cli,
        [
            *base,
            "--out",
            str(tmp_path / "t"),
            "--focus-distance",
            "1.5",
            "--f-number",
            "2.8",
            "--focal-length-mm",
            "35",
        ],
    )
    assert result.exit_code == 0, result.output
    meta = json.loads((tmp_path / "t" / "meta.json").read_text())
    camera = rig.camera_from_meta(meta)
    assert meta["focus_disparity_px"] == pytest.approx(
        camera.focal_length_px * camera.baseline_m / 1.5
    )
    assert meta["K"] == pytest.approx(35 / (2 * 2.8 * camera.baseline_m * 1000))
    assert meta["lens"] == {"focus_distance_m": 1.5, "f_number": 2.8, "focal_length_mm": 35.0}


def test_format_errors_are_format_errors(tmp_path):
    (tmp_path / "deep.json").write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(FormatError, match="deep.json"):
        cal.read_calibration(tmp_path / "deep.json")


@pytest.mark.parametrize(
    "camera, message",
    [
        ({"focal_length_px": float("nan"), "baseline_m": 0.1}, "focal_length_px must be"),
        ({"focal_length_px": 500.0, "baseline_m": float("inf")}, "baseline_m must be"),
        ({"focal_length_px": 500.0, "baseline_m": -0.1}, "baseline_m must be"),
        ({"focal_length_px": 0, "baseline_m": 0.1}, "focal_length_px must be"),
        ({"focal_length_px": [None, 1], "baseline_m": 0.1}, "focal_length_px must be"),
        ({"focal_length_px": True, "baseline_m": 0.1}, "focal_length_px must be"),
        (
            {"focal_length_px": 500.0, "baseline_m": 0.1, "principal_point_px": [None, 1]},
            "principal_point_px must be two finite numbers",
        ),
    ],
)
def test_unusable_camera_in_meta_is_refused_for_depth(tmp_path, camera, message):
    from fakes import make_triplet

    make_triplet(tmp_path / "t")
    meta = json.loads((tmp_path / "t" / "meta.json").read_text())
    (tmp_path / "t" / "meta.json").write_text(json.dumps({**meta, "camera": camera}))
    result = CliRunner().invoke(
        cli.cli,
        [
            "--quiet",
            "infer",
            str(tmp_path / "t"),
            "--model",
            "sgbm",
            "--out",
            str(tmp_path / "o"),
            "--depth",
        ],
    )
    assert result.exit_code != 0
    assert isinstance(result.exception, InputError) and message in str(result.exception)
    assert "meta.json" in str(result.exception)
    assert not (tmp_path / "o" / "t" / "depth.pfm").exists()
