"""Lytro containers, metadata by generation, raw packing; cross-checked against imageio."""

from __future__ import annotations

import hashlib
import json
import struct

import imageio.v2 as iio
import numpy as np
import pytest
from imageio.plugins.lytro import LytroF01RawFormat, LytroIllumRawFormat

from hdfd_cli.errors import FormatError
from hdfd_cli.lightfield import container as lytro
from hdfd_cli.lightfield import sim as lfsim


def _info(generation: str, width: int, height: int, **kw) -> lytro.FrameInfo:
    spec = lfsim.camera_spec(generation)
    plan = lfsim.plan_capture(spec, sensor_wh=(width, height))
    info = lfsim.frame_info(spec, plan)
    return lytro.FrameInfo(**{**info.__dict__, **kw})


def _random_raw(info: lytro.FrameInfo, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 1 << info.raw.bits, (info.raw.height, info.raw.width), dtype=np.uint16)


def _sections(data: bytes) -> list[tuple[bytes, int, str, int]]:
    """(magic, offset, name, length) per section, parsed independently of the reader."""
    out, pos = [], 16
    while pos < len(data):
        magic = data[pos : pos + 8]
        (length,) = struct.unpack(">I", data[pos + 12 : pos + 16])
        name = data[pos + 16 : pos + 96].rstrip(b"\0").decode()
        out.append((magic, pos, name, length))
        pos += 96 + length + (-length % 16)
    assert pos == len(data)
    return out


# ---------------------------------------------------------------------------------- raw bits


def test_unpack_known_bytes():
    assert lytro.unpack_raw(bytes([0x12, 0x34, 0x56]), 2, 1, 12, "big", "x").tolist() == [
        [0x123, 0x456]
    ]
    # RAW10: four MSB bytes, then the 2-bit LSBs of p0..p3 from the low bits up
    packed = bytes([0x80, 0x01, 0xFF, 0x00, 0b11_10_01_00])
    assert lytro.unpack_raw(packed, 4, 1, 10, "little", "x").tolist() == [[512, 5, 1022, 3]]


@pytest.mark.parametrize(("bits", "endian"), [(12, "big"), (10, "little"), (16, "big")])
def test_pack_unpack_round_trip(bits, endian):
    rng = np.random.default_rng(bits)
    img = rng.integers(0, 1 << bits, (6, 8), dtype=np.uint16)
    buf = lytro.pack_raw(img, bits, endian)
    assert len(buf) == 6 * 8 * bits // 8
    np.testing.assert_array_equal(lytro.unpack_raw(buf, 8, 6, bits, endian, "x"), img)


@pytest.mark.parametrize("generation", ["ILLUM", "F01"])
def test_unpack_matches_imageio_bit_layout(monkeypatch, generation):
    """imageio hard-codes the full sensor size: shrink it to cross-check the bit layout fast."""
    import imageio.plugins.lytro as plugin

    h, w = 6, 16
    name = "LYTRO_ILLUM_IMAGE_SIZE" if generation == "ILLUM" else "LYTRO_F01_IMAGE_SIZE"
    monkeypatch.setattr(plugin, name, (h, w))
    bits, endian, fmt = (
        (10, "little", LytroIllumRawFormat)
        if generation == "ILLUM"
        else (12, "big", LytroF01RawFormat)
    )
    img = np.random.default_rng(3).integers(0, 1 << bits, (h, w), dtype=np.uint16)
    buf = lytro.pack_raw(img, bits, endian)
    ref = fmt.rearrange_bits(np.frombuffer(buf, np.uint8).astype(np.uint16))
    np.testing.assert_array_equal(np.rint(ref * ((1 << bits) - 1)).astype(np.uint16), img)
    np.testing.assert_array_equal(lytro.unpack_raw(buf, w, h, bits, endian, "x"), img)


@pytest.mark.slow
def test_unpack_matches_imageio_full_size_illum():
    rng = np.random.default_rng(1)
    illum = rng.integers(0, 1024, (5368, 7728), dtype=np.uint16)
    buf = lytro.pack_raw(illum, 10, "little")
    ref = LytroIllumRawFormat.rearrange_bits(np.frombuffer(buf, np.uint8).astype(np.uint16))
    np.testing.assert_array_equal(np.rint(ref * 1023).astype(np.uint16), illum)
    np.testing.assert_array_equal(lytro.unpack_raw(buf, 7728, 5368, 10, "little", "x"), illum)


