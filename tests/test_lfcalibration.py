"""Calibration sets of several units, hostile archives and JSON, and listed hot pixels."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import tarfile
import time

import numpy as np
import pytest

from hdfd_cli.cli import app as cli
from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.io import read_image, read_json
from hdfd_cli.lightfield import container as lytro
from hdfd_cli.lightfield import defects
from hdfd_cli.lightfield import sim as lfsim
from hdfd_cli.lightfield import white as lfwhite


def _run(monkeypatch, *argv) -> int:
    monkeypatch.setattr(sys, "argv", ["hdfd", "-q", *map(str, argv)])
    with pytest.raises(SystemExit) as info:
        cli.main()
    return info.value.code


@pytest.fixture(scope="module")
def two_units(tmp_path_factory):
    """An Illum pair from two units whose lattices sit 1.6 px apart, and their white images."""
    root = tmp_path_factory.mktemp("units")
    out = {"root": root}
    for side, serial, offset in (
        ("L", "B5100000001", (0.0, 0.0)),
        ("R", "B5100000002", (1.2, 1.0)),
    ):
        spec = lfsim.camera_spec("ILLUM", serial=serial)
        plan = lfsim.plan_capture(spec, lenslets=(40, 36), offset_px=offset)
        gt = lfsim.plane_lightfield(*plan.lf_hw, spec.n_views, 0.1, seed=7)
        raw, white = lfsim.render_capture(gt, spec, plan, seed=8)
        out[side] = lfsim.write_capture_file(root / f"{side}.lfr", spec, plan, raw)
        out[side + "_files"] = lfsim.white_files(spec, plan, white)  # MOD_0000.RAW/.TXT both
        out[side + "_spec"] = spec
    return out


def _both_units_tar(path, units, order):
    """One tar holding both units' ``<serial>/MOD_0000.*`` (same base names) and manifests."""
    members = []
    for side in order:
        serial = units[side + "_spec"].serial
        files = units[side + "_files"]
        manifest = {
            "calibrationFiles": [{"name": n, "hash": lytro.sha1_ref(b)} for n, b in files.items()]
        }
        members.append((f"{serial}/cal_file_manifest.json", json.dumps(manifest).encode()))
        members += [(f"{serial}/{n}", b) for n, b in files.items()]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tar.addfile(ti, io.BytesIO(data))
    path.write_bytes(buf.getvalue())
    return path


@pytest.mark.parametrize("order", ["LR", "RL"])
def test_a_tar_of_two_units_keys_members_by_unit_and_file(two_units, tmp_path, monkeypatch, order):
    tar = _both_units_tar(tmp_path / "both.tar", two_units, order)
    out = tmp_path / "o"
    args = [two_units["L"], two_units["R"], "--out", out, "--calibration", tar]
    assert _run(monkeypatch, "lf-extract", *args) == 0
    cams = read_json(out / "meta.json")["cameras"]
    assert cams["left"]["white_image"].endswith("both.tar:B5100000001/MOD_0000.RAW")
    assert cams["right"]["white_image"].endswith("both.tar:B5100000002/MOD_0000.RAW")
    for side in ("left", "right"):
        assert cams[side]["calibration"]["white_vs_capture_px"] < 0.3


def test_a_tar_of_two_units_pairs_each_raw_with_its_own_txt(two_units, tmp_path):
    tar = _both_units_tar(tmp_path / "both.tar", two_units, "RL")
    cands = lfwhite.calibration_candidates(tar)
    assert sorted((c.name.rsplit(":", 1)[1], c.info.serial) for c in cands) == [
        ("B5100000001/MOD_0000.RAW", "B5100000001"),
        ("B5100000002/MOD_0000.RAW", "B5100000002"),
    ]
    assert all(c.hash_refs for c in cands)  # each unit's manifest serves its own folder


def _sparse_tar_bomb(path) -> None:
    """A ~10 KB GNU sparse tar whose MOD_0000.RAW declares 40 GiB (needs GNU tar)."""
    big = path.parent / "MOD_0000.RAW"
    with big.open("wb") as fh:
        fh.truncate(40 << 30)
    subprocess.run(
        ["tar", "--sparse", "-cf", str(path), "-C", str(path.parent), big.name], check=True
    )
    big.unlink()


