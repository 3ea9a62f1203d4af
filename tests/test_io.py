"""Tests of hdfd_cli.io: PFM, PNG, disparity PNG, previews, atomic writes, triplets."""

from __future__ import annotations

import logging
import struct

import cv2
import numpy as np
import pytest

from hdfd_cli import io
from hdfd_cli.errors import FormatError, InputError

RNG = np.random.default_rng(1234)


def _pfm_bytes(
    magic: bytes, values: np.ndarray, little: bool, header_sep=b"\n", dims_tail=b"", scale=None
) -> bytes:
    """Hand-made PFM: rows bottom-to-top, explicit endianness."""
    h, w = values.shape[:2]
    if scale is None:
        scale = b"-1.0" if little else b"1.0"
    header = magic + header_sep + b"%d %d" % (w, h) + dims_tail + header_sep + scale + header_sep
    fmt = "<f4" if little else ">f4"
    return header + np.ascontiguousarray(values[::-1], dtype=fmt).tobytes()


# ----------------------------------------------------------------------------- PFM


def test_pfm_hand_made_little_endian_pins_row_order(tmp_path):
    # 2 rows x 3 columns; on disk the *bottom* row comes first.
    path = tmp_path / "a.pfm"
    header = b"Pf\n3 2\n-1.0\n"
    bottom = struct.pack("<3f", 4.0, 5.0, 6.0)
    top = struct.pack("<3f", 1.0, 2.0, 3.0)
    path.write_bytes(header + bottom + top)
    np.testing.assert_array_equal(io.read_pfm(path), [[1, 2, 3], [4, 5, 6]])


def test_pfm_hand_made_big_endian_colour(tmp_path):
    path = tmp_path / "c.pfm"
    header = b"PF\n2 1\n1.0\n"
    path.write_bytes(header + struct.pack(">6f", 0.5, 1.5, 2.5, 3.5, 4.5, 5.5))
    out = io.read_pfm(path)
    assert out.shape == (1, 2, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out[0, 1], [3.5, 4.5, 5.5])


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("colour", [True, False])
def test_pfm_both_endiannesses_and_channels(tmp_path, little, colour):
    values = RNG.normal(size=(5, 7, 3) if colour else (5, 7)).astype(np.float32)
    path = tmp_path / "x.pfm"
    path.write_bytes(_pfm_bytes(b"PF" if colour else b"Pf", values, little))
    np.testing.assert_array_equal(io.read_pfm(path), values)


def test_pfm_flyingthings_header_quirks_and_crlf(tmp_path):
    values = RNG.uniform(0, 90, size=(4, 6)).astype(np.float32)
    ft3d = tmp_path / "ft3d.pfm"  # FlyingThings3D: 'Pf \n960 540 \n-1.0\n'
    header = b"Pf \n6 4 \n-1.0\n"
    ft3d.write_bytes(header + np.ascontiguousarray(values[::-1], dtype="<f4").tobytes())
    np.testing.assert_array_equal(io.read_pfm(ft3d), values)
    crlf = tmp_path / "crlf.pfm"
    crlf.write_bytes(_pfm_bytes(b"Pf", values, True, header_sep=b"\r\n"))
    np.testing.assert_array_equal(io.read_pfm(crlf), values)


@pytest.mark.parametrize("colour", [True, False])
def test_pfm_round_trip_against_opencv(tmp_path, colour):
    values = RNG.normal(size=(9, 11, 3) if colour else (9, 11)).astype(np.float32)
    ours = io.write_pfm(tmp_path / "ours.pfm", values)
    theirs_rgb = cv2.imread(str(ours), cv2.IMREAD_UNCHANGED)
    # OpenCV returns colour PFM in BGR order.
    expected = values[:, :, ::-1] if colour else values
    np.testing.assert_array_equal(theirs_rgb, expected)
    cv_path = tmp_path / "cv.pfm"
    assert cv2.imwrite(str(cv_path), expected)
    np.testing.assert_array_equal(io.read_pfm(cv_path), values)