# ---------------------------------------------------------------------------------- containers


def test_f01_layout_toc_first_sha1_names_alignment(tmp_path):
    info = _info("F01", 64, 48)
    raw = _random_raw(info)
    data = lytro.encode_f01_lfp(info, raw)
    assert data[:16] == b"\x89LFP\r\n\x1a\n" + b"\0\0\0\1" + b"\0\0\0\0"
    secs = _sections(data)
    assert [s[0][1:4] for s in secs] == [b"LFM", b"LFC", b"LFC", b"LFC"]
    for _magic, off, name, length in secs:
        assert off % 16 == 0
        body = data[off + 96 : off + 96 + length]
        assert name == "sha1-" + hashlib.sha1(body).hexdigest()
    toc = json.loads(data[secs[0][1] + 96 : secs[0][1] + 96 + secs[0][3]])
    frame = toc["picture"]["frameArray"][0]["frame"]
    assert {frame["imageRef"], frame["metadataRef"], frame["privateMetadataRef"]} == {
        s[2] for s in secs[1:]
    }
    path = tmp_path / "a.lfp"
    path.write_bytes(data)
    cap = lytro.read_capture(path)
    np.testing.assert_array_equal(cap.raw, raw)
    assert cap.info == info
    assert "rawDetails" in cap.metadata["image"]  # F01 paths


def test_illum_lfr_has_11_chunks_then_toc_and_flat_metadata(tmp_path):
    info = _info("ILLUM", 96, 64)
    raw = _random_raw(info, 2)
    data = lytro.encode_illum(info, raw, b"\xff\xd8fake-jpeg\xff\xd9")
    secs = _sections(data)
    assert [s[0][1:4] for s in secs] == [b"LFC"] * 11 + [b"LFM"]
    path = tmp_path / "IMG_0001.lfr"
    path.write_bytes(data)
    cap = lytro.read_capture(path)
    np.testing.assert_array_equal(cap.raw, raw)
    assert cap.info == info and cap.info.raw.bayer == "GRBG" and cap.white is None
    assert "pixelPacking" in cap.metadata["image"] and "rawDetails" not in cap.metadata["image"]
    assert cap.info.serial == "B5100000001"


def test_desktop_export_carries_white_image(tmp_path):
    info = _info("ILLUM", 96, 64)
    winfo = lytro.FrameInfo(**{**info.__dict__, "model": "B01", "modulation": True})
    raw, white = _random_raw(info, 3), _random_raw(info, 4)
    data = lytro.encode_illum(info, raw, b"jpeg", white=(winfo, white))
    secs = _sections(data)
    assert secs[0][0][1:4] == b"LFM" and len(secs) == 14
    path = tmp_path / "export.lfp"
    path.write_bytes(data)
    cap = lytro.read_capture(path)
    np.testing.assert_array_equal(cap.white, white)
    assert cap.white_info.model == "B01" and cap.white_info.generation == "ILLUM"


def test_cropped_sizes_and_tolerant_padding(tmp_path):
    info = _info("F01", 40, 22)  # neither 3280 nor 7728
    raw = _random_raw(info, 5)
    data = bytearray(lytro.encode_f01_lfp(info, raw))
    last = _sections(bytes(data))[-1]
    data[last[1] : last[1]] = b"\0" * 7  # extra NULs before the last section
    path = tmp_path / "crop.lfp"
    path.write_bytes(bytes(data))
    np.testing.assert_array_equal(lytro.read_capture(path).raw, raw)


def test_imageio_reads_our_files_f01_full_size_and_illum(tmp_path):
    info = _info("F01", 3280, 3280)
    raw = _random_raw(info, 6)
    path = tmp_path / "full.lfp"
    path.write_bytes(lytro.encode_f01_lfp(info, raw, toc_pad_to=11))
    img = iio.imread(path, format="lytro-lfp")
    np.testing.assert_array_equal(np.rint(np.asarray(img) * 4095).astype(np.uint16), raw)
    ours = lytro.read_capture(path)
    assert img.meta["metadata"] == ours.metadata
    assert dict(img.meta["privateMetadata"]) == ours.private
    info = _info("ILLUM", 120, 80)
    path = tmp_path / "small.lfr"
    lfsim.write_capture_file(
        path,
        lfsim.camera_spec("ILLUM"),
        lfsim.plan_capture(lfsim.camera_spec("ILLUM"), sensor_wh=(120, 80)),
        _random_raw(info, 7),
    )
    meta = iio.imread(path, format="lytro-lfr", meta_only=True).meta
    ours = lytro.read_capture(path)
    assert meta["metadata"] == ours.metadata and dict(meta["privateMetadata"]) == ours.private
    assert meta["thumbnail"]["image"].shape[:2] == (96, 128)


