"""`lf-extract` on stereo rigs of both parallax signs: optics, far-end refocus, the chain to
`infer`, white images checked against the capture, flags that change only what they name."""

from __future__ import annotations

import logging
import math
import sys
import zlib
from dataclasses import replace

import numpy as np
import pytest

from hdfd_cli.cli import app as cli
from hdfd_cli.errors import InputError
from hdfd_cli.io import read_json, read_pfm, read_png
from hdfd_cli.lightfield import extract as lfextract
from hdfd_cli.lightfield import output as lfoutput
from hdfd_cli.lightfield import parallax
from hdfd_cli.lightfield import sim as lfsim

BANDS = (3.3, 7.6, 13.9)  # stereo disparities, px (the held-out pairs' planes)
RIGS = {
    "positive": lfsim.StereoRig(view_disparity_ratio=0.098, offset_px_per_view=-0.7),
    "negative": lfsim.StereoRig(view_disparity_ratio=-0.098, offset_px_per_view=0.7),
}


def _run(monkeypatch, *argv) -> int:
    monkeypatch.setattr(sys, "argv", ["hdfd", "-q", *map(str, argv)])
    with pytest.raises(SystemExit) as info:
        cli.main()
    return info.value.code


def _pair_args(pair: lfsim.StereoPair) -> list:
    p = pair.paths
    return [p["L"], p["R"], "--white-left", p["Lw"], "--white-right", p["Rw"]]


def _exact(pair: lfsim.StereoPair, meta: dict) -> tuple[float, float]:
    ref = meta["refocus"]
    return pair.rig.optics(ref["disparity_px_per_view"], ref["blur_radius_views"])


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    """F01 crops (110×40 lenslets) of rigs of both signs, lattices rotated differently."""
    out = {}
    for (name, rig), rot in zip(RIGS.items(), (0.3, -0.2), strict=True):
        root = tmp_path_factory.mktemp(name)
        out[name] = lfsim.write_stereo_pair(
            root, "F01", rig, BANDS, lenslets=(110, 40), seed=3, rotation_rad=math.radians(rot)
        )
    return out


@pytest.mark.parametrize("sign", list(RIGS))
def test_optics_within_targets_for_either_sign(pairs, tmp_path, monkeypatch, sign):
    """K within 10 %, d_f within 1 px of the rig's exact values; the fit has the rig's sign."""
    pair = pairs[sign]
    out = tmp_path / "t"
    assert _run(monkeypatch, "lf-extract", *_pair_args(pair), "--out", out) == 0
    meta = read_json(out / "meta.json")
    focus_px, k_blur = _exact(pair, meta)
    assert meta["optics"]["source"] == "fit"
    assert meta["K"] == pytest.approx(k_blur, rel=0.10)
    assert meta["focus_disparity_px"] == pytest.approx(focus_px, abs=1.0)
    rel = meta["stereo_relation"]
    assert rel["usable"] and np.sign(rel["slope"]) == np.sign(pair.rig.view_disparity_ratio)
    assert rel["slope"] == pytest.approx(pair.rig.view_disparity_ratio, rel=0.10)
    assert rel["r2"] > 0.9 and rel["slope_significance"] > 20


@pytest.mark.parametrize("sign", list(RIGS))
def test_auto_refocus_takes_the_far_end(pairs, tmp_path, monkeypatch, sign):
    """The far end is the smallest stereo disparity, whichever way δ runs with d."""
    pair = pairs[sign]
    out = tmp_path / "t"
    assert _run(monkeypatch, "lf-extract", *_pair_args(pair), "--out", out) == 0
    meta = read_json(out / "meta.json")
    assert meta["refocus"]["auto"] and meta["refocus"]["auto_end"] == "far"
    far = pair.rig.far_focus_px_per_view(BANDS)
    assert meta["refocus"]["disparity_px_per_view"] == pytest.approx(far, abs=0.05)
    assert meta["focus_disparity_px"] == pytest.approx(min(BANDS), abs=1.0)


