"""The training-free hybrid (hdfd_cli.methods.classical): shifts, stripes, photometric
invariance, CLI."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.methods.classical import ClassicalConfig, ClassicalHybrid, classical_disparity
from hdfd_cli.synth.defocus import disk_kernel

H, W = 64, 112


def _texture(rng, h=H, w=W + 32, smooth=1.0) -> np.ndarray:
    grey = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), smooth)
    grey = (grey - grey.min()) / (grey.max() - grey.min())
    return np.repeat(grey[..., None], 3, axis=2).astype(np.float32)


def _pair(texture: np.ndarray, disparity_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Fronto-parallel plane at d: right(x − d) = left(x), both W wide."""
    return (texture[:, :W].copy(), texture[:, disparity_px : disparity_px + W].copy())


def _disk_defocus(left: np.ndarray, radius_px: float) -> np.ndarray:
    lin = srgb_to_linear(left)
    blurred = cv2.filter2D(lin, -1, disk_kernel(radius_px), borderType=cv2.BORDER_REFLECT)
    return linear_to_srgb(np.clip(blurred, 0, 1)).astype(np.float32)


def _stripes(rng, disparity_px: int) -> dict[str, np.ndarray]:
    """Stripes parallel to the baseline (texture varies along y only), plane at d; focus 0,
    K 0.25 → blur radius 0.25·d."""
    column = cv2.GaussianBlur(rng.random((H, 1)).astype(np.float32), (1, 0), 1.5)[:, :1]
    column = (column - column.min()) / (column.max() - column.min())
    left = np.repeat(np.repeat(column, W, axis=1)[..., None], 3, axis=2).astype(np.float32)
    return {
        "left": left,
        "right": left.copy(),
        "defocus": _disk_defocus(left, 0.25 * disparity_px),
        "optics": np.asarray([0.0, 0.25], np.float32),
    }


def test_finds_a_known_shift():
    left, right = _pair(_texture(np.random.default_rng(1)), 9)
    result = classical_disparity({"left": left, "right": right}, 24)
    inner = result.disparity_px[8:-8, 16:-8]
    assert np.median(np.abs(inner - 9)) < 0.25
    assert np.mean(np.abs(inner - 9) > 1) < 0.05
    assert not result.used_blur
    assert result.reliable[8:-8, 16:-8].mean() > 0.9


def test_blur_settles_stripes_parallel_to_the_baseline():
    images = _stripes(np.random.default_rng(2), 10)
    with_blur = classical_disparity(images, 31).disparity_px
    stereo_only = classical_disparity({**images, "optics": np.full(2, np.nan)}, 31).disparity_px
    err_blur = np.abs(with_blur - 10)[4:-4, 4:-4].mean()
    err_stereo = np.abs(stereo_only - 10)[4:-4, 4:-4].mean()
    assert err_blur < 2.0
    assert err_blur < 0.3 * err_stereo


def test_gain_and_gamma_on_the_defocused_image_change_little():
    images = _stripes(np.random.default_rng(3), 8)
    base = classical_disparity(images, 31).disparity_px
    brighter = np.clip(1.1 * images["defocus"], 0, 1) ** (1 / 1.1)
    moved = np.concatenate([brighter[:, :1], brighter[:, :-1]], axis=1)  # and 1 px off
    changed = classical_disparity({**images, "defocus": moved.astype(np.float32)}, 31)
    inner = (slice(4, -4), slice(4, -4))
    assert np.abs(changed.disparity_px - base)[inner].mean() < 0.5
    assert np.abs(changed.disparity_px - 8)[inner].mean() < 1.5


def test_method_says_when_it_ran_without_optics():
    left, right = _pair(_texture(np.random.default_rng(4)), 5)
    method = ClassicalHybrid(max_disparity_px=16, config=ClassicalConfig(paths=4))
    images = {
        "left": left,
        "right": right,
        "defocus": left,
        "optics": np.full(2, np.nan, np.float32),
    }
    disparity = method.predict(images)
    assert disparity.shape == (H, W) and disparity.dtype == np.float32
    assert "stereo only" in method.describe()["cues"]
    reliable = method.predict_with_reliability({**images, "optics": np.float32([5, 0.2])})
    assert reliable.used_blur and reliable.reliable.dtype == bool
    assert "optics given" in method.describe()["cues"]


@pytest.fixture
def triplet_set(tmp_path):
    rng = np.random.default_rng(5)
    left, right = _pair(_texture(rng), 7)
    folder = tmp_path / "data" / "t0"
    folder.mkdir(parents=True)
    io.write_image(folder / "left.png", left)
    io.write_image(folder / "right.png", right)
    io.write_image(folder / "defocus.png", _disk_defocus(left, 1.0))
    io.write_pfm(folder / "disparity.pfm", np.full((H, W), 7.0, np.float32))
    io.write_json(folder / "meta.json", {"focus_disparity_px": 3.0, "K": 0.25})
    return tmp_path / "data"


