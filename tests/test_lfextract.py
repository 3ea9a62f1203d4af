"""`hdfd lf-extract` end to end on synthetic captures in every file layout."""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pytest

from hdfd_cli.cli import app as cli
from hdfd_cli.io import read_json, read_png, read_triplet
from hdfd_cli.lightfield import container as lytro
from hdfd_cli.lightfield import sim as lfsim

LENSLETS = (40, 36)


def _run(monkeypatch, *argv) -> int:
    monkeypatch.setattr(sys, "argv", ["hdfd", "-q", *map(str, argv)])
    with pytest.raises(SystemExit) as info:
        cli.main()
    return info.value.code


def _extract_white_pair(monkeypatch, files: dict, out, views: int) -> int:
    """lf-extract a left/right pair with their own white images (files L, R, Lw, Rw)."""
    return _run(
        monkeypatch,
        "lf-extract",
        files["L"],
        files["R"],
        "--out",
        out,
        "--views",
        views,
        "--white-left",
        files["Lw"],
        "--white-right",
        files["Rw"],
    )


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """An Illum pair (two serials), their white images in several forms, and an F01 capture."""
    root = tmp_path_factory.mktemp("rig")
    out = {"root": root}
    for side, serial, delta in (("L", "B5100000001", 0.3), ("R", "B5100000002", 0.35)):
        spec = lfsim.camera_spec("ILLUM", serial=serial)
        plan = lfsim.plan_capture(spec, lenslets=LENSLETS)
        gt = lfsim.two_plane_lightfield(*plan.lf_hw, spec.n_views, -0.2, delta, seed=len(side))
        raw, white = lfsim.render_capture(gt, spec, plan, seed=7 if side == "L" else 8)
        out[side] = lfsim.write_capture_file(root / f"{side}.lfr", spec, plan, raw)
        out[side + "_desktop"] = lfsim.write_capture_file(
            root / f"{side}_desktop.lfp", spec, plan, raw, white, layout="illum-desktop-lfp"
        )
        out[side + "_white"] = lfsim.write_white_lfp(root / f"{side}_white.lfp", spec, plan, white)
        out[side + "_parts"] = (spec, plan, raw, white, gt)
    spec = lfsim.camera_spec("F01")
    plan = lfsim.plan_capture(spec, lenslets=LENSLETS)
    gt = lfsim.plane_lightfield(*plan.lf_hw, spec.n_views, 0.2, seed=5)
    raw, white = lfsim.render_capture(gt, spec, plan, seed=9)
    out["F01"] = lfsim.write_capture_file(root / "f01.lfp", spec, plan, raw)
    out["F01_white"] = lfsim.white_files(spec, plan, white)
    return out