@pytest.mark.parametrize("sign", list(RIGS))
def test_given_ratio_of_either_sign(pairs, tmp_path, monkeypatch, sign):
    pair = pairs[sign]
    ratio = pair.rig.view_disparity_ratio
    out = tmp_path / "t"
    args = [*_pair_args(pair), "--out", out, "--view-disparity-ratio", ratio]
    assert _run(monkeypatch, "lf-extract", *args) == 0
    meta = read_json(out / "meta.json")
    focus_px, k_blur = _exact(pair, meta)
    assert meta["optics"]["source"] == "given ratio, measured offset"
    assert meta["K"] == pytest.approx(k_blur, rel=1e-3)
    assert meta["focus_disparity_px"] == pytest.approx(focus_px, abs=1.0)


def test_a_given_ratio_of_the_wrong_sign_is_said_to_be_wrong(pairs, tmp_path, caplog):
    pair = pairs["negative"]
    config = lfextract.LfConfig(
        white_left=pair.paths["Lw"],
        white_right=pair.paths["Rw"],
        view_disparity_ratio=-pair.rig.view_disparity_ratio,
    )
    with caplog.at_level(logging.WARNING):
        lfextract.extract(pair.paths["L"], pair.paths["R"], tmp_path / "w", config)
    assert any("opposite sign" in r.getMessage() for r in caplog.records)


def test_flipped_view_axes_flip_the_signs_not_the_triplet(pairs, tmp_path, monkeypatch):
    pair = pairs["negative"]
    outs = {}
    for axes in ("sensor", "flipped"):
        outs[axes] = tmp_path / axes
        args = [*_pair_args(pair), "--out", outs[axes], "--view-axes", axes, "--save-lightfield"]
        assert _run(monkeypatch, "lf-extract", *args) == 0
    a, b = (read_json(outs[k] / "meta.json") for k in ("sensor", "flipped"))
    assert b["view_axes"]["convention"] == "flipped"
    assert b["stereo_relation"]["slope"] == pytest.approx(-a["stereo_relation"]["slope"])
    assert b["refocus"]["disparity_px_per_view"] == pytest.approx(
        -a["refocus"]["disparity_px_per_view"]
    )
    assert (a["K"], a["focus_disparity_px"]) == (b["K"], b["focus_disparity_px"])
    for name in ("left.png", "right.png", "defocus.png"):
        assert (outs["sensor"] / name).read_bytes() == (outs["flipped"] / name).read_bytes()
    la, lb = (np.load(outs[k] / "lightfield.npy") for k in ("sensor", "flipped"))
    np.testing.assert_array_equal(la[::-1, ::-1], lb)


@pytest.mark.parametrize("color", ["srgb", "linear"])
def test_lightfield_flags_leave_the_triplet_byte_identical(pairs, tmp_path, monkeypatch, color):
    """--save-lightfield and --eslf add files; left/right/defocus.png stay the same bytes."""
    pair = pairs["positive"]
    runs = {"plain": [], "saved": ["--save-lightfield", "--eslf"]}
    for name, extra in runs.items():
        args = [*_pair_args(pair), "--out", tmp_path / name, "--color", color, *extra]
        assert _run(monkeypatch, "lf-extract", *args) == 0
    assert (tmp_path / "saved" / "lightfield.eslf.png").exists()
    assert not (tmp_path / "plain" / "lightfield.npy").exists()
    for img in ("left.png", "right.png", "defocus.png"):
        assert (tmp_path / "plain" / img).read_bytes() == (tmp_path / "saved" / img).read_bytes()
    a, b = (read_json(tmp_path / k / "meta.json") for k in runs)
    assert (a["K"], a["focus_disparity_px"]) == (b["K"], b["focus_disparity_px"])


def _chunks(path) -> dict[bytes, bytes]:
    data = path.read_bytes()
    pos, out = 8, {}
    while pos < len(data):
        n = int.from_bytes(data[pos : pos + 4], "big")
        kind, payload = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        crc = int.from_bytes(data[pos + 8 + n : pos + 12 + n], "big")
        assert crc == zlib.crc32(kind + payload) & 0xFFFFFFFF
        out.setdefault(kind, payload)
        pos += 12 + n
    return out


