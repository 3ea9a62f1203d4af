"""`hdfd lf-extract` end to end on synthetic captures in every file layout."""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np
import pytest

from hdfd_cli import cli, lfsim, lytro
from hdfd_cli.io import read_json, read_png, read_triplet

LENSLETS = (40, 36)


def _run(monkeypatch, *argv) -> int:
    monkeypatch.setattr(sys, "argv", ["hdfd", "-q", *map(str, argv)])
    with pytest.raises(SystemExit) as info:
        cli.main()
    return info.value.code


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
    from hdfd_cli import lfextract
    from hdfd_cli.color import srgb_to_linear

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