def test_pair_to_triplet_then_skip_then_overwrite(rig, tmp_path, monkeypatch, capsys):
    out = tmp_path / "t"
    code = _run(
        monkeypatch,
        "lf-extract",
        rig["L"],
        rig["R"],
        "--out",
        out,
        "--white-left",
        rig["L_white"],
        "--white-right",
        rig["R_white"],
    )
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "defocus.png",
        "left.png",
        "meta.json",
        "right.png",
    ]
    trip = read_triplet(out)
    assert trip.left.shape == trip.right.shape == trip.defocus.shape
    assert read_png(out / "left.png").dtype == np.uint16
    meta = read_json(out / "meta.json")
    left = meta["cameras"]["left"]
    assert left["camera_serial"] == "B5100000001"
    assert meta["cameras"]["right"]["camera_serial"] == "B5100000002"
    cal = left["calibration"]
    assert cal["source"] == "white" and cal["fit_residual_px"] < 0.2
    assert abs(cal["pitch_px"] - rig["L_parts"][0].pitch_px) < 0.01
    assert meta["refocus"]["auto"] and meta["refocus"]["aperture_views"] >= 5
    assert "focus_disparity_px" in meta and "K" in meta and "stereo_relation" in meta
    lo, hi = meta["refocus"]["auto_range_px_per_view"]
    assert -0.3 < lo < -0.1 and 0.2 < hi < 0.4  # planes at -0.2 and +0.3 px/view
    # the central view is the all-focus image: close to the truth's central view
    gt = rig["L_parts"][4]
    c = gt.shape[0] // 2
    h, w = trip.left.shape[:2]
    err = trip.left[3 : h - 3, 3 : w - 3] - gt[c, c, 3 : h - 3, 3 : w - 3]
    assert 10 * np.log10(1 / np.mean(err**2)) > 32
    # defocus is blurrier than the all-focus view
    assert np.abs(np.diff(trip.defocus, axis=1)).mean() < np.abs(np.diff(trip.left, axis=1)).mean()
    stamp = (out / "meta.json").stat().st_mtime_ns
    capsys.readouterr()
    assert _run(monkeypatch, "lf-extract", rig["L"], rig["R"], "--out", out) == 0
    assert "skipped" in capsys.readouterr().err
    assert (out / "meta.json").stat().st_mtime_ns == stamp
    assert (
        _run(
            monkeypatch,
            "lf-extract",
            rig["L"],
            rig["R"],
            "--out",
            out,
            "--overwrite",
            "--refocus-disparity",
            "0.25",
            "--aperture",
            "3",
        )
        == 0
    )
    meta = read_json(out / "meta.json")
    assert meta["refocus"]["disparity_px_per_view"] == 0.25 and not meta["refocus"]["auto"]
    assert meta["refocus"]["views_averaged"] == 29


def test_desktop_exports_use_their_embedded_white(rig, tmp_path, monkeypatch):
    out = tmp_path / "d"
    assert (
        _run(
            monkeypatch,
            "lf-extract",
            rig["L_desktop"],
            rig["R_desktop"],
            "--out",
            out,
            "--save-lightfield",
            "--bits",
            "8",
        )
        == 0
    )
    meta = read_json(out / "meta.json")
    assert "modulationDataRef" in meta["cameras"]["left"]["white_image"]
    lfield = np.load(out / "lightfield.npy")
    n = meta["n_views"]
    assert lfield.shape[:2] == (n, n) and lfield.shape[2:4] == tuple(meta["size_hw"])
    views = read_png(out / "views.png")
    assert views.shape[:2] == (n * lfield.shape[2], n * lfield.shape[3])


def test_single_capture_gives_views_and_refocus(rig, tmp_path, monkeypatch):
    out = tmp_path / "s"
    assert _run(monkeypatch, "lf-extract", rig["L"], "--out", out) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["defocus.png", "left.png", "lightfield.npy", "meta.json", "views.png"]
    assert read_json(out / "meta.json")["cameras"]["left"]["calibration"]["source"] == (
        "metadata+raw"
    )


def _calibration_files(rig):
    """Three white images of camera L: wrong zoom, right zoom (the true one), other serial."""
    spec, plan, _raw, white, _gt = rig["L_parts"]
    files = {}
    files.update(lfsim.white_files(spec, plan, np.roll(white, 5, axis=1), 0, zoom_step=900.0))
    files.update(lfsim.white_files(spec, plan, white, 1, zoom_step=spec.zoom_step + 3))
    files.update(
        lfsim.white_files(
            spec, plan, np.roll(white, 5, axis=0), 2, serial="B5999999999", zoom_step=spec.zoom_step
        )
    )
    return files


