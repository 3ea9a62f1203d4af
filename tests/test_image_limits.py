"""What an input image may ask for: a pixel limit checked from the header before decoding
(decompression bombs refused at once, ``HDFD_MAX_PIXELS`` raises it), EXIF orientation
honoured as viewers do, sample types outside unsigned 8/16-bit and float refused, and the
size options bounded by the same limit."""

from __future__ import annotations

import struct
import subprocess
import sys
import time
import zlib

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.io import headers


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


def bomb_png(path, width=30000, height=30000, size=1_000_000):
    """A ~1 MB PNG whose header declares width × height RGB pixels (2.5 GiB decoded)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    body = zlib.compress(bytes(size), 1)
    body += bytes(size - len(body)) if len(body) < size else b""
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", body) + _chunk(b"IEND", b"")
    )
    return path


@pytest.fixture
def bomb_triplet(tmp_path):
    folder = tmp_path / "bomb"
    folder.mkdir()
    for name in io.IMAGE_NAMES:
        bomb_png(folder / f"{name}.png")
    return folder


def test_a_decompression_bomb_is_refused_from_its_header_within_a_second(bomb_triplet):
    start = time.perf_counter()
    with pytest.raises(InputError, match=r"30000×30000 px \(900\.0 Mpx\) is above the limit"):
        io.read_triplet(bomb_triplet)
    assert time.perf_counter() - start < 1.0


def test_the_bomb_is_one_line_from_the_cli(bomb_triplet, tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "hdfd_cli", "infer", str(bomb_triplet), "--model", "sgbm"]
        + ["--out", str(tmp_path / "pred")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1
    assert result.stderr.count("\n") == 1 and "HDFD_MAX_PIXELS" in result.stderr


def test_the_pixel_limit_is_overridden_by_its_environment_variable(tmp_path, monkeypatch):
    path = tmp_path / "a.png"
    io.write_png(path, np.zeros((40, 50, 3), np.uint8))
    monkeypatch.setenv("HDFD_MAX_PIXELS", "1999")
    with pytest.raises(InputError, match=r"50×40 px .* limit of 0\.0 Mpx"):
        io.read_image(path)
    monkeypatch.setenv("HDFD_MAX_PIXELS", "2000")
    assert io.read_image(path).shape == (40, 50, 3)
    monkeypatch.setenv("HDFD_MAX_PIXELS", "lots")
    with pytest.raises(InputError, match="HDFD_MAX_PIXELS='lots': expected a positive whole"):
        io.read_image(path)


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".tif", ".webp", ".bmp", ".ppm", ".pgm"])
def test_headers_give_the_size_of_every_format_opencv_writes(tmp_path, suffix):
    grey = suffix == ".pgm"
    pixels = np.zeros((13, 29) if grey else (13, 29, 3), np.uint8)
    path = tmp_path / f"a{suffix}"
    assert cv2.imwrite(str(path), pixels)
    header = headers.read_header(path)
    assert (header.width, header.height, header.orientation) == (29, 13, 1)


def test_a_header_of_a_format_hdfd_does_not_know_is_refused(tmp_path):
    path = tmp_path / "a.png"
    path.write_bytes(b"GIF89a" + bytes(100))
    with pytest.raises(FormatError, match="not a PNG, JPEG, TIFF, WebP, BMP or PNM"):
        io.read_image(path)


@pytest.mark.parametrize("orientation", range(1, 9))
@pytest.mark.parametrize("suffix", [".jpg", ".png", ".webp"])
def test_exif_orientation_is_applied_as_pillow_does(tmp_path, orientation, suffix):
    pil = pytest.importorskip("PIL.Image")
    ops = pytest.importorskip("PIL.ImageOps")
    pixels = np.random.default_rng(orientation).integers(0, 256, (20, 36, 3), dtype=np.uint8)
    exif = pil.Exif()
    exif[0x0112] = orientation
    path = tmp_path / f"portrait{suffix}"
    options = {".jpg": {"quality": 100}, ".webp": {"lossless": True}}.get(suffix, {})
    pil.fromarray(pixels).save(path, exif=exif.tobytes(), **options)
    ours = io.read_png(path)
    upright = np.asarray(ops.exif_transpose(pil.open(path)).convert("RGB"))
    assert ours.shape == upright.shape
    tolerance = 40 if suffix == ".jpg" else 0  # two JPEG decoders
    assert np.abs(ours.astype(int) - upright.astype(int)).max() <= tolerance
    if orientation in (5, 6, 7, 8):
        assert ours.shape[:2] == (36, 20)  # a portrait shot comes back as a portrait


def test_a_rotated_tiff_that_opencv_cannot_decode_is_refused_clearly(tmp_path):
    pil = pytest.importorskip("PIL.Image")
    exif = pil.Exif()
    exif[0x0112] = 6
    path = tmp_path / "left.tif"
    pil.fromarray(np.zeros((8, 12, 3), np.uint8)).save(path, exif=exif.tobytes())
    with pytest.raises(FormatError, match=r"TIFF orientation 6 \(rotated 90° clockwise\)"):
        io.read_image(path)


@pytest.mark.parametrize("dtype", ["int8", "int16", "int32", "uint32"])
def test_tiffs_of_signed_or_32_bit_integers_are_refused(tmp_path, dtype):
    path = tmp_path / f"left-{dtype}.tif"
    assert cv2.imwrite(str(path), np.full((6, 7, 3), 5, dtype))
    with pytest.raises(FormatError, match=f"{dtype} samples are not supported"):
        io.read_image(path)


@pytest.mark.parametrize("channels", [1, 3])
def test_float64_tiffs_are_read_as_float32(tmp_path, channels):
    pixels = np.random.default_rng(0).random((6, 7, channels))
    path = tmp_path / "left.tif"
    assert cv2.imwrite(str(path), pixels)
    image = io.read_image(path)
    rgb = pixels[:, :, ::-1] if channels == 3 else np.repeat(pixels, 3, axis=2)
    assert image.dtype == np.float32 and np.allclose(image, rgb, atol=1e-6)


def test_a_float64_tiff_beyond_float32_is_refused_as_infinite(tmp_path):
    path = tmp_path / "left.tif"
    assert cv2.imwrite(str(path), np.full((4, 4, 3), 1e300))
    with pytest.raises(FormatError, match="NaN or infinite"):
        io.read_image(path)


@pytest.mark.parametrize(
    "args",
    [
        ["models", "--size", "100000x100000"],
        ["models", "--arch", "hybrid", "--size", "4000x2200"],
        ["synth", "--procedural", "--out", "x", "--size", "100000x100000"],
        ["train", ".", "--out", "r", "--patch", "100032x100032"],
    ],
)
def test_size_options_are_bounded(args):
    start = time.perf_counter()
    result = CliRunner().invoke(cli.cli, args)
    assert result.exit_code == 2 and "limit" in result.output, result.output
    assert time.perf_counter() - start < 5.0


def test_the_limit_is_documented_in_the_help():
    from hdfd_cli.limits import DEFAULT_MAX_PIXELS, MAX_PIXELS_ENV

    text = CliRunner().invoke(cli.cli, ["--help"]).output
    assert MAX_PIXELS_ENV in text and f"{DEFAULT_MAX_PIXELS}" in text