def test_calibration_archive_volumes_and_white_txt(tmp_path):
    info = lytro.FrameInfo(
        **{**_info("ILLUM", 32, 16).__dict__, "model": "B01", "modulation": True}
    )
    white = _random_raw(info, 8)
    files = {
        "MOD_0000.RAW": lytro.pack_raw(white, 10, "little"),
        "MOD_0000.TXT": lytro.white_txt_json(info),
        "MOD_0001.TXT": lytro.white_txt_json(info),
    }
    lfsim.write_calibration_archive(tmp_path, files, volumes=2)
    got = lytro.read_calibration_archive(tmp_path / "data.C.0")
    assert got == files
    winfo, dn = lytro.read_white_pair(got["MOD_0000.RAW"], got["MOD_0000.TXT"], "w")
    np.testing.assert_array_equal(dn, white)
    assert winfo.raw == info.raw and winfo.model == "B01"  # F01-style paths, Illum generation


# ---------------------------------------------------------------------------------- bad input


def _write(tmp_path, data: bytes, name="bad.lfp"):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def _good(info=None) -> bytes:
    info = info or _info("F01", 16, 8)
    return lytro.encode_f01_lfp(info, _random_raw(info))


def _expect(path, *words):
    with pytest.raises(FormatError) as err:
        lytro.read_capture(path)
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg
    for w in words:
        assert w in msg, msg


def test_not_an_lfp(tmp_path):
    _expect(_write(tmp_path, b"\x89PNG\r\n\x1a\n" + b"\0" * 40), "not a Lytro")


def test_truncated_section(tmp_path):
    _expect(_write(tmp_path, _good()[:-20]), "truncated")


def test_sha1_mismatch(tmp_path):
    data = bytearray(_good())
    data[-40] ^= 0xFF  # inside the last chunk's data (private metadata JSON)
    _expect(_write(tmp_path, bytes(data)), "sha1 mismatch")


def _rebuild(info, raw, edit_meta=None, edit_toc=None, raw_bytes=None) -> bytes:
    raw_b, meta_b, priv_b = lytro.capture_chunks(info, raw)
    if raw_bytes is not None:
        raw_b = raw_bytes
    if edit_meta:
        meta = json.loads(meta_b)
        edit_meta(meta)
        meta_b = lytro.json_bytes(meta)
    toc = {
        "picture": {
            "frameArray": [
                {
                    "frame": {
                        "metadataRef": lytro.sha1_ref(meta_b),
                        "privateMetadataRef": lytro.sha1_ref(priv_b),
                        "imageRef": lytro.sha1_ref(raw_b),
                    }
                }
            ]
        }
    }
    if edit_toc:
        edit_toc(toc)
    return lytro.encode_container(toc, [raw_b, meta_b, priv_b], toc_first=True)


def test_toc_points_at_missing_chunk(tmp_path):
    info = _info("F01", 16, 8)

    def drop(toc):
        toc["picture"]["frameArray"][0]["frame"]["imageRef"] = "sha1-" + "0" * 40

    _expect(
        _write(tmp_path, _rebuild(info, _random_raw(info), edit_toc=drop)),
        "imageRef",
        "not in the file",
    )


def test_metadata_missing_required_field(tmp_path):
    info = _info("ILLUM", 16, 8)

    def drop(meta):
        del meta["image"]["pixelPacking"]["bitsPerPixel"]

    _expect(
        _write(tmp_path, _rebuild(info, _random_raw(info), edit_meta=drop)),
        "image.pixelPacking.bitsPerPixel",
    )


def test_unknown_camera_model(tmp_path):
    info = _info("F01", 16, 8)

    def rename(meta):
        meta["camera"]["model"] = "G02"

    _expect(
        _write(tmp_path, _rebuild(info, _random_raw(info), edit_meta=rename)),
        "unknown camera model",
        "G02",
    )


def test_raw_size_disagrees_with_metadata(tmp_path):
    info = _info("F01", 16, 8)
    short = lytro.pack_raw(_random_raw(info)[:6], 12, "big")
    _expect(_write(tmp_path, _rebuild(info, _random_raw(info), raw_bytes=short)), "16x8", "bytes")


