"""A DSLR rig end to end: a chessboard calibration written in OpenCV's two-file layout, then
`hdfd rectify`, `hdfd infer --depth`; the point cloud against the scene's true plane, and its
points mapped back to the photos through the rectification meta.json records."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from hdfd_cli import io
from hdfd_cli.cli import app as cli

W, H = 640, 480
K1 = np.array([[620.0, 0, 321.0], [0, 620.0, 238.0], [0, 0, 1]])
K2 = np.array([[615.0, 0, 316.0], [0, 616.0, 243.0], [0, 0, 1]])
R_TRUE = cv2.Rodrigues(np.array([0.004, -0.02, 0.008]))[0]
T_TRUE = np.array([-0.10, 0.002, 0.001])  # m: camera 2 is 10 cm to the right
SQUARE_M = 0.03
PATTERN = (9, 6)  # inner corners
PLANE_NORMAL = np.array([0.25, -0.1, -1.0]) / np.linalg.norm([0.25, -0.1, -1.0])
PLANE_POINT_M = np.array([0.0, 0.0, 1.6])


def _board_image(px_per_square: int = 40) -> np.ndarray:
    cols, rows = PATTERN[0] + 1, PATTERN[1] + 1
    squares = (np.indices((rows, cols)).sum(axis=0) % 2).astype(np.float32)
    board = np.kron(squares, np.ones((px_per_square, px_per_square), np.float32))
    return np.pad(board * 0.8 + 0.1, px_per_square, constant_values=0.9)


def _plane_homography(K, R_c, T_c, origin, axis_u, axis_v, m_per_px):
    """Homography from a planar texture (px) to a camera at X_c = R_c·X + T_c."""
    columns = np.stack([axis_u * m_per_px, axis_v * m_per_px, origin], axis=1)
    return K @ (R_c @ columns + np.outer(T_c, [0, 0, 1]))


def _board_views(count: int = 14):
    board = cv2.GaussianBlur(_board_image(), (0, 0), 1.0)  # no aliased corners
    rng = np.random.default_rng(3)
    views = []
    for _ in range(count):
        rotation = cv2.Rodrigues(rng.uniform(-0.5, 0.5, 3))[0]
        centre = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.9, 1.3)])
        u, v = rotation[:, 0], rotation[:, 1]
        size_m = np.array(board.shape[::-1]) * SQUARE_M / 40
        origin = centre - u * size_m[0] / 2 - v * size_m[1] / 2
        pair = []
        for K, R_c, T_c in ((K1, np.eye(3), np.zeros(3)), (K2, R_TRUE, T_TRUE)):
            homography = _plane_homography(K, R_c, T_c, origin, u, v, SQUARE_M / 40)
            image = cv2.warpPerspective(
                board, homography, (W, H), flags=cv2.INTER_AREA, borderValue=0.5
            )
            pair.append(np.rint(image * 255).astype(np.uint8))
        views.append(pair)
    return views


def _calibrate_two_files(folder):
    """OpenCV's stereo sample: calibrate each camera, then the pair; write intrinsics.yml
    (M1 D1 M2 D2) and extrinsics.yml (R T R1 R2 P1 P2 Q)."""
    grid = np.zeros((PATTERN[0] * PATTERN[1], 3), np.float32)
    grid[:, :2] = np.indices(PATTERN).T.reshape(-1, 2) * SQUARE_M
    objects, left_points, right_points = [], [], []
    for left, right in _board_views():
        found = [cv2.findChessboardCorners(im, PATTERN) for im in (left, right)]
        if not all(ok for ok, _ in found):
            continue
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
        corners = [
            cv2.cornerSubPix(im, c, (5, 5), (-1, -1), criteria)
            for im, (_, c) in zip((left, right), found)
        ]
        objects.append(grid)
        left_points.append(corners[0])
        right_points.append(corners[1])
    assert len(objects) >= 6
    # the rendered cameras have no distortion: fit none, as one would for such lenses
    flags = cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    _, m1, d1, _, _ = cv2.calibrateCamera(objects, left_points, (W, H), None, None, flags=flags)
    _, m2, d2, _, _ = cv2.calibrateCamera(objects, right_points, (W, H), None, None, flags=flags)
    rms, m1, d1, m2, d2, r, t, _, _ = cv2.stereoCalibrate(
        objects, left_points, right_points, m1, d1, m2, d2, (W, H), flags=cv2.CALIB_FIX_INTRINSIC
    )
    assert rms < 0.5
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(m1, d1, m2, d2, (W, H), r, t)
    folder.mkdir()
    for name, entries in (
        ("intrinsics.yml", (("M1", m1), ("D1", d1), ("M2", m2), ("D2", d2))),
        (
            "extrinsics.yml",
            (("R", r), ("T", t), ("R1", r1), ("R2", r2), ("P1", p1), ("P2", p2), ("Q", q)),
        ),
    ):
        storage = cv2.FileStorage(str(folder / name), cv2.FILE_STORAGE_WRITE)
        for key, value in entries:
            storage.write(key, value)
        storage.release()
    return folder


def _plane_photos(tmp_path):
    """The tilted, textured plane through PLANE_POINT_M seen by both cameras, and a
    blurred left shot: three PNGs."""
    rng = np.random.default_rng(5)
    texture = cv2.GaussianBlur(rng.random((900, 1200)).astype(np.float32), (0, 0), 1.2)
    texture = (texture - texture.min()) / (texture.max() - texture.min())
    u = np.cross([0.0, 1.0, 0.0], PLANE_NORMAL)
    u /= np.linalg.norm(u)
    v = np.cross(PLANE_NORMAL, u)
    m_per_px = 0.0025
    origin = PLANE_POINT_M - u * 600 * m_per_px - v * 450 * m_per_px
    paths = {}
    for name, (K, R_c, T_c) in (("L", (K1, np.eye(3), np.zeros(3))), ("R", (K2, R_TRUE, T_TRUE))):
        homography = _plane_homography(K, R_c, T_c, origin, u, v, m_per_px)
        image = cv2.warpPerspective(texture, homography, (W, H), flags=cv2.INTER_CUBIC)
        rgb = np.clip(np.stack([image, 0.9 * image, 0.8 * image], axis=2), 0, 1)
        paths[name] = io.write_image(tmp_path / f"{name}.png", rgb)
        if name == "L":
            paths["L_blur"] = io.write_image(
                tmp_path / "L_blur.png", cv2.GaussianBlur(rgb, (0, 0), 1.5)
            )
    return paths


def _read_ply(path):
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    count = int(
        next(li for li in header.split(b"\n") if li.startswith(b"element vertex")).split()[2]
    )
    rows = np.frombuffer(body, dtype=np.dtype([("xyz", "<f4", 3), ("rgb", "u1", 3)]), count=count)
    return rows["xyz"].astype(np.float64)


def test_chessboard_rig_to_point_cloud(tmp_path):
    calibration = _calibrate_two_files(tmp_path / "calib")
    photos = _plane_photos(tmp_path)
    runner = CliRunner()
    rectified = runner.invoke(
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
    assert rectified.exit_code == 0, rectified.output
    meta = json.loads((tmp_path / "t" / "meta.json").read_text())
    assert meta["camera"]["baseline_m"] == pytest.approx(np.linalg.norm(T_TRUE), rel=0.01)
    for frame in ("camera", "rectified"):
        out = tmp_path / f"pred-{frame}"
        inferred = runner.invoke(
            cli.cli,
            [
                "--quiet",
                "infer",
                str(tmp_path / "t"),
                "--model",
                "sgbm",
                "--out",
                str(out),
                "--depth",
                "--point-frame",
                frame,
            ],
        )
        assert inferred.exit_code == 0, inferred.output
    points = _read_ply(tmp_path / "pred-camera" / "t" / "points.ply")

    # the fitted plane (trimmed least squares) against the truth, in the camera's own frame
    centre = np.median(points, axis=0)
    inliers = points[np.abs((points - centre) @ PLANE_NORMAL) < 0.05]
    mean = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - mean, full_matrices=False)[2][2]
    normal *= np.sign(normal @ PLANE_NORMAL)
    angle_deg = np.degrees(np.arccos(np.clip(normal @ PLANE_NORMAL, -1, 1)))
    distance_true = abs(PLANE_POINT_M @ PLANE_NORMAL)
    assert angle_deg <= 1.0, angle_deg
    assert abs(abs(mean @ normal) - distance_true) <= 0.01 * distance_true

    # every point projects back onto the photo pixel its rectified pixel was sampled from
    rect = meta["rectification"]
    r1, p1 = np.array(rect["R1"]), np.array(rect["P1"])
    depth = io.read_pfm(tmp_path / "pred-camera" / "t" / "depth.pfm")
    ys, xs = np.nonzero(np.isfinite(depth))
    intrinsics = cv2.FileStorage(str(calibration / "intrinsics.yml"), cv2.FILE_STORAGE_READ)
    m1, d1 = intrinsics.getNode("M1").mat(), intrinsics.getNode("D1").mat()
    intrinsics.release()
    projected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), m1, d1)
    map_x, map_y = cv2.initUndistortRectifyMap(m1, d1, r1, p1, (W, H), cv2.CV_32FC1)
    source = np.stack([map_x[ys, xs], map_y[ys, xs]], axis=1)
    assert np.abs(projected[:, 0, :] - source).max() <= 0.5

    # the rectified-frame cloud is OpenCV's reprojectImageTo3D with the recorded Q
    rectified_points = _read_ply(tmp_path / "pred-rectified" / "t" / "points.ply")
    disparity = io.read_pfm(tmp_path / "pred-rectified" / "t" / "disparity.pfm")
    opencv = cv2.reprojectImageTo3D(disparity, np.array(rect["Q"]))[ys, xs]
    np.testing.assert_allclose(rectified_points, opencv, rtol=1e-4, atol=1e-4)