def test_cli_evaluate_and_infer(triplet_set, tmp_path):
    runner = CliRunner()
    result = runner.invoke(
        cli.cli,
        [
            "-q",
            "evaluate",
            str(triplet_set),
            "--baseline",
            "classical",
            "--baseline",
            "sgbm",
            "--format",
            "json",
        ],
        catch_exceptions=False,
    )
    assert result.exit_code == 0, result.output
    rows = {r["method"]: r for r in json.loads(result.stdout)["rows"]}
    assert rows["classical"]["mae_px"] < 1.0
    out = tmp_path / "out"
    result = runner.invoke(
        cli.cli,
        ["-q", "infer", str(triplet_set / "t0"), "--model", "classical", "--out", str(out)],
        catch_exceptions=False,
    )
    assert result.exit_code == 0, result.output
    disparity = io.read_pfm(out / "t0" / "disparity.pfm")
    assert np.median(np.abs(disparity - 7)) < 0.5
    sidecar = io.read_json(out / "t0" / "disparity.json")
    assert sidecar["optics"] == {
        "focus_disparity_px": 3.0,
        "K": 0.25,
        "source": "meta.json",
        "confidence": None,
    }


# ----------------------------------------------------------------- the volume passes, exactly


def _reference_sgm(cost: np.ndarray, grey255: np.ndarray, config: ClassicalConfig) -> np.ndarray:
    """SGM written pixel by pixel (Hirschmüller's recursion, the module's edge rules): a path
    whose predecessor x − dx falls off the image steps from (y − dy, x); one without a
    previous row or column starts at its cost."""
    from hdfd_cli.methods.classical import _edge_p2

    h, w, num = cost.shape
    dirs = [(0, 1), (0, -1), (1, 0), (-1, 0)]
    if config.paths == 8:
        dirs += [(1, 1), (1, -1), (-1, 1), (-1, -1)]
    total = np.zeros_like(cost, dtype=np.float64)
    for dy, dx in dirs:
        p2 = _edge_p2(grey255, dy, dx, config)
        path = np.zeros_like(cost)
        ys = range(h) if dy >= 0 else range(h - 1, -1, -1)
        xs = range(w) if dx >= 0 else range(w - 1, -1, -1)
        for y in ys:
            for x in xs:
                py, px = y - dy, x - dx
                if dy != 0 and not 0 <= px < w:
                    px = x
                if not (0 <= py < h and 0 <= px < w):
                    path[y, x] = cost[y, x]
                    continue
                prev = path[py, px].astype(np.float64)
                best = prev.min()
                step = np.minimum(prev, best + p2[y, x])
                step[1:] = np.minimum(step[1:], prev[:-1] + config.p1)
                step[:-1] = np.minimum(step[:-1], prev[1:] + config.p1)
                path[y, x] = cost[y, x] + step - best
        total += path
    return total


@pytest.mark.parametrize("paths", [4, 8])
def test_aggregate_matches_a_pixel_by_pixel_sgm(paths):
    from hdfd_cli.methods.classical import aggregate, grey

    rng = np.random.default_rng(5)
    cost = rng.random((6, 9, 7), dtype=np.float32)
    left = rng.random((6, 9, 3), dtype=np.float32)
    config = ClassicalConfig(paths=paths)
    expected = _reference_sgm(cost, grey(left) * np.float32(255.0), config)
    np.testing.assert_allclose(aggregate(cost, left, config), expected, rtol=1e-5, atol=1e-5)


def test_blur_cost_is_added_with_its_weight_interpolated_in_radius():
    from hdfd_cli.methods import classical as C

    rng = np.random.default_rng(7)
    left = _texture(rng, 40, 50)
    defocus = _disk_defocus(left, 2.0)
    weight = rng.random((40, 50), dtype=np.float32)
    config = ClassicalConfig()
    base = rng.random((40, 50, 9), dtype=np.float32)
    cost = base.copy()
    C.add_blur_cost(cost, left, defocus, weight, 3.0, 0.4, config)
    lin = lambda im: C.grey(srgb_to_linear(im))  # noqa: E731
    radii = C.blur_radii(0.4 * 5.0, config.radius_step_px)
    levels = C.normalise_levels(
        C.blur_cost_levels(lin(left), lin(defocus), radii, config.ncc_px, config.shift_px),
        config.blur_floor,
    )
    for d in range(9):
        r = 0.4 * abs(d - 3.0) / config.radius_step_px
        i = min(int(r), len(radii) - 2)
        blur = levels[..., i] * (i + 1 - r) + levels[..., i + 1] * (r - i)
        np.testing.assert_allclose(cost[..., d], base[..., d] + weight * blur, atol=2e-6)