@pytest.mark.parametrize(
    "content, message",
    [
        (b"P6\n3 2\n255\n" + bytes(18), "not a PFM"),
        (b"Pf\n3 x\n-1.0\n" + bytes(24), "bad PFM dimensions"),
        (b"Pf\n0 2\n-1.0\n", "bad PFM dimensions"),
        (b"Pf\n3 2\n0.0\n" + bytes(24), "non-zero"),
        (b"Pf\n3 2\nabc\n" + bytes(24), "bad PFM scale"),
        (b"Pf\n3 2\n-1.0\n" + bytes(20), "truncated"),
        (b"Pf\n3 2\n-1.0\n" + bytes(24) + b"junk", "unexpected bytes"),
    ],
)
def test_pfm_bad_input_names_file(tmp_path, content, message):
    path = tmp_path / "bad.pfm"
    path.write_bytes(content)
    with pytest.raises(FormatError, match=message) as info:
        io.read_pfm(path)
    assert str(path) in str(info.value)


def test_pfm_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        io.read_pfm(tmp_path / "absent.pfm")


def test_write_pfm_refuses_integers(tmp_path):
    with pytest.raises(TypeError):
        io.write_pfm(tmp_path / "i.pfm", np.zeros((2, 2), np.uint8))
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- PNG


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("channels", [0, 3, 4])
def test_png_round_trip_against_opencv(tmp_path, dtype, channels):
    top = np.iinfo(dtype).max
    shape = (6, 5) if channels == 0 else (6, 5, channels)
    pixels = RNG.integers(0, top, size=shape, endpoint=True).astype(dtype)
    path = io.write_png(tmp_path / "p.png", pixels)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == dtype
    if channels == 3:
        raw = raw[:, :, ::-1]
    elif channels == 4:
        raw = raw[:, :, [2, 1, 0, 3]]
    np.testing.assert_array_equal(raw, pixels)
    np.testing.assert_array_equal(io.read_png(path), pixels)


def test_png16_read_is_never_downconverted(tmp_path):
    pixels = np.full((3, 3, 3), 40000, np.uint16)
    cv2.imwrite(str(tmp_path / "sixteen.png"), pixels)
    image = io.read_image(tmp_path / "sixteen.png")
    np.testing.assert_allclose(image, 40000 / 65535, rtol=1e-6)


def test_write_png_refuses_float(tmp_path):
    with pytest.raises(TypeError, match="float"):
        io.write_png(tmp_path / "f.png", np.zeros((2, 2), np.float32))
    assert not list(tmp_path.iterdir())


def test_write_image_quantises_on_purpose(tmp_path):
    rgb = RNG.uniform(size=(4, 4, 3)).astype(np.float32)
    io.write_image(tmp_path / "a.png", rgb, bits=16)
    np.testing.assert_allclose(io.read_image(tmp_path / "a.png"), rgb, atol=0.5 / 65535 + 1e-7)
    io.write_image(tmp_path / "b.png", rgb, bits=8)
    assert io.read_png(tmp_path / "b.png").dtype == np.uint8


def test_read_image_grey_becomes_three_channels(tmp_path):
    cv2.imwrite(str(tmp_path / "g.png"), np.full((2, 3), 255, np.uint8))
    image = io.read_image(tmp_path / "g.png")
    assert image.shape == (2, 3, 3) and image.dtype == np.float32 and image.min() == 1.0


def test_read_png_corrupt_file(tmp_path):
    path = tmp_path / "broken.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(FormatError, match="damaged image header") as info:
        io.read_png(path)
    assert str(path) in str(info.value)


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(cv2, "imwrite", lambda *a, **k: False)
    with pytest.raises(FormatError, match="could not write"):
        io.write_png(tmp_path / "x.png", np.zeros((2, 2), np.uint8))
    assert not list(tmp_path.iterdir())


def test_atomic_path_removes_temp_on_error(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError), io.atomic_path(target) as tmp:
        assert tmp.suffix == ".json" and tmp.parent == tmp_path
        tmp.write_text("half")
        raise RuntimeError("boom")
    assert not list(tmp_path.iterdir())


# ----------------------------------------------------------------------------- disparity


def test_disparity_png_kitti_convention(tmp_path):
    d = np.array([[0.0, 1.5, np.nan], [np.inf, 100.25, 1e-4]], np.float32)
    path = io.write_disparity_png(tmp_path / "d.png", d)
    coded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert coded.dtype == np.uint16
    np.testing.assert_array_equal(coded, [[0, 384, 0], [0, 25664, 1]])
    back = io.read_disparity_png(path)
    assert np.isnan(back[0, 0]) and np.isnan(back[0, 2]) and np.isnan(back[1, 0])
    assert back[0, 1] == 1.5 and back[1, 1] == 100.25


