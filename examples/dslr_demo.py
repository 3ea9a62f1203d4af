"""A calibrated two-position DSLR rig, simulated: the input of ``hdfd rectify``.

The scene is a textured wall (tilted, 2.6-3.5 m away) and a card in front of it (1.2 m).
Camera 1 (the left position) and camera 2 (10 cm to the right, turned by about 1°) have
their own focal lengths, principal points and radial distortion, as a calibration with
OpenCV's ``stereoCalibrate`` gives them. Each photo is ray-cast through its camera's
distortion (2× supersampled); the defocused left shot is the left view through a 50 mm lens
at f/1.4 focused at 2 m (thin lens, blurred in linear light, layer by layer so the card's
edge blurs over the wall). Written to ``--out``:

    stereo.yml   K1 D1 K2 D2 R T (T in mm) and image_width/image_height, cv2.FileStorage
    L.png R.png  the all-focus left and right photos (8-bit sRGB)
    L_f1.4.png   the defocused left photo

Then (the README's example)::

    hdfd rectify rig/stereo.yml rig/L.png rig/R.png rig/L_f1.4.png --out rig/triplet \\
        --unit mm --focus-distance 2 --f-number 1.4 --focal-length-mm 50
    hdfd infer rig/triplet --out rig/pred --depth --legend-inside
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from hdfd_cli import io
from hdfd_cli.color import linear_to_srgb, srgb_to_linear

W, H = 480, 320
SUPERSAMPLE = 2
K1 = np.array([[700.0, 0.0, 242.0], [0.0, 700.0, 158.0], [0.0, 0.0, 1.0]])
K2 = np.array([[705.0, 0.0, 238.0], [0.0, 704.0, 162.0], [0.0, 0.0, 1.0]])
D1 = np.array([-0.04, 0.01, 0.0, 0.0, 0.0])
D2 = np.array([-0.03, 0.005, 0.0, 0.0, 0.0])
R = cv2.Rodrigues(np.array([0.004, -0.012, 0.003]))[0]
T_M = np.array([-0.100, 0.001, 0.0005])  # X2 = R·X1 + T: camera 2 is 10 cm to the right
WALL_NORMAL = np.array([0.25, 0.08, -1.0]) / np.linalg.norm([0.25, 0.08, -1.0])
WALL_POINT_M = np.array([0.0, 0.0, 3.0])
CARD_Z_M = 1.2
CARD_BOX_M = (-0.30, 0.02, -0.14, 0.16)  # x0, x1, y0, y1 on the card's plane
FOCAL_MM, F_NUMBER, FOCUS_M = 50.0, 1.4, 2.0
TEXTURE_PX_PER_M = 400.0


def _texture(seed: int, size: int, tint) -> np.ndarray:
    """Band-limited colour noise, float32 (size, size, 3) sRGB in [0, 1]."""
    rng = np.random.default_rng(seed)
    layers = [
        cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), s) for s in (1.0, 4.0)
    ]
    base = 0.6 * layers[0] + 0.4 * layers[1]
    base = (base - base.min()) / (base.max() - base.min())
    return np.clip(base[..., None] * np.asarray(tint, np.float32) + 0.08, 0.0, 1.0)


def _rays(K, D, R_c, T_c):
    """Camera centre and unit ray directions (camera 1's frame) of every supersampled pixel."""
    s = SUPERSAMPLE
    ys, xs = np.mgrid[0 : H * s, 0 : W * s].astype(np.float64)
    pixels = np.stack([(xs + 0.5) / s - 0.5, (ys + 0.5) / s - 0.5], axis=-1).reshape(-1, 1, 2)
    normalised = cv2.undistortPoints(pixels, K, D).reshape(-1, 2)
    directions = np.concatenate([normalised, np.ones((len(normalised), 1))], axis=1) @ R_c
    return -R_c.T @ T_c, directions


def _hits(centre, directions):
    """Per ray: (wall point, wall depth along the ray), (card point, its ray parameter)."""
    t_wall = (WALL_NORMAL @ WALL_POINT_M - WALL_NORMAL @ centre) / (directions @ WALL_NORMAL)
    wall = centre + t_wall[:, None] * directions
    t_card = (CARD_Z_M - centre[2]) / directions[:, 2]
    card = centre + t_card[:, None] * directions
    x0, x1, y0, y1 = CARD_BOX_M
    on_card = (card[:, 0] >= x0) & (card[:, 0] <= x1) & (card[:, 1] >= y0) & (card[:, 1] <= y1)
    return wall, card, on_card & (t_card < t_wall)


def _sample(texture, points_uv_m):
    uv = (points_uv_m * TEXTURE_PX_PER_M + texture.shape[0] / 2).astype(np.float32)
    shape = (H * SUPERSAMPLE, W * SUPERSAMPLE)
    return cv2.remap(
        texture,
        uv[:, 0].reshape(shape),
        uv[:, 1].reshape(shape),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )


def render(K, D, R_c, T_c):
    """Supersampled linear layers of one camera: wall, card, card mask, wall depth (m)."""
    centre, directions = _rays(K, D, R_c, T_c)
    wall, card, on_card = _hits(centre, directions)
    u_axis = np.cross([0.0, 1.0, 0.0], WALL_NORMAL)
    u_axis /= np.linalg.norm(u_axis)
    v_axis = np.cross(WALL_NORMAL, u_axis)
    wall_uv = np.stack([(wall - WALL_POINT_M) @ u_axis, (wall - WALL_POINT_M) @ v_axis], axis=1)
    shape = (H * SUPERSAMPLE, W * SUPERSAMPLE)
    layers = {
        "wall": srgb_to_linear(_sample(_texture(1, 1600, (0.9, 0.75, 0.55)), wall_uv)),
        "card": srgb_to_linear(_sample(_texture(2, 600, (0.35, 0.6, 0.95)), card[:, :2])),
        "mask": on_card.reshape(shape).astype(np.float32),
        "wall_z": wall[:, 2].reshape(shape),
    }
    return layers


def _disk(radius_px: float) -> np.ndarray:
    r = max(radius_px, 0.5)
    n = int(np.ceil(r)) * 2 + 1
    ys, xs = np.mgrid[:n, :n] - n // 2
    kernel = np.clip(r + 0.5 - np.hypot(xs, ys), 0.0, 1.0).astype(np.float32)
    return kernel / kernel.sum()


def blur_radius_px(depth_m, focal_px: float):
    """Thin lens: blur radius (px) of a point at ``depth_m`` for the defocused shot."""
    aperture_m = FOCAL_MM / 1000.0 / F_NUMBER
    return 0.5 * aperture_m * focal_px * np.abs(1.0 / depth_m - 1.0 / FOCUS_M)


def defocused(layers) -> np.ndarray:
    """The left view through the open lens: the wall blurred by its (varying) radius, then
    the card and its mask blurred by theirs, composited over it (linear light)."""
    s = SUPERSAMPLE
    wall_r = blur_radius_px(layers["wall_z"], K1[0, 0]) * s
    levels = np.arange(0.0, wall_r.max() + 1.0, 0.5 * s)
    blurred = np.stack([cv2.filter2D(layers["wall"], -1, _disk(r)) for r in levels])
    index = np.clip(np.searchsorted(levels, wall_r) - 1, 0, len(levels) - 2)
    frac = np.clip((wall_r - levels[index]) / (levels[index + 1] - levels[index]), 0, 1)[..., None]
    rows, cols = np.indices(wall_r.shape)
    wall = (1 - frac) * blurred[index, rows, cols] + frac * blurred[index + 1, rows, cols]
    card_kernel = _disk(blur_radius_px(CARD_Z_M, K1[0, 0]) * s)
    mask = cv2.filter2D(layers["mask"], -1, card_kernel)[..., None]
    card = cv2.filter2D(layers["card"] * layers["mask"][..., None], -1, card_kernel)
    return card + (1.0 - mask) * wall


def all_focus(layers) -> np.ndarray:
    mask = layers["mask"][..., None]
    return mask * layers["card"] + (1.0 - mask) * layers["wall"]


def photo(linear: np.ndarray, seed: int) -> np.ndarray:
    """Downsample the supersampled linear image, add a little sensor noise, encode sRGB."""
    small = cv2.resize(linear, (W, H), interpolation=cv2.INTER_AREA)
    noisy = small + np.random.default_rng(seed).normal(0.0, 0.004, small.shape)
    return linear_to_srgb(np.clip(noisy, 0.0, 1.0).astype(np.float32))


def write_calibration(path: Path) -> Path:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in (("K1", K1), ("D1", D1), ("K2", K2), ("D2", D2), ("R", R)):
        storage.write(key, value)
    storage.write("T", T_M * 1000.0)  # mm, as a calibration with the square size in mm gives
    storage.write("image_width", W)
    storage.write("image_height", H)
    storage.release()
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    left = render(K1, D1, np.eye(3), np.zeros(3))
    right = render(K2, D2, R, T_M)
    written = [
        write_calibration(args.out / "stereo.yml"),
        io.write_image(args.out / "L.png", photo(all_focus(left), 1), bits=8),
        io.write_image(args.out / "R.png", photo(all_focus(right), 2), bits=8),
        io.write_image(args.out / f"L_f{F_NUMBER:g}.png", photo(defocused(left), 3), bits=8),
    ]
    print(" ".join(str(p) for p in written))
    print(
        f"{W}x{H} photos; the card at {CARD_Z_M:g} m, the wall {left['wall_z'].min():.1f}-"
        f"{left['wall_z'].max():.1f} m; L_f{F_NUMBER:g}.png: {FOCAL_MM:g} mm at f/{F_NUMBER:g} "
        f"focused at {FOCUS_M:g} m"
    )


if __name__ == "__main__":
    from hdfd_cli.cli.app import run_guarded

    run_guarded(main, "dslr_demo.py")