@pytest.mark.parametrize("form", ["tar", "archive", "folder", "mod-pair"])
def test_calibration_sources_choose_the_matching_white(rig, tmp_path, monkeypatch, form):
    files = _calibration_files(rig)
    serial = rig["L_parts"][0].serial
    if form == "tar":
        src = lfsim.write_caldata_tar(tmp_path / f"caldata-{serial}.tar", serial, files)
    elif form == "archive":
        src = lfsim.write_calibration_archive(tmp_path / "cal", files, volumes=2)
    elif form == "folder":
        (tmp_path / "cal" / serial).mkdir(parents=True)
        for name, data in files.items():
            (tmp_path / "cal" / serial / name).write_bytes(data)
        src = tmp_path / "cal"
    else:
        for name, data in files.items():
            (tmp_path / name).write_bytes(data)
        src = tmp_path / "MOD_0001.RAW"
    opt = "--white-left" if form == "mod-pair" else "--calibration"
    out = tmp_path / "o"
    assert _run(monkeypatch, "lf-extract", rig["L"], "--out", out, opt, src) == 0
    meta = read_json(out / "meta.json")["cameras"]["left"]
    assert "MOD_0001.RAW" in meta["white_image"]
    assert meta["calibration"]["source"] == "white" and meta["calibration"]["fit_residual_px"] < 0.2


def test_calibration_for_another_camera_is_refused(rig, tmp_path, monkeypatch, capsys):
    spec, plan, _raw, white, _gt = rig["L_parts"]
    files = lfsim.white_files(spec, plan, white, 0, serial="B5999999999")
    src = lfsim.write_caldata_tar(tmp_path / "caldata-B5999999999.tar", "B5999999999", files)
    out = tmp_path / "o"
    assert _run(monkeypatch, "lf-extract", rig["L"], "--out", out, "--calibration", src) == 1
    err = capsys.readouterr().err
    assert "B5100000001" in err and "B5999999999" in err and not out.exists()


def test_different_camera_models_refused_nothing_written(rig, tmp_path, monkeypatch, capsys):
    out = tmp_path / "x"
    assert _run(monkeypatch, "lf-extract", rig["L"], rig["F01"], "--out", out) == 1
    err = capsys.readouterr().err.strip()
    assert "ILLUM" in err and "F01" in err and str(rig["F01"]) in err and "\n" not in err
    assert not out.exists()


def test_white_image_of_wrong_size_refused(rig, tmp_path, monkeypatch, capsys):
    spec, plan, _raw, white, _gt = rig["L_parts"]
    small = replace(plan, width=plan.width - 4)
    bad = lfsim.write_white_lfp(tmp_path / "w.lfp", spec, small, white[:, :-4])
    out = tmp_path / "x"
    assert (
        _run(monkeypatch, "lf-extract", rig["L"], rig["R"], "--out", out, "--white-left", bad) == 1
    )
    err = capsys.readouterr().err
    assert "w.lfp" in err and "white image is" in err and not out.exists()


def test_not_an_lfp_and_bad_option(rig, tmp_path, monkeypatch, capsys):
    junk = tmp_path / "junk.lfr"
    junk.write_bytes(b"hello world" * 10)
    out = tmp_path / "x"
    assert _run(monkeypatch, "lf-extract", junk, rig["R"], "--out", out) == 1
    assert "junk.lfr" in capsys.readouterr().err and not out.exists()
    assert (
        _run(monkeypatch, "lf-extract", rig["L"], "--out", out, "--refocus-disparity", "near") == 2
    )


def test_f01_capture_with_mod_pair(rig, tmp_path, monkeypatch):
    for name, data in rig["F01_white"].items():
        (tmp_path / name).write_bytes(data)
    out = tmp_path / "f"
    assert (
        _run(
            monkeypatch,
            "lf-extract",
            rig["F01"],
            "--out",
            out,
            "--white-left",
            tmp_path / "MOD_0000.TXT",
        )
        == 0
    )
    meta = read_json(out / "meta.json")
    assert meta["generation"] == "F01" and meta["n_views"] == 11
    assert meta["cameras"]["left"]["bayer"] == "BGGR"
    assert lytro.read_capture(rig["F01"]).info.raw.bits == 12