def test_disparity_png_float32_and_float64_code_alike(tmp_path):
    # float32 maps are coded in float32 (exact: × 256 is a power of two); same PNG as float64
    d = RNG.uniform(0, 300, size=(64, 80)).astype(np.float32)
    d[0, :8] = [np.nan, np.inf, -np.inf, -1.0, 0.0, 1e-4, 255.998, 3e38]
    d[1, :4] = [0.5 / 256, 1.5 / 256, 2.5 / 256, 65535 / 256]  # rounding ties
    a = cv2.imread(str(io.write_disparity_png(tmp_path / "a.png", d)), cv2.IMREAD_UNCHANGED)
    b = cv2.imread(
        str(io.write_disparity_png(tmp_path / "b.png", d.astype(np.float64))), cv2.IMREAD_UNCHANGED
    )
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[0, :8], [0, 0, 0, 0, 0, 1, 65535, 65535])
    np.testing.assert_array_equal(a[1, :4], [1, 2, 2, 65535])  # 0.5 → 0 → kept valid as 1


def test_to_float_rgb_values_are_exact_quotients():
    for dtype, top in ((np.uint8, 255), (np.uint16, 65535)):
        every = np.arange(top + 1, dtype=dtype)
        pixels = np.stack([every, every[::-1], every], axis=-1)[None]  # (1, N, 3)
        out = io.to_float_rgb(pixels)
        assert out.dtype == np.float32 and out.flags.c_contiguous
        np.testing.assert_array_equal(out, pixels.astype(np.float32) / np.float32(top))
        assert out[0, 0, 0] == 0.0 and out[0, -1, 0] == 1.0


@pytest.mark.parametrize("dtype,channels", [(np.uint16, 1), (np.uint8, 3)])
def test_uncompressed_png_is_lossless_and_raw_sized(tmp_path, dtype, channels):
    ramp = np.linspace(0, np.iinfo(dtype).max, 200 * 120).reshape(120, 200)
    image = np.stack([ramp] * channels, axis=-1).squeeze().astype(dtype)
    small = io.write_png(tmp_path / "small.png", image)
    stored = io.write_png(tmp_path / "stored.png", image, compress=False)
    np.testing.assert_array_equal(io.read_png(stored), io.read_png(small))
    np.testing.assert_array_equal(io.read_png(stored), image)
    assert stored.stat().st_size >= image.nbytes > 4 * small.stat().st_size
    assert not list(tmp_path.glob(".*"))


def test_disparity_png_rejects_8bit(tmp_path):
    cv2.imwrite(str(tmp_path / "e.png"), np.zeros((2, 2), np.uint8))
    with pytest.raises(FormatError, match="16-bit"):
        io.read_disparity_png(tmp_path / "e.png")


def test_disparity_preview_range_and_invalid():
    d = np.array([[0.0, 10.0], [20.0, np.nan]], np.float32)
    auto = io.disparity_preview(d)
    assert auto.shape == (2, 2, 3) and auto.dtype == np.uint8
    assert (auto[1, 1] == 0).all() and not (auto[0, 0] == auto[1, 0]).all()
    fixed = io.disparity_preview(d, value_range=(0.0, 40.0))
    # With a wider range, 20 px maps to the middle of the colour map, not its top.
    assert not (fixed[1, 0] == auto[1, 0]).all()
    np.testing.assert_array_equal(fixed[0, 0], auto[0, 0])


# ----------------------------------------------------------------------------- triplets


def _triplet(h=8, w=10, with_gt=True):
    images = {n: RNG.uniform(size=(h, w, 3)).astype(np.float32) for n in io.IMAGE_NAMES}
    gt = RNG.uniform(1, 30, size=(h, w)).astype(np.float32) if with_gt else None
    return io.Triplet(disparity=gt, meta={"source": "test", "seed": 1}, **images)


def test_triplet_round_trip(tmp_path):
    t = _triplet()
    io.write_triplet(tmp_path / "t", t)
    names = sorted(p.name for p in (tmp_path / "t").iterdir())
    assert names == ["defocus.png", "disparity.pfm", "left.png", "meta.json", "right.png"]
    back = io.read_triplet(tmp_path / "t", need_disparity=True)
    for name in io.IMAGE_NAMES:
        np.testing.assert_allclose(back.image(name), t.image(name), atol=1e-4)
    np.testing.assert_array_equal(back.disparity, t.disparity)
    assert back.meta == t.meta and back.size_hw == (8, 10)