def test_linear_mode_keeps_highlights_everywhere_and_says_it_is_linear(tmp_path, monkeypatch):
    """A capture brighter than its white image: values above 1 survive in every output."""
    spec = lfsim.camera_spec("ILLUM")
    plan = lfsim.plan_capture(spec, lenslets=(40, 36))
    gt = 0.72 + 0.2 * lfsim.plane_lightfield(*plan.lf_hw, spec.n_views, 0.2, seed=2)
    raw, white = lfsim.render_capture(gt, spec, plan, seed=3)
    bright = np.clip((raw.astype(np.float64) - spec.black) * 1.75 + spec.black, 0, spec.white)
    cap = lfsim.write_capture_file(tmp_path / "c.lfr", spec, plan, bright.astype(np.uint16))
    w = lfsim.write_white_lfp(tmp_path / "w.lfp", spec, plan, white)
    outs = {}
    for extra in ([], ["--save-lightfield"]):
        outs[bool(extra)] = tmp_path / f"o{len(extra)}"
        args = [cap, "--white-left", w, "--out", outs[bool(extra)], "--color", "linear", *extra]
        assert _run(monkeypatch, "lf-extract", *args) == 0
    left = read_png(outs[True] / "left.png").astype(np.float64) / 65535 * 4
    assert (left > 1.02).mean() > 0.2, left.max()  # highlights kept in left.png ...
    defocus = read_png(outs[True] / "defocus.png").astype(np.float64) / 65535 * 4
    assert (defocus > 1.02).mean() > 0.2
    lfield = np.load(outs[True] / "lightfield.npy").astype(np.float64)
    c = lfield.shape[0] // 2
    assert (lfield[c, c] > 1.02).mean() > 0.2  # ... in lightfield.npy too, and it is linear
    np.testing.assert_allclose(lfield[c, c], left, atol=4 / 65535 + 2e-3)
    for name in ("left.png", "defocus.png", "views.png"):
        chunks = _chunks(outs[True] / name)
        assert chunks[b"gAMA"] == (100000).to_bytes(4, "big") and b"cHRM" in chunks
    for name in ("left.png", "defocus.png"):
        assert (outs[True] / name).read_bytes() == (outs[False] / name).read_bytes()


def test_srgb_pngs_carry_no_linear_chunk(pairs, tmp_path, monkeypatch):
    out = tmp_path / "s"
    assert _run(monkeypatch, "lf-extract", *_pair_args(pairs["positive"]), "--out", out) == 0
    assert b"gAMA" not in _chunks(out / "left.png")