def test_geometry_correction_hash_selects_the_white(rig, tmp_path, monkeypatch):
    """Illum: the capture's geometryCorrectionRef names the calibration file to use."""
    spec, plan, _raw, white, _gt = rig["L_parts"]
    files = _calibration_files(rig)  # by zoom alone MOD_0001 would win
    files.update(lfsim.white_files(spec, plan, white, 3, zoom_step=500.0))
    files["MOD_0003.GCT"] = lytro.json_bytes({"synthetic": "geometryCorrectionRef"})
    serial = spec.serial
    src = lfsim.write_caldata_tar(tmp_path / f"caldata-{serial}.tar", serial, files)
    out = tmp_path / "g"
    assert _run(monkeypatch, "lf-extract", rig["L"], "--out", out, "--calibration", src) == 0
    assert "MOD_0003.RAW" in read_json(out / "meta.json")["cameras"]["left"]["white_image"]


def test_white_left_may_name_a_desktop_export(rig, tmp_path, monkeypatch):
    out = tmp_path / "w"
    assert (
        _run(monkeypatch, "lf-extract", rig["L"], "--out", out, "--white-left", rig["L_desktop"])
        == 0
    )
    meta = read_json(out / "meta.json")["cameras"]["left"]
    assert meta["white_image"].endswith("(modulationDataRef)")
    assert meta["calibration"]["source"] == "white"


def test_view_disparity_and_stereo_relation_recover_known_geometry():
    from hdfd_cli.color import srgb_to_linear
    from hdfd_cli.lightfield import extract as lfextract

    views = srgb_to_linear(lfsim.plane_lightfield(64, 96, 15, 0.3, seed=4))
    delta = lfextract.view_disparity_map(views[7, 1], views[7, 13], 6)
    assert abs(np.nanmedian(delta) - 0.3) < 0.03
    assert lfextract.auto_focus(delta)[0] == pytest.approx(0.3, abs=0.05)
    # a stereo pair of three fronto-parallel bands at d = 6, 14, 22 px (x_right = x_left - d),
    # whose per-view disparities are 0.02·d + 0.1
    tex = srgb_to_linear(lfsim.bandlimited_texture(96, 220, seed=2))
    d_true = np.repeat(np.array([6.0, 14.0, 22.0], np.float32), 32)[:, None].repeat(160, 1)
    left = tex[:, 30:190]
    shifts = d_true[:, 0].astype(int)
    right = np.stack([tex[y, 30 + shifts[y] : 190 + shifts[y]] for y in range(96)])
    rel = lfextract.stereo_relation(*lfextract.stereo_matches(left, right, 0.02 * d_true + 0.1))
    assert rel is not None
    assert rel["px_per_view_per_stereo_px"] == pytest.approx(0.02, rel=0.05)
    assert rel["offset_px_per_view"] == pytest.approx(0.1, abs=0.02)


# ---------------------------------------------------------------------------------------------
# full-sensor geometry, aligned cameras, optics, white images of other units, colour

RIG = lfsim.StereoRig(view_disparity_ratio=0.02, offset_px_per_view=-0.2)


@pytest.fixture(scope="module")
def stereo_rig(tmp_path_factory):
    """An F01 pair of one scene from two positions (bands at stereo disparities 6, 12, 18 px)."""
    root = tmp_path_factory.mktemp("stereo")
    out = {}
    lfs = None
    for side, serial in (("L", "A303100001"), ("R", "A303100002")):
        spec = lfsim.camera_spec("F01", serial=serial)
        plan = lfsim.plan_capture(spec, lenslets=(110, 40))
        if lfs is None:
            lfs = lfsim.stereo_band_lightfields(*plan.lf_hw, spec.n_views, RIG, seed=3)
        raw, white = lfsim.render_capture(lfs[side == "R"], spec, plan, seed=5)
        out[side] = lfsim.write_capture_file(root / f"{side}.lfp", spec, plan, raw)
        out[side + "_white"] = lfsim.write_white_lfp(root / f"{side}_w.lfp", spec, plan, white)
    return out