def _header_only_bomb(path) -> None:
    """A tar whose member header declares 40 GiB with no data behind it."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.GNU_FORMAT) as tar:
        ti = tarfile.TarInfo("B5100000001/MOD_0000.RAW")
        ti.size = 40 << 30
        tar.addfile(ti)  # the header alone
    path.write_bytes(buf.getvalue())


@pytest.mark.parametrize("kind", ["sparse", "header"])
def test_a_calibration_member_declaring_40_gib_is_refused_at_once(
    two_units, tmp_path, monkeypatch, capsys, kind
):
    bomb = tmp_path / "caldata-B5100000001.tar"
    if kind == "sparse":
        if shutil.which("tar") is None:
            pytest.skip("needs GNU tar to build a sparse archive")
        _sparse_tar_bomb(bomb)
    else:
        _header_only_bomb(bomb)
    assert bomb.stat().st_size < 64 << 10
    out = tmp_path / "o"
    t0 = time.perf_counter()
    code = _run(monkeypatch, "lf-extract", two_units["L"], "--out", out, "--calibration", bomb)
    assert time.perf_counter() - t0 < 1.0 + 2.0  # + the capture's own read
    assert code == 1
    err = capsys.readouterr().err.strip()
    assert "MOD_0000.RAW" in err and "40 GiB" in err and "--max-input-gib" in err
    assert "\n" not in err and not out.exists()
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="declares 40 GiB"):
        lfwhite.calibration_candidates(bomb)
    assert time.perf_counter() - t0 < 1.0


def test_files_over_the_input_limit_are_refused_and_the_limit_can_be_raised(
    two_units, tmp_path, monkeypatch, capsys
):
    out = tmp_path / "o"
    args = ["lf-extract", two_units["L"], "--out", out, "--max-input-gib", "0.0001"]
    assert _run(monkeypatch, *args) == 1
    err = capsys.readouterr().err
    assert "L.lfr" in err and "--max-input-gib" in err and not out.exists()
    assert _run(monkeypatch, *args[:-1], "2") == 0


def _nested(depth: int) -> bytes:
    return b'{"picture": ' + b"[" * depth + b"]" * depth + b"}"


@pytest.mark.parametrize("depth", [10_000, 200_000])
def test_deeply_nested_toc_is_a_clean_error(tmp_path, monkeypatch, capsys, depth):
    data = lytro.encode_container(_nested(depth), [b"x" * 16], toc_first=True)
    bad = tmp_path / "deep.lfp"
    bad.write_bytes(data)
    with pytest.raises(FormatError, match="nested too deeply"):
        lytro.read_capture(bad)
    assert _run(monkeypatch, "lf-extract", bad, "--out", tmp_path / "o") == 1
    err = capsys.readouterr().err.strip()
    assert "deep.lfp" in err and "nested" in err and "\n" not in err and "Traceback" not in err


def test_deeply_nested_calibration_json_is_a_clean_error(two_units, tmp_path, monkeypatch, capsys):
    files = dict(two_units["L_files"])
    files["MOD_0000.TXT"] = b'{"master": ' + b"[" * 50_000 + b"]" * 50_000 + b"}"
    (tmp_path / "cal").mkdir()
    for name, data in files.items():
        (tmp_path / "cal" / name).write_bytes(data)
    out = tmp_path / "o"
    args = [two_units["L"], "--out", out, "--calibration", tmp_path / "cal"]
    assert _run(monkeypatch, "lf-extract", *args) == 1
    err = capsys.readouterr().err.strip()
    assert "MOD_0000.TXT" in err and "nested" in err and "\n" not in err
    manifest = b'{"calibrationFiles": ' + b"[" * 50_000 + b"]" * 50_000 + b"}"
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name, data in {**two_units["L_files"], "cal_file_manifest.json": manifest}.items():
            ti = tarfile.TarInfo(f"B5100000001/{name}")
            ti.size = len(data)
            tar.addfile(ti, io.BytesIO(data))
    (tmp_path / "deep.tar").write_bytes(buf.getvalue())
    with pytest.raises(FormatError, match="nested too deeply"):
        lfwhite.calibration_candidates(tmp_path / "deep.tar")


def test_metadata_value_nested_too_deeply_to_print_is_named(tmp_path):
    info = lfsim.frame_info(
        lfsim.camera_spec("F01"), lfsim.plan_capture(lfsim.camera_spec("F01"), lenslets=(8, 8))
    )
    meta, private = lytro.build_frame_metadata(info)
    deep: list = []
    node = deep
    for _ in range(900):
        node.append([])
        node = node[0]
    meta["devices"]["mla"]["rotation"] = deep
    with pytest.raises(FormatError, match="devices.mla.rotation"):
        lytro.parse_frame_info(meta, private, "x")


# ---------------------------------------------------------------------------------------------
# hot and defective pixels


def test_hot_pixel_lists_parse_in_every_layout():
    xy = np.array([[3, 4], [100, 7], [5, 900]])
    np.testing.assert_array_equal(
        defects.parse_hot_pixel_chunk(defects.encode_hot_pixel_chunk(xy), "h"), xy
    )
    as_json = json.dumps({"hotPixels": [{"x": 3, "y": 4}, [100, 7], "junk", [1.5, 2]]}).encode()
    np.testing.assert_array_equal(defects.parse_hot_pixel_chunk(as_json, "h"), xy[:2])
    assert defects.parse_hot_pixel_chunk(b"\x00\x01garbage", "h").shape == (0, 2)
    assert defects.parse_hot_pixel_chunk(lytro.json_bytes({"synthetic": "x"}), "h").shape == (0, 2)
    meta = {"devices": {"mla": {"defectArray": [[1, 2], {"x": 3, "y": 4}, {"lens": 7}]}}}
    np.testing.assert_array_equal(defects.metadata_defects(meta, "m"), [[1, 2], [3, 4]])
    assert defects.metadata_defects({"devices": {"mla": {"defectArray": "x"}}}, "m").shape == (0, 2)


def test_correct_pixels_uses_same_colour_neighbours():
    dn = np.tile(np.array([[10, 20], [30, 40]], np.uint16), (8, 8))
    bad = dn.copy()
    bad[5, 6] = bad[6, 6] = 4000  # two neighbours of different colours, both listed
    fixed, n = defects.correct_pixels(bad, np.array([[6, 5], [6, 6], [99, 99]]))
    assert n == 2
    np.testing.assert_array_equal(fixed, dn)


@pytest.mark.parametrize("generation", ["ILLUM", "F01"])
def test_listed_hot_pixels_are_corrected(tmp_path, monkeypatch, generation):
    spec = lfsim.camera_spec(generation)
    plan = lfsim.plan_capture(spec, lenslets=(40, 36))
    gt = lfsim.plane_lightfield(*plan.lf_hw, spec.n_views, 0.0, seed=3)
    raw, white = lfsim.render_capture(gt, spec, plan, seed=4)
    rng = np.random.default_rng(1)
    hot = np.stack([rng.integers(8, plan.width - 8, 400), rng.integers(8, plan.height - 8, 400)], 1)
    raw[hot[:, 1], hot[:, 0]] = int(spec.white)
    w = lfsim.write_white_lfp(tmp_path / "w.lfp", spec, plan, white)
    scores = {}
    for listed in (False, True):
        cap = lfsim.write_capture_file(
            tmp_path / f"c{listed}.lfx", spec, plan, raw, hot_pixels=hot if listed else None
        )
        out = tmp_path / f"o{listed}"
        assert _run(monkeypatch, "lf-extract", cap, "--white-left", w, "--out", out) == 0
        left = read_image(out / "left.png")
        c = spec.n_views // 2
        err = left[3:-3, 3:-3] - gt[c, c, 3:-3, 3:-3]
        scores[listed] = 10 * np.log10(1 / np.mean(err.astype(np.float64) ** 2))
        cam = read_json(out / "meta.json")["cameras"]["left"]
        assert cam["defective_pixels_listed"] == (len(np.unique(hot, axis=0)) if listed else 0)
        assert cam["defective_pixels_corrected"] == cam["defective_pixels_listed"]
    assert scores[True] > scores[False] + 1.0, scores
