"""Real rigs: calibration files, `hdfd rectify` on a synthetic rig, depth and point clouds."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import InputError
from hdfd_cli.methods import baselines
from hdfd_cli.steps import infer
from hdfd_cli.steps import rectify as rig
from hdfd_cli.synth import scenes

W, H = 320, 240
K1 = np.array([[300.0, 0, 160.5], [0, 300.0, 119.5], [0, 0, 1]])
K2 = np.array([[305.0, 0, 158.0], [0, 304.0, 122.0], [0, 0, 1]])
D1 = np.array([-0.05, 0.01, 0.0, 0.0, 0.0])
D2 = np.array([-0.03, 0.0, 0.001, 0.0, 0.0])
R = cv2.Rodrigues(np.array([0.01, -0.03, 0.02]))[0]  # about 2 degrees
T = np.array([-0.12, 0.004, -0.003])  # metres: camera 2 is 12 cm to the right
PLANE_Z_M = 2.5
BLOBS_M = [(x, y) for x in (-0.8, -0.4, 0.0, 0.4, 0.8) for y in (-0.5, -0.17, 0.17, 0.5)]
SIGMA_M = 0.03


def _view(K, D, R_c, T_c):
    """Camera (K, D) at X_c = R_c·X1 + T_c looking at bright blobs on the plane Z = 2.5 m
    (camera 1's frame): float32 (H, W, 3) in [0, 1]."""
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pixels = np.stack([xs.ravel(), ys.ravel()], axis=1)[:, None, :]
    normalised = cv2.undistortPoints(pixels, K, D)[:, 0, :]
    rays = R_c.T @ np.concatenate([normalised, np.ones((len(normalised), 1))], axis=1).T
    origin = -R_c.T @ T_c
    s = (PLANE_Z_M - origin[2]) / rays[2]
    px, py = origin[0] + s * rays[0], origin[1] + s * rays[1]
    value = 0.1 + sum(
        0.8 * np.exp(-((px - bx) ** 2 + (py - by) ** 2) / (2 * SIGMA_M**2)) for bx, by in BLOBS_M
    )
    grey = value.reshape(H, W).astype(np.float32)
    return np.stack([grey, 0.9 * grey, 0.8 * grey], axis=2)


def _blob_centres(image):
    """Intensity-weighted centroids (x, y) px of the bright blobs."""
    grey = image.mean(axis=2)
    mask = (grey > 0.45).astype(np.uint8)
    count, labels = cv2.connectedComponents(mask)
    centres = []
    for label in range(1, count):
        ys, xs = np.nonzero(labels == label)
        if len(xs) < 10 or xs.min() == 0 or ys.min() == 0 or xs.max() == W - 1 or ys.max() == H - 1:
            continue  # cut by the border: the centroid would be biased
        weight = grey[ys, xs] - 0.1
        centres.append(
            (float((xs * weight).sum() / weight.sum()), float((ys * weight).sum() / weight.sum()))
        )
    return np.array(centres)


def _match(left, right, shift_px):
    """Pairs (left centre, right centre) with right ≈ left − (shift, 0)."""
    pairs = []
    for point in left:
        distance = np.hypot(right[:, 0] + shift_px - point[0], right[:, 1] - point[1])
        if distance.min() < 12:
            pairs.append((point, right[distance.argmin()]))
    return pairs


@pytest.fixture
def photos(tmp_path):
    left = _view(K1, D1, np.eye(3), np.zeros(3))
    right = _view(K2, D2, R, T)
    defocus = cv2.GaussianBlur(left, (0, 0), 1.5)
    paths = {}
    for name, image in (("L", left), ("R", right), ("L_blur", defocus)):
        paths[name] = io.write_image(tmp_path / f"{name}.png", image)
    return paths


def _write_yaml(path):
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for name, value in (
        ("K1", K1),
        ("D1", D1[None]),
        ("K2", K2),
        ("D2", D2[None]),
        ("R", R),
        ("T", T[:, None]),
    ):
        storage.write(name, value)
    storage.release()
    return path


def test_rectify_a_rotated_shifted_rig_rows_match(photos, tmp_path):
    raw_pairs = _match(
        _blob_centres(io.read_image(photos["L"])), _blob_centres(io.read_image(photos["R"])), 14.4
    )
    raw_rows = max(abs(a[1] - b[1]) for a, b in raw_pairs)
    assert raw_rows > 2.0  # the unrectified rig really is off by pixels

    calibration = _write_yaml(tmp_path / "stereo.yml")
    result = CliRunner().invoke(
        cli.cli,
        [
            "rectify",
            str(calibration),
            str(photos["L"]),
            str(photos["R"]),
            str(photos["L_blur"]),
            "--out",
            str(tmp_path / "t"),
        ],
    )
    assert result.exit_code == 0, result.output
    triplet = io.read_triplet(tmp_path / "t")
    camera = rig.camera_from_meta(triplet.meta)
    assert camera.baseline_m == pytest.approx(np.linalg.norm(T), rel=1e-6)
    shift = camera.focal_length_px * camera.baseline_m / PLANE_Z_M
    left, right = _blob_centres(triplet.left), _blob_centres(triplet.right)
    pairs = _match(left, right, shift)
    assert len(pairs) >= 15
    rows = [abs(a[1] - b[1]) for a, b in pairs]
    assert max(rows) <= 0.5, rows
    assert all(a[0] - b[0] > 0 for a, b in pairs)  # positive disparity: x_right = x_left - d
    blurred = _blob_centres(cv2.GaussianBlur(triplet.left, (0, 0), 1.5))
    defocus = _blob_centres(triplet.defocus)  # warped by the left map: where the left is
    assert len(defocus) == len(blurred)
    assert np.abs(np.sort(defocus, axis=0) - np.sort(blurred, axis=0)).max() < 0.3


def test_calibration_json_forms_and_errors(tmp_path):
    plain = {
        "K1": K1.tolist(),
        "D1": D1.tolist(),
        "K2": K2.tolist(),
        "D2": D2.tolist(),
        "R": R.tolist(),
        "T": T.tolist(),
    }
    (tmp_path / "plain.json").write_text(json.dumps(plain))
    opencv = {
        k: {
            "type_id": "opencv-matrix",
            "rows": np.atleast_2d(v).shape[0],
            "cols": np.atleast_2d(v).shape[1],
            "dt": "d",
            "data": np.ravel(v).tolist(),
        }
        for k, v in plain.items()
    }
    (tmp_path / "opencv.json").write_text(json.dumps(opencv))
    for name in ("plain.json", "opencv.json"):
        calibration = rig.read_calibration(tmp_path / name)
        np.testing.assert_allclose(calibration.R, R)
        np.testing.assert_allclose(calibration.T, T)
    del plain["T"]
    (tmp_path / "no_t.json").write_text(json.dumps(plain))
    with pytest.raises(InputError, match=r"no_t.json: calibration has no T"):
        rig.read_calibration(tmp_path / "no_t.json")
    swapped = {**opencv, "T": {**opencv["T"], "data": (-T).tolist()}}
    (tmp_path / "swapped.json").write_text(json.dumps(swapped))
    with pytest.raises(InputError, match="camera 2 is left of camera 1"):
        rig.rectify_maps(rig.read_calibration(tmp_path / "swapped.json"), (W, H))
    (tmp_path / "broken.json").write_text("{nope")
    runner = CliRunner()
    result = runner.invoke(
        cli.cli,
        ["rectify", str(tmp_path / "broken.json"), "a", "b", "c", "--out", str(tmp_path / "o")],
    )
    assert "broken.json: not valid JSON" in str(result.exception)


def _tilted_plane_triplet(folder, f_px=200.0, baseline_m=0.1):
    """A tilted wall n·P = h (left camera frame) rendered by the scene engine from the
    disparity plane it implies; returns the metric depth Z(x, y) computed from the wall."""
    h_px, w_px, cx, cy = 96, 160, 74.0, 51.0  # off-centre: the cloud must use meta.json's
    n, wall_m = np.array([0.2, -0.1, 1.0]), 2.0
    a, b = baseline_m * n[0] / wall_m, baseline_m * n[1] / wall_m
    c = baseline_m / wall_m * (n[2] * f_px - n[0] * cx - n[1] * cy)
    texture = scenes.make_texture("noise", 3, h_px, w_px)
    views = scenes.render_stereo(scenes.plane_scene(texture, c, slope_x=a, slope_y=b))
    io.write_triplet(
        folder,
        io.Triplet(
            left=views.left,
            right=views.right,
            defocus=cv2.GaussianBlur(views.left, (0, 0), 1.0),
            disparity=views.disparity_left,
            meta={
                "camera": {
                    "focal_length_px": f_px,
                    "baseline_m": baseline_m,
                    "principal_point_px": [cx, cy],
                }
            },
        ),
    )
    ys, xs = np.mgrid[0:h_px, 0:w_px].astype(np.float64)
    depth_m = wall_m / (n[0] * (xs - cx) / f_px + n[1] * (ys - cy) / f_px + n[2])
    return views.disparity_left, depth_m, (n, wall_m)


class _Oracle:
    """A method that answers the scene engine's exact disparity."""

    name, inputs = "oracle", ("left", "right")

    def __init__(self, disparity_px):
        self.disparity_px = disparity_px

    def describe(self):
        return {"kind": "oracle"}

    def predict(self, images):
        return self.disparity_px.copy()


def _read_ply(path):
    data = path.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    assert b"format binary_little_endian 1.0" in head
    count = int(head.split(b"element vertex ")[1].split(b"\n")[0])
    vertices = np.frombuffer(body, io.PLY_VERTEX, count=count)
    return np.stack([vertices[k] for k in "xyz"], axis=1), vertices


def test_depth_and_point_cloud_match_the_scene(tmp_path):
    disparity, depth_true, (normal, wall_m) = _tilted_plane_triplet(tmp_path / "in" / "wall")
    out = tmp_path / "out"
    written = infer.infer([tmp_path / "in"], _Oracle(disparity), out, infer.InferConfig(depth=True))
    assert [p.name for p in written] == [
        "disparity.pfm",
        "disparity.png",
        "depth.pfm",
        "points.ply",
        "disparity_color.png",
        "disparity.json",
    ]
    depth = io.read_pfm(out / "wall" / "depth.pfm")
    assert np.isfinite(depth).mean() > 0.99
    relative = np.abs(depth - depth_true) / depth_true
    assert np.nanmax(relative) < 0.01
    xyz, vertices = _read_ply(out / "wall" / "points.ply")
    assert len(xyz) == np.isfinite(depth).sum()
    assert np.abs(xyz @ normal - wall_m).max() < 1e-4 * wall_m  # on the wall (float32)
    left = io.read_png(tmp_path / "in" / "wall" / "left.png")
    assert vertices["red"][0] == np.rint(left[0, 0, 0] / 257)  # the left view's colours
    side = io.read_json(out / "wall" / "disparity.json")
    assert side["outputs"]["depth_pfm"]["camera"]["baseline_m"] == 0.1

    flags = infer.InferConfig(depth=True, baseline_m=0.2, overwrite=True)
    infer.infer([tmp_path / "in"], _Oracle(disparity), out, flags)  # a flag beats meta.json
    assert np.nanmax(np.abs(io.read_pfm(out / "wall" / "depth.pfm") / depth_true - 2)) < 0.02


def test_depth_needs_a_camera(tmp_path):
    from fakes import make_triplet

    make_triplet(tmp_path / "in" / "t")
    runner = CliRunner()
    result = runner.invoke(
        cli.cli,
        [
            "-q",
            "infer",
            str(tmp_path / "in"),
            "--out",
            str(tmp_path / "out"),
            "--depth",
            "--model",
            "stereo",
        ],
    )
    assert isinstance(result.exception, InputError)
    assert "depth needs the focal length" in str(result.exception)
    result = runner.invoke(
        cli.cli,
        [
            "-q",
            "infer",
            str(tmp_path / "in"),
            "--out",
            str(tmp_path / "out"),
            "--depth",
            "--model",
            "stereo",
            "--focal-length",
            "500",
            "--baseline",
            "0.1",
        ],
    )
    assert result.exit_code == 0, result.output
    assert len(result.stdout.splitlines()) == 6
    again = runner.invoke(
        cli.cli,
        ["-q", "infer", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--model", "stereo"],
    )
    assert len(again.stdout.splitlines()) == 4  # the same outputs, without asking for depth


def test_legend_leaves_the_preview_alone(tmp_path):
    from fakes import make_triplet

    make_triplet(tmp_path / "in" / "t")
    sgbm = baselines.SGBMBaseline(max_disparity_px=30.0)
    infer.infer([tmp_path / "in"], sgbm, tmp_path / "plain")
    written = infer.infer(
        [tmp_path / "in"], sgbm, tmp_path / "legend", infer.InferConfig(legend=True)
    )
    assert "disparity_legend.png" in [p.name for p in written]
    plain = io.read_png(tmp_path / "plain" / "t" / "disparity_color.png")
    with_legend = io.read_png(tmp_path / "legend" / "t" / "disparity_color.png")
    np.testing.assert_array_equal(plain, with_legend)
    legend = io.read_png(tmp_path / "legend" / "t" / "disparity_legend.png")
    assert legend.shape[0] < 60 and legend.shape[1] == 420
    shown = io.read_json(tmp_path / "legend" / "t" / "disparity.json")["outputs"]["preview"]
    low, high = shown["range_px"]
    bar_row = legend[8]
    coloured = np.nonzero(np.ptp(bar_row.astype(int), axis=1) > 30)[0]  # not grey/white
    lowest = io.disparity_preview(np.full((1, 1), low, np.float32), (low, high))[0, 0]
    highest = io.disparity_preview(np.full((1, 1), high, np.float32), (low, high))[0, 0]
    np.testing.assert_array_equal(bar_row[coloured[0]], lowest)
    np.testing.assert_array_equal(bar_row[coloured[-1]], highest)