def test_optics_match_lfsim_exact_values(stereo_rig, tmp_path, monkeypatch):
    """focus_disparity_px and K, in stereo px between left.png and right.png, vs the rig."""
    r = stereo_rig
    args = ["lf-extract", r["L"], r["R"], "--white-left", r["L_white"], "--white-right"]
    assert _run(monkeypatch, *args, r["R_white"], "--out", tmp_path / "a") == 0
    meta = read_json(tmp_path / "a" / "meta.json")
    assert meta["optics"]["source"] == "fit"
    assert meta["window"]["left_origin_yx"] == meta["window"]["right_origin_yx"] == [0, 0]
    refocus = meta["refocus"]
    focus_px, k_blur = RIG.optics(refocus["disparity_px_per_view"], refocus["blur_radius_views"])
    assert meta["K"] == pytest.approx(k_blur, rel=0.08)
    assert meta["focus_disparity_px"] == pytest.approx(focus_px, abs=1.0)
    # the rig's ratio given: K is exact, the offset is measured
    out = tmp_path / "b"
    assert _run(monkeypatch, *args, r["R_white"], "--out", out, "--view-disparity-ratio", 0.02) == 0
    meta = read_json(out / "meta.json")
    focus_px, k_blur = RIG.optics(
        meta["refocus"]["disparity_px_per_view"], meta["refocus"]["blur_radius_views"]
    )
    assert meta["optics"]["source"] == "given ratio, measured offset"
    assert meta["K"] == pytest.approx(k_blur, rel=1e-3)
    assert meta["focus_disparity_px"] == pytest.approx(focus_px, abs=1.0)


def test_optics_written_even_when_the_pair_cannot_measure_them(rig, tmp_path, monkeypatch):
    """One capture, or a pair with no stereo match: numbers all the same, and where from."""
    out = tmp_path / "s"
    assert _run(monkeypatch, "lf-extract", rig["L"], "--out", out, "--aperture", "4") == 0
    meta = read_json(out / "meta.json")
    assert isinstance(meta["K"], float) and isinstance(meta["focus_disparity_px"], float)
    assert meta["optics"]["source"].startswith("assumed ratio")
    assert meta["K"] == pytest.approx(
        meta["refocus"]["blur_radius_views"] * lfextract.ASSUMED_VIEW_DISPARITY_RATIO, abs=1e-6
    )


from hdfd_cli.lightfield import extract as lfextract  # noqa: E402


@pytest.mark.parametrize(
    ("generation", "sensor_wh", "rotation_deg"),
    [("ILLUM", (7728, 240), 0.5), ("F01", (3280, 200), -0.5)],
)
@pytest.mark.slow
def test_full_width_rotated_strip_pair(tmp_path, monkeypatch, generation, sensor_wh, rotation_deg):
    """Full sensor width, lattice rotated 0.5°: the whole width is decoded, both cameras on
    the same window, and the central view matches the truth."""
    import math

    files = {}
    for side, serial in (("L", "X0000001"), ("R", "X0000002")):
        spec = lfsim.camera_spec(
            generation, rotation_rad=math.radians(rotation_deg), n_views=5, serial=serial
        )
        plan = lfsim.plan_capture(spec, sensor_wh=sensor_wh)
        gt = lfsim.plane_lightfield(*plan.lf_hw, 5, 0.2, seed=1, shift_x_px=3.0 * (side == "R"))
        raw, white = lfsim.render_capture(gt, spec, plan, seed=2)
        files[side] = lfsim.write_capture_file(tmp_path / f"{side}.lfx", spec, plan, raw)
        files[side + "w"] = lfsim.write_white_lfp(tmp_path / f"{side}w.lfp", spec, plan, white)
        files[side + "gt"] = gt[2, 2]
    out = tmp_path / "o"
    assert _extract_white_pair(monkeypatch, files, out, views=5) == 0
    meta = read_json(out / "meta.json")
    for side in ("left", "right"):
        cal = meta["cameras"][side]["calibration"]
        assert cal["lenslets_rows_cols"] == [plan.grid.n_rows, plan.grid.n_cols]
        assert cal["origin_xy_px"] == pytest.approx(plan.grid.origin_xy, abs=0.1)
    assert plan.grid.n_cols * plan.grid.pitch_px > 0.8 * sensor_wh[0]  # not cut mid-frame
    assert meta["size_hw"] == list(plan.lf_hw)
    trip = read_triplet(out)
    for img, truth in ((trip.left, files["Lgt"]), (trip.right, files["Rgt"])):
        err = img[2:-2, 3:-3] - truth[2:-2, 3:-3]
        assert 10 * np.log10(1 / np.mean(err**2)) >= 35.0