def test_eslf_mosaic_is_the_light_field_lenslet_major(pairs, tmp_path, monkeypatch):
    pair = pairs["positive"]
    out = tmp_path / "e"
    args = [pair.paths["L"], "--white-left", pair.paths["Lw"], "--out", out, "--eslf"]
    assert _run(monkeypatch, "lf-extract", *args) == 0
    meta = read_json(out / "meta.json")
    n = meta["n_views"]
    eslf = lfoutput.read_eslf(out / "lightfield.eslf.png", n)
    lfield = np.load(out / "lightfield.npy").astype(np.float64)
    assert eslf.shape == (*lfield.shape[:4], 4)
    np.testing.assert_allclose(eslf[..., :3] / 65535, lfield, atol=1e-3)
    alpha = eslf[:, :, 0, 0, 3] > 0
    assert alpha.sum() == meta["cameras"]["left"]["views_valid"] and alpha[n // 2, n // 2]


def test_single_capture_does_not_warn_about_a_pair(pairs, tmp_path, caplog):
    pair = pairs["positive"]
    config = lfextract.LfConfig(white_left=pair.paths["Lw"])
    with caplog.at_level(logging.INFO):
        res = lfextract.extract(pair.paths["L"], None, tmp_path / "s", config)
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert not warnings, warnings
    assert res.meta["optics"]["source"] == "assumed ratio, single capture: offset 0"
    assert any("single capture" in r.getMessage() for r in caplog.records)


def test_fit_quality_and_the_reason_it_is_not_used():
    rng = np.random.default_rng(0)
    d = rng.uniform(3, 14, 5000)
    rel = parallax.fit_relation(d, -0.1 * d + 0.7 + rng.normal(0, 0.01, d.size))
    assert rel.usable and rel.slope == pytest.approx(-0.1, rel=0.01) and rel.r2 > 0.99
    one_depth = parallax.fit_relation(np.full(5000, 7.0) + rng.normal(0, 0.1, 5000), d * 0)
    assert not one_depth.usable and "one depth" in one_depth.reason
    flat = parallax.fit_relation(d, rng.normal(0, 0.05, d.size))
    assert not flat.usable and "not significant" in flat.reason
    few = parallax.fit_relation(d[:50], d[:50])
    assert not few.usable and "too little texture" in few.reason
    opt = parallax.optics(d, -0.1 * d + 0.7, 0.3, 4.0, None)
    assert opt["K"] == pytest.approx(0.4, rel=1e-3)
    assert opt["focus_disparity_px"] == pytest.approx(4.0, abs=1e-3)


def test_ratio_zero_and_refocus_out_of_range_are_usage_errors(pairs, tmp_path, monkeypatch):
    args = [*_pair_args(pairs["positive"]), "--out", tmp_path / "x"]
    assert _run(monkeypatch, "lf-extract", *args, "--view-disparity-ratio", "0") == 2
    assert _run(monkeypatch, "lf-extract", *args, "--refocus-disparity", "1e300") == 2
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------------------------------------
# white images checked against the capture


@pytest.fixture(scope="module")
def units(tmp_path_factory):
    """Two Illum units whose lattices sit 1.8 px apart on their sensors; whites without serial."""
    root = tmp_path_factory.mktemp("units")
    out = {}
    for side, offset in (("A", (0.0, 0.0)), ("B", (1.5, -1.0))):
        spec = lfsim.camera_spec("ILLUM", serial=f"B51000000{side == 'B'}")
        plan = lfsim.plan_capture(spec, lenslets=(50, 40), offset_px=offset)
        gt = lfsim.two_plane_lightfield(*plan.lf_hw, spec.n_views, -0.2, 0.3, seed=4)
        raw, white = lfsim.render_capture(gt, spec, plan, seed=5)
        out[side] = lfsim.write_capture_file(root / f"{side}.lfr", spec, plan, raw)
        anonymous = replace(spec, serial="")
        out[side + "w"] = lfsim.write_white_lfp(root / f"{side}w.lfp", anonymous, plan, white)
    return out


def test_white_of_another_unit_without_serial_is_refused(units, tmp_path, monkeypatch, capsys):
    out = tmp_path / "x"
    code = _run(monkeypatch, "lf-extract", units["A"], "--white-left", units["Bw"], "--out", out)
    assert code == 1
    err = capsys.readouterr().err.strip()
    assert "Bw.lfp" in err and "A.lfr" in err and "lattice" in err and "\n" not in err
    assert not out.exists()


def test_forced_white_is_used_with_a_warning_and_an_honest_residual(units, tmp_path, caplog):
    config = lfextract.LfConfig(white_left=units["Bw"], force=True)
    with caplog.at_level(logging.WARNING):
        res = lfextract.extract(units["A"], None, tmp_path / "f", config)
    assert any("--force" in r.getMessage() for r in caplog.records)
    cal = res.meta["cameras"]["left"]["calibration"]
    assert cal["white_vs_capture_px"] > 1.0 and cal["fit_residual_px"] > 1.0
    assert cal["white_fit_residual_px"] < 0.05  # the white image fits itself perfectly well
    good = lfextract.extract(
        units["A"], None, tmp_path / "g", lfextract.LfConfig(white_left=units["Aw"])
    )
    cal = good.meta["cameras"]["left"]["calibration"]
    assert cal["fit_residual_px"] < 0.15 and cal["white_vs_capture_px"] < 0.3


def test_check_needs_no_serial_and_ignores_a_forged_one(units):
    from hdfd_cli.lightfield import container as lytro
    from hdfd_cli.lightfield import white as lfwhite
    from hdfd_cli.lightfield.decode import calibrate_from_white

    cap = lytro.read_capture(units["A"])
    for name, bad in (("Aw", False), ("Bw", True)):
        w = lfwhite.load_white(units[name], cap)
        w.info = replace(w.info, serial=cap.info.serial)  # "forged": the capture's serial
        grid = calibrate_from_white(w.dn, w.info, cap.info.mla)
        if bad:
            with pytest.raises(InputError, match="lattice"):
                lfwhite.check_white_on_capture(w, cap, grid)
        else:
            assert lfwhite.check_white_on_capture(w, cap, grid).mismatch_px < 0.3


# ---------------------------------------------------------------------------------------------
# the chain: lf-extract, then infer with the optics it wrote


@pytest.mark.slow
@pytest.mark.parametrize("sign", list(RIGS))
def test_infer_with_the_written_optics_is_no_worse_than_with_the_exact(tmp_path, monkeypatch, sign):
    rig = RIGS[sign]
    pair = lfsim.write_stereo_pair(tmp_path / "p", "F01", rig, BANDS, lenslets=(200, 150), seed=6)
    trip = tmp_path / "trip"
    assert _run(monkeypatch, "lf-extract", *_pair_args(pair), "--out", trip) == 0
    meta = read_json(trip / "meta.json")
    focus_px, k_blur = _exact(pair, meta)
    (y0, x0), (h, w) = meta["window"]["left_origin_yx"], meta["window"]["size_hw"]
    truth = pair.disparity[y0 : y0 + h, x0 : x0 + w]
    mae = {}
    exact = ["--focus-disparity", f"{focus_px:.5f}", "--aperture-k", f"{k_blur:.6f}"]
    for name, extra in (("written", []), ("exact", exact)):
        out = tmp_path / name
        assert _run(monkeypatch, "infer", trip, "--out", out, "--device", "cpu", *extra) == 0
        pred = read_pfm(out / "trip" / "disparity.pfm")
        mae[name] = float(np.nanmean(np.abs(pred - truth)[8:-8, 8:-8]))
    assert mae["written"] <= mae["exact"] + 0.02, mae


@pytest.mark.slow
@pytest.mark.parametrize(
    ("generation", "sensor_wh", "sign", "rotation_deg"),
    [
        ("F01", (3280, 3280), "negative", 0.5),
        ("F01", (3280, 3280), "positive", -0.3),
        ("ILLUM", (7728, 1200), "negative", -0.5),
        ("ILLUM", (7728, 1200), "positive", 0.2),
    ],
)
def test_full_sensor_pairs_of_both_signs_meet_the_optics_targets(
    tmp_path, monkeypatch, generation, sensor_wh, sign, rotation_deg
):
    """Full F01 sensors and full-width Illum strips, lattices rotated, the right unit's
    lattice offset: K within 10 %, d_f within 1 px, the far end, the right white accepted."""
    ratio, offset = {"F01": (0.098, -0.7), "ILLUM": (0.113, -0.8)}[generation]
    k = 1 if sign == "positive" else -1
    rig = lfsim.StereoRig(k * ratio, k * offset)
    pair = lfsim.write_stereo_pair(
        tmp_path / "p",
        generation,
        rig,
        BANDS,
        sensor_wh=sensor_wh,
        seed=9,
        right_offset_px=(2.3, -1.1),
        rotation_rad=math.radians(rotation_deg),
    )
    out = tmp_path / "t"
    assert _run(monkeypatch, "lf-extract", *_pair_args(pair), "--out", out) == 0
    meta = read_json(out / "meta.json")
    focus_px, k_blur = _exact(pair, meta)
    assert meta["optics"]["source"] == "fit"
    assert meta["K"] == pytest.approx(k_blur, rel=0.10)
    assert meta["focus_disparity_px"] == pytest.approx(focus_px, abs=1.0)
    assert meta["focus_disparity_px"] == pytest.approx(min(BANDS), abs=1.0)  # the far end
    for side in ("left", "right"):
        cal = meta["cameras"][side]["calibration"]
        assert cal["white_vs_capture_px"] < 0.2
        assert cal["coverage"] > (0.97 if generation == "F01" else 0.93)  # strips lose wedges