def test_triplet_missing_image(tmp_path):
    io.write_triplet(tmp_path / "t", _triplet())
    (tmp_path / "t" / "right.png").unlink()
    with pytest.raises(InputError, match="missing right image"):
        io.read_triplet(tmp_path / "t")
    # The stereo-free subset still reads.
    assert io.read_triplet(tmp_path / "t", images=("defocus", "left")).right is None


def test_triplet_size_mismatch(tmp_path):
    io.write_triplet(tmp_path / "t", _triplet())
    io.write_image(tmp_path / "t" / "defocus.png", np.zeros((8, 9, 3), np.float32))
    with pytest.raises(InputError, match="differ in size"):
        io.read_triplet(tmp_path / "t")


def test_triplet_disparity_checks(tmp_path):
    io.write_triplet(tmp_path / "t", _triplet(with_gt=False))
    with pytest.raises(InputError, match="missing ground truth"):
        io.read_triplet(tmp_path / "t", need_disparity=True)
    io.write_pfm(tmp_path / "t" / "disparity.pfm", np.full((8, 10), np.inf, np.float32))
    with pytest.raises(InputError, match="no valid"):
        io.read_triplet(tmp_path / "t")
    io.write_pfm(tmp_path / "t" / "disparity.pfm", np.full((8, 10), -3.0, np.float32))
    with pytest.raises(InputError, match="negative"):
        io.read_triplet(tmp_path / "t")
    masked = np.full((8, 10), 5.0, np.float32)
    masked[0, :3] = np.inf  # Middlebury-style invalid pixels are kept, for masking later
    io.write_pfm(tmp_path / "t" / "disparity.pfm", masked)
    assert np.isinf(io.read_triplet(tmp_path / "t").disparity[0, 0])


def test_triplet_ground_truth_skipped_when_not_wanted(tmp_path):
    io.write_triplet(tmp_path / "t", _triplet())
    io.write_pfm(tmp_path / "t" / "disparity.pfm", np.full((8, 10), -3.0, np.float32))
    skipped = io.read_triplet(tmp_path / "t", read_disparity=False)  # not read, not checked
    assert skipped.disparity is None and skipped.left.shape == (8, 10, 3)
    with pytest.raises(InputError, match="negative"):  # needing it overrides
        io.read_triplet(tmp_path / "t", need_disparity=True, read_disparity=False)


def test_png_size_reads_the_header_only(tmp_path):
    io.write_png(tmp_path / "a.png", np.zeros((7, 13, 3), np.uint16))
    assert io.png_size(tmp_path / "a.png") == (13, 7)  # (width, height)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 4)  # truncated
    assert io.png_size(tmp_path / "bad.png") is None
    cv2.imwrite(str(tmp_path / "a.tif"), np.zeros((5, 4), np.uint8))
    assert io.png_size(tmp_path / "a.tif") is None


def test_triplet_takes_a_ground_truth_already_read(tmp_path):
    io.write_triplet(tmp_path / "t", _triplet())
    gt = io.read_ground_truth(tmp_path / "t")
    given = io.read_triplet(tmp_path / "t", need_disparity=True, ground_truth_px=gt)
    assert given.disparity is gt
    with pytest.raises(InputError, match="differ in size"):
        io.read_triplet(tmp_path / "t", ground_truth_px=np.ones((3, 3), np.float32))


def test_triplet_accepts_other_raster_formats(tmp_path):
    folder = tmp_path / "capture"
    folder.mkdir()
    for name in io.IMAGE_NAMES:
        cv2.imwrite(str(folder / f"{name}.jpg"), np.full((4, 6, 3), 128, np.uint8))
    t = io.read_triplet(folder)
    assert t.left.shape == (4, 6, 3) and t.meta == {}
    cv2.imwrite(str(folder / "left.png"), np.zeros((4, 6, 3), np.uint8))
    with pytest.raises(InputError, match="ambiguous left"):
        io.read_triplet(folder)