def test_white_image_of_another_unit_refused_in_every_form(rig, tmp_path, monkeypatch, capsys):
    """Camera B5100000002's white image offered for B5100000001's capture, in every form."""
    spec, plan, _raw, white, _gt = rig["R_parts"]
    files = lfsim.white_files(spec, plan, white)
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    tar = lfsim.write_caldata_tar(tmp_path / f"caldata-{spec.serial}.tar", spec.serial, files)
    forms = [
        ("--white-left", rig["R_white"]),
        ("--white-left", tmp_path / "MOD_0000.RAW"),
        ("--white-left", rig["R_desktop"]),
        ("--white-left", tar),
        ("--calibration", tar),
    ]
    for opt, src in forms:
        out = tmp_path / "x"
        assert _run(monkeypatch, "lf-extract", rig["L"], "--out", out, opt, src) == 1, src
        err = capsys.readouterr().err.strip()
        assert "B5100000001" in err and "B5100000002" in err and "\n" not in err, err
        assert not out.exists()


@pytest.mark.slow
def test_calibration_repeatable_and_folder_of_tars(rig, tmp_path, monkeypatch):
    """A pair from two units with one caldata tar each: --calibration twice, or their folder."""
    tars = {}
    (tmp_path / "cal").mkdir()
    for side in ("L", "R"):
        spec, plan, _raw, white, _gt = rig[side + "_parts"]
        files = lfsim.white_files(spec, plan, white)
        tars[side] = lfsim.write_caldata_tar(
            tmp_path / "cal" / f"caldata-{spec.serial}.tar", spec.serial, files
        )
    for i, opts in enumerate(
        (
            ["--calibration", tars["L"], "--calibration", tars["R"]],
            ["--calibration", tmp_path / "cal"],
        )
    ):
        out = tmp_path / f"o{i}"
        assert _run(monkeypatch, "lf-extract", rig["L"], rig["R"], "--out", out, *opts) == 0
        cams = read_json(out / "meta.json")["cameras"]
        assert "caldata-B5100000001.tar" in cams["left"]["white_image"]
        assert "caldata-B5100000002.tar" in cams["right"]["white_image"]


def test_color_linear_keeps_what_the_srgb_clip_drops(rig, tmp_path, monkeypatch):
    base = ["lf-extract", rig["L"], "--white-left", rig["L_white"], "--aperture", "3"]
    assert _run(monkeypatch, *base, "--out", tmp_path / "s") == 0
    assert _run(monkeypatch, *base, "--out", tmp_path / "l", "--color", "linear") == 0
    meta = read_json(tmp_path / "l" / "meta.json")["color"]
    assert meta["mode"] == "linear" and meta["linear_png_range"] == lfextract.LINEAR_PNG_RANGE
    png = read_png(tmp_path / "l" / "left.png")
    assert png.dtype == np.uint16
    linear = png.astype(np.float64) / 65535 * lfextract.LINEAR_PNG_RANGE
    srgb = read_png(tmp_path / "s" / "left.png").astype(np.float64) / 65535
    inside = linear < 0.98
    from hdfd_cli.color import srgb_to_linear

    np.testing.assert_allclose(srgb_to_linear(srgb)[inside], linear[inside], atol=2e-3)
    above = (linear > 1.0).mean()  # what the sRGB output clips at 1 survives here
    assert above == pytest.approx(meta["left_clipped"]["above_1"], abs=1e-3)