def test_archive_is_not_a_picture(tmp_path):
    data = lytro.encode_calibration_archive({"a.txt": b"x"})
    _expect(_write(tmp_path, data, "data.C.0"), "calibration archive")


# ---------------------------------------------------------------------------------- real metadata

# Field values of a real Illum capture (IMG_0813, firmware 1.1.1), abridged; the values are the
# ones published as ground truth of imageio's Lytro tests.
REAL_ILLUM_META = {
    "generator": "lightning",
    "camera": {"make": "Lytro, Inc.", "model": "ILLUM", "firmware": "1.1.1 (23)"},
    "image": {
        "width": 7728,
        "height": 5368,
        "orientation": 1,
        "iso": 80,
        "pixelPacking": {"bitsPerPixel": 10, "endianness": "little"},
        "pixelFormat": {
            "white": {"gr": 1023, "r": 1023, "b": 1023, "gb": 1023},
            "black": {"gr": 64, "r": 64, "b": 64, "gb": 64},
            "rightShift": 0,
        },
        "originOnSensor": {"x": 0, "y": 0},
        "mosaic": {"tile": "r,gr:gb,b", "upperLeftPixel": "gr"},
        "color": {
            "whiteBalanceGain": {
                "gr": 1.0,
                "r": 1.378859281539917,
                "b": 1.1484659910202026,
                "gb": 1.0,
            },
            "ccm": [
                2.2271547317504883,
                -1.055293321609497,
                -0.1718614399433136,
                -0.4269128441810608,
                1.7458617687225342,
                -0.3189488351345062,
                -0.20497213304042816,
                -0.7469924688339233,
                1.9519646167755127,
            ],
        },
    },
    "devices": {
        "sensor": {
            "pixelPitch": 1.4e-06,
            "pixelWidth": 7728,
            "pixelHeight": 5368,
            "bitsPerPixel": 10,
            "baseIso": 80,
        },
        "mla": {
            "config": "com.lytro.mla.3",
            "rotation": -0.0005426123971119523,
            "tiling": "hexUniformRowMajor",
            "scaleFactor": {"x": 1.0, "y": 1.0003429651260376},
            "lensPitch": 2e-05,
            "sensorOffset": {"x": 8.421777725219726e-06, "y": -9.545820355415345e-07, "z": 3.7e-05},
        },
        "lens": {
            "fNumber": 2.199776378914589,
            "exitPupilOffset": {"z": 0.09728562164306641},
            "zoomStep": -297,
            "focusStep": 309,
            "focalLength": 0.024199465511189833,
        },
    },
}
REAL_ILLUM_PRIVATE = {
    "devices": {"sensor": {"serialNumber": "0C220593"}},
    "camera": {"serialNumber": "B5143909630"},
}


def test_real_illum_metadata_parses_and_gives_the_paper_view_size():
    from hdfd_cli.lightfield import decode as lf

    info = lytro.parse_frame_info(REAL_ILLUM_META, REAL_ILLUM_PRIVATE, "IMG_0813.LFR")
    assert info.generation == "ILLUM" and info.raw.bayer == "GRBG"
    assert (info.raw.width, info.raw.height, info.raw.bits) == (7728, 5368, 10)
    assert info.raw.black["gr"] == 64 and info.serial == "B5143909630"
    assert info.sensor_serial == "0C220593" and info.zoom_step == -297
    assert info.color.wb_gains[0] == pytest.approx(1.3789, abs=1e-4)
    grid = lf.frame_grid(lf.grid_from_metadata(info.mla, 7728, 5368), 7728, 5368)
    assert grid.pitch_px == pytest.approx(14.2912, abs=1e-3)  # 20 µm / 1.4 µm, pupil-projected
    assert grid.row_spacing_px == pytest.approx(14.2912 * 1.000343 * 3**0.5 / 2, abs=1e-3)
    h, w = grid.out_size_hw
    # the paper's Illum views: 625×433 (LFToolbox keeps the lenslets the sensor edge cuts; we
    # keep only whole disks: 2–3 fewer lenslets per row)
    assert abs(h - 433) <= 2 and abs(w - 625) <= 6
    assert grid.coverage >= 0.99
    # round trip through our writer keeps every parsed field
    meta, private = lytro.build_frame_metadata(info)
    assert lytro.parse_frame_info(meta, private, "x") == info