def test_find_triplets_layouts(tmp_path):
    for split, n in (("train", 2), ("test", 3)):
        for i in range(n):
            io.write_triplet(tmp_path / "ds" / split / f"{i:04d}", _triplet(4, 4, False))
    assert len(io.find_triplets([tmp_path / "ds"])) == 5
    test = io.find_triplets([tmp_path / "ds"], split="test")
    assert [p.name for p in test] == ["0000", "0001", "0002"]
    single = io.find_triplets([tmp_path / "ds" / "train" / "0001"])
    assert single == [tmp_path / "ds" / "train" / "0001"]
    parent = io.find_triplets([tmp_path / "ds" / "train", tmp_path / "ds" / "train" / "0000"])
    assert len(parent) == 2
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no triplet found"):
        io.find_triplets([tmp_path / "empty"])
    with pytest.raises(InputError, match="no such"):
        io.find_triplets([tmp_path / "nope"])


def test_json_round_trip_and_errors(tmp_path):
    io.write_json(tmp_path / "m.json", {"b": 1, "a": [1.5, None]})
    assert (tmp_path / "m.json").read_text().startswith('{\n  "a"')
    assert io.read_json(tmp_path / "m.json") == {"a": [1.5, None], "b": 1}
    with pytest.raises(ValueError):
        io.write_json(tmp_path / "n.json", {"x": float("nan")})
    assert not (tmp_path / "n.json").exists()
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(FormatError, match="not valid JSON"):
        io.read_json(tmp_path / "bad.json")


def test_read_raw_rejects_non_raw(tmp_path):
    path = tmp_path / "photo.nef"
    path.write_bytes(b"this is not a raw file at all")
    with pytest.raises(FormatError, match="RAW") as info:
        io.read_image(path)
    assert str(path) in str(info.value)


def test_unknown_image_suffix(tmp_path):
    (tmp_path / "x.xyz").write_bytes(b"")
    with pytest.raises(InputError, match="unsupported image type"):
        io.read_image(tmp_path / "x.xyz")


def test_raw_is_developed_linear_with_the_camera_white_balance(tmp_path):
    from dng import bayer, write_dng

    dim = io.read_raw(write_dng(tmp_path / "a.dng", bayer((500, 1000, 700))))
    bright = io.read_raw(write_dng(tmp_path / "b.dng", bayer((1000, 2000, 1400))))
    assert dim.shape == (64, 96, 3) and dim.dtype == np.float32
    centre = (slice(16, 48), slice(16, 80))
    # As-shot neutral (0.5, 1, 0.7) makes these counts grey; no gamma: twice the light, twice
    # the value (2000 of 4095 counts -> 0.488).
    np.testing.assert_allclose(bright[centre], 2000 / 4095, atol=2e-3)
    np.testing.assert_allclose(bright[centre], 2 * dim[centre], atol=2e-3)


def test_raw_triplet_shares_one_white_balance(tmp_path):
    from dng import bayer, write_dng

    folder = tmp_path / "t"
    folder.mkdir()
    counts = bayer((1000, 2000, 1400))
    write_dng(folder / "left.dng", counts, as_shot_neutral=(0.5, 1.0, 0.7))
    write_dng(folder / "right.dng", counts, as_shot_neutral=(0.8, 1.0, 0.4))
    write_dng(folder / "defocus.dng", counts, as_shot_neutral=(0.5, 1.0, 0.7))
    alone = io.read_raw(folder / "right.dng")
    triplet = io.read_triplet(folder)
    np.testing.assert_array_equal(triplet.right, triplet.left)
    np.testing.assert_array_equal(triplet.defocus, triplet.left)
    assert np.abs(alone - triplet.right).max() > 0.05  # its own as-shot balance differs


def test_mixed_bit_depth_stereo_pair_is_reported(tmp_path, caplog):
    caplog.set_level(logging.WARNING)  # another test may have run the CLI with -q
    rgb = np.random.default_rng(0).random((16, 16, 3), dtype=np.float32)
    folder = tmp_path / "t"
    io.write_triplet(folder, io.Triplet(left=rgb, right=rgb, defocus=rgb, meta={}), bits=16)
    io.read_triplet(folder)
    assert "bit depth" not in caplog.text
    io.write_image(folder / "right.png", rgb, bits=8)
    io.read_triplet(folder)
    assert "stereo pair differs in bit depth (left.png 16-bit, right.png 8-bit)" in caplog.text