def test_two_units_with_offset_lattices_are_cropped_to_one_scene_window(tmp_path, monkeypatch):
    """The right unit's lattice sits 2.3 lenslets right and 0.8 rows up on its sensor: after
    lf-extract the only offset between left.png and right.png is the stereo disparity."""
    specs, plans = {}, {}
    for side, serial, offset in (("L", "A1", (0.0, 0.0)), ("R", "A2", (23.3, -7.0))):
        specs[side] = lfsim.camera_spec("F01", serial=serial, n_views=7)
        plans[side] = lfsim.plan_capture(specs[side], lenslets=(80, 40), offset_px=offset)
    scene = plans["L"].grid
    truth, files = {}, {}
    for side, shift in (("L", 0.0), ("R", 4.0)):
        gt = lfsim.plane_lightfield(*scene.out_size_hw, 7, 0.1, seed=2, shift_x_px=shift)
        raw, white = lfsim.render_capture(gt, specs[side], plans[side], seed=3, scene_grid=scene)
        files[side] = lfsim.write_capture_file(
            tmp_path / f"{side}.lfp", specs[side], plans[side], raw
        )
        files[side + "w"] = lfsim.write_white_lfp(
            tmp_path / f"{side}w.lfp", specs[side], plans[side], white
        )
        truth[side] = gt[3, 3]
    out = tmp_path / "o"
    assert _extract_white_pair(monkeypatch, files, out, views=7) == 0
    meta = read_json(out / "meta.json")
    window = meta["window"]
    (ly, lx), (h, w) = window["left_origin_yx"], window["size_hw"]
    # the sensors are alike, so both rectangles start at the top-left lenslet: the offset is
    # the fraction of a lenslet by which the lattices differ, removed by resampling
    assert np.abs(window["right_subpixel_shift_xy"]).max() > 0.1
    trip = read_triplet(out)
    for img, side in ((trip.left, "L"), (trip.right, "R")):
        expected = truth[side][ly : ly + h, lx : lx + w]
        err = img[2:-2, 3:-3] - expected[2:-2, 3:-3]
        # 45–47 dB; 36 dB without the sub-pixel alignment of the right view
        assert 10 * np.log10(1 / np.mean(err**2)) >= 40.0, side


def test_malformed_metadata_value_exits_1_with_one_line(rig, tmp_path, monkeypatch, capsys):
    spec, plan, raw, _white, _gt = rig["L_parts"]
    info = lfsim.frame_info(spec, plan)
    meta, private = lytro.build_frame_metadata(info)
    meta["devices"]["mla"]["rotation"] = "0.001"  # a string where a number belongs
    raw_b = lytro.pack_raw(raw, info.raw.bits, info.raw.endianness)
    meta_b, priv_b = lytro.json_bytes(meta), lytro.json_bytes(private)
    frame = {
        "imageRef": lytro.sha1_ref(raw_b),
        "metadataRef": lytro.sha1_ref(meta_b),
        "privateMetadataRef": lytro.sha1_ref(priv_b),
    }
    toc = {"frames": [{"frame": frame}]}
    bad = tmp_path / "bad.lfr"
    bad.write_bytes(lytro.encode_container(toc, [raw_b, meta_b, priv_b], toc_first=False))
    out = tmp_path / "x"
    assert _run(monkeypatch, "lf-extract", bad, "--out", out) == 1
    err = capsys.readouterr().err.strip()
    assert "bad.lfr" in err and "devices.mla.rotation" in err and "\n" not in err
    assert "Traceback" not in err and not out.exists()
