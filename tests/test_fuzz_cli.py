"""The command line under hypothesis: every option of every command, every input format and
every JSON file hdfd reads, through `hdfd_cli.cli.app.main` as a user runs it.

The options are found by introspecting the Click group (each parameter's type and range),
so an option added later is fuzzed without editing this file. A value is drawn for its type:
floats (NaN, ±inf, 0, -0, negatives, 1e308, denormals, the range's edges and just past them,
junk text), integers (0, -1, 2**63, 10**30, edges, "3.5", junk), choices (each, and junk),
paths (files, folders, missing, odd names), and for the free-text options their own syntax
(WxH, LOW:HIGH, i/n, NAME=VALUE, checkpoint names) broken in the ways users break it.

Two layers:

* **parse** (``test_fuzz_options``): every option of every command, any value, several at
  once; the library's entry points are replaced by a stub that raises an `HdfdError`
  ("reached the library"), so everything between argv and the library runs (Click types,
  callbacks, the config dataclasses' checks, the optics, range and size parsers) at
  thousands of cases a minute.
* **run** (``test_fuzz_<command>_runs``): real runs on tiny inputs drawn per case: triplets
  whose images are PNG 8/16-bit, JPEG with EXIF orientation, WebP, BMP, PPM, TIFF float32/
  float64/int16, DNG RAW, a decompression bomb or damaged bytes, with any meta.json (camera
  values included), disparity.pfm (NaN, 1e30, negative) and manifest.json; checkpoints
  (tiny, damaged); calibration files (JSON of any shape, OpenCV YAML); a run folder to
  resume with a damaged config.json. Options that only size the work (``train --steps``,
  ``synth --train``, ``--size``) are drawn small here (their huge values go through the
  parse layer, where nothing runs), ``--debug`` is left out (it shows tracebacks on
  purpose), ``--workers`` stays at 1-2 threads.

Asserted for every case: no traceback, exit status 0, 1 or 2 only (never 70 for an internal
error, never a signal), on a non-zero exit exactly one error line (``hdfd: error: ...`` for
1, Click's ``Error: ...`` for 2; ``--keep-going`` names each failed triplet above it), no
temporary file or lock left behind, and no NaN or infinite value in any map written.

Bounded: about two minutes on a shared 2-core machine (``CASES`` scales it); derandomized,
so a failure reproduces.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

import click
import cv2
import numpy as np
import pytest
from fakes import make_triplet
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import HdfdError

pytestmark = [pytest.mark.fuzz, pytest.mark.usefixtures("one_torch_thread")]

CASES = int(os.environ.get("HDFD_FUZZ_CLI_CASES", "1"))
"""Scale of the run (1: about two minutes); e.g. HDFD_FUZZ_CLI_CASES=10 for a long hunt."""


def fuzz_settings(examples: int):
    return settings(
        max_examples=examples * CASES,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )


COMMANDS: dict[str, click.Command] = dict(sorted(cli.cli.commands.items()))
LEFT_OUT = {"debug", "help", "version"}
"""Group and command flags not fuzzed: --debug shows tracebacks by design; --help and
--version print and exit 0."""


# ----------------------------------------------------------------------------- running


class Reached(HdfdError):
    """The parse layer's stub: the command got as far as calling the library."""


@contextlib.contextmanager
def _library_stubbed():
    """Replace every library entry point the commands call by `Reached`."""

    def reached(*args, **kwargs):
        raise Reached("reached the library")

    targets = [
        "hdfd_cli.synth.datasets.synthesize",
        "hdfd_cli.synth.datasets.synthesize_image",
        "hdfd_cli.lightfield.extract.extract",
        "hdfd_cli.steps.rectify.rectify_triplet",
        "hdfd_cli.steps.infer.infer",
        "hdfd_cli.steps.evaluate.evaluate",
        "hdfd_cli.steps.train.train",
        "hdfd_cli.models.summary.summarize_models",
        "hdfd_cli.methods.model.resolve_model",
    ]
    with contextlib.ExitStack() as stack:
        for target in targets:
            stack.enter_context(mock.patch(target, reached))
        yield


def invoke(args: list[str], capfd) -> tuple[int, str]:
    """Run ``hdfd -q ARGS`` in this process as the console script does; (status, stderr)."""
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    capfd.readouterr()
    code: int = 0
    start = time.perf_counter()
    with mock.patch.object(sys, "argv", ["hdfd", "-q", *args]):
        try:
            cli.main()
        except SystemExit as exit_:
            code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
        finally:  # the CLI configures the root logger; leave it as the other tests expect
            root.handlers[:], root.level = saved[0], saved[1]
            logging.captureWarnings(False)
    err = capfd.readouterr().err
    if os.environ.get("HDFD_FUZZ_CLI_LOG"):  # a record per case, to see what the runs reach
        with open(os.environ["HDFD_FUZZ_CLI_LOG"], "a", encoding="utf-8") as fh:
            last = (err.strip().splitlines() or [""])[-1][:160]
            took = time.perf_counter() - start
            fh.write(f"{args[0]}\t{code}\t{took:.2f}\t{' '.join(args[1:])[:300]}\t{last}\n")
    return code, err


def check_outcome(
    args: list[str], code: int, err: str, written: list[Path] = (), root: Path | None = None
) -> None:
    """The contract of every case (module doc): ``written`` are the folders the command
    writes maps to, ``root`` the case's folder (no temporary or lock left anywhere in it)."""
    shown = f"hdfd {' '.join(args)}\n{err}"
    assert "Traceback" not in err, shown
    assert code in (0, 1, 2), shown
    lines = [line for line in err.splitlines() if line.strip()]
    if code == 1:
        assert lines and lines[-1].startswith("hdfd: error: "), shown
        if "--keep-going" not in args:
            assert len(lines) == 1, shown
        else:
            assert all(line.startswith("hdfd: ") for line in lines), shown
    elif code == 2:
        assert sum(line.startswith("Error: ") for line in lines) == 1, shown
        assert lines[-1].startswith("Error: ") or lines[-2].startswith("Error: "), shown
    else:
        assert not any("error" in line.lower() for line in lines), shown
    for folder in [*written, *([root] if root is not None else [])]:
        if folder.exists():
            left = [p for p in folder.rglob("*") if "hdfd-tmp-" in p.name or p.suffix == ".lock"]
            assert not left, (shown, left)
    for folder in written:
        for path in folder.rglob("*.pfm") if folder.exists() else ():
            values = io.read_pfm(path)
            assert np.isfinite(values).all(), (shown, path)


@pytest.fixture
def scratch():
    """A fresh folder per hypothesis case (the function-scoped tmp_path is shared by all)."""

    @contextlib.contextmanager
    def make():
        folder = Path(tempfile.mkdtemp(prefix="hdfd-fuzz-cli-"))
        try:
            yield folder
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    return make


# ----------------------------------------------------------------------------- values


JUNK = st.one_of(
    st.sampled_from(["", " ", "-", "--", "x", "1,5", "0x10", "½", "١٢", "none", "null", "%s"]),
    st.text(
        alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
        max_size=12,
    ),
)
"""Text a user (or an attacker) types where a value goes; no NUL (argv cannot hold one)."""

SPECIAL_FLOATS = ["nan", "-nan", "inf", "-inf", "Infinity", "0", "-0", "-1", "1e308", "-1e308"]
SPECIAL_FLOATS += ["1e-320", "1e999", "-1e999", "5e-324", "3.4e38", "1e10", "1e30", "1e-9"]
SPECIAL_INTS = ["0", "-1", "1", "2", str(2**31), str(2**63), str(-(2**63)), str(10**30), "1e3"]
SPECIAL_INTS += ["3.5", "07", "+3", "1_000", "-0"]


def _edges(low, high, step) -> list[str]:
    edges = []
    for bound in (low, high):
        if bound is not None:
            edges += [repr(bound), repr(bound - step), repr(bound + step)]
    return edges


def float_values(param_type) -> st.SearchStrategy[str]:
    low, high = getattr(param_type, "min", None), getattr(param_type, "max", None)
    inside = st.floats(
        min_value=low if low is not None else -1e6,
        max_value=high if high is not None else 1e6,
        allow_nan=False,
    )
    return st.one_of(
        st.sampled_from(SPECIAL_FLOATS + _edges(low, high, 1e-9)),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        inside.map(repr),
        JUNK,
    )


def int_values(param_type) -> st.SearchStrategy[str]:
    low, high = getattr(param_type, "min", None), getattr(param_type, "max", None)
    inside = st.integers(
        min_value=low if low is not None else -(10**6),
        max_value=high if high is not None else 10**6,
    )
    return st.one_of(
        st.sampled_from(SPECIAL_INTS + _edges(low, high, 1)),
        st.integers().map(str),
        inside.map(str),
        JUNK,
    )


def _numbers() -> st.SearchStrategy[str]:
    return st.one_of(st.sampled_from(SPECIAL_FLOATS + SPECIAL_INTS), st.integers(-5, 5000).map(str))


def size_values() -> st.SearchStrategy[str]:
    return st.one_of(
        st.tuples(_numbers(), _numbers(), st.sampled_from(["x", "X", "×", "*", " x "])).map(
            lambda t: f"{t[0]}{t[2]}{t[1]}"
        ),
        st.sampled_from(["64x64", "16x16", "0x0", "100000x100000", "64", "x", "64x64x3"]),
        JUNK,
    )


def pair_values(sep: str) -> st.SearchStrategy[str]:
    return st.one_of(
        st.tuples(_numbers(), _numbers()).map(lambda t: f"{t[0]}{sep}{t[1]}"),
        st.sampled_from([f"0{sep}1", f"1{sep}0", f"{sep}", f"1{sep}2{sep}3", "auto", "shared"]),
        JUNK,
    )


def model_option_values() -> st.SearchStrategy[str]:
    names = ["stereo_hint", "features", "stacks", "groups", "work_max_disparity_px", "nope", ""]
    return st.one_of(
        st.tuples(
            st.sampled_from(names), st.one_of(_numbers(), st.sampled_from(["true", "x"]))
        ).map(lambda t: f"{t[0]}={t[1]}"),
        JUNK,
    )


TEXT_OPTIONS = {
    "size": size_values,
    "patch_wh": size_values,
    "calibration_size": size_values,
    "value_range": lambda: pair_values(":"),
    "scale_range": lambda: pair_values(":"),
    "shard": lambda: pair_values("/"),
    "model_options": model_option_values,
    "refocus_disparity": lambda: st.one_of(st.just("auto"), float_values(None)),
    "device": lambda: st.one_of(
        st.sampled_from(["auto", "cpu", "CPU", "cuda", "cuda:0", "cuda:99", "gpu", "cuda:-1"]), JUNK
    ),
    "scene_preset": lambda: st.one_of(st.sampled_from(["flying", "stripes", "nope"]), JUNK),
}
"""Free-text options: their own syntax, broken (by parameter name)."""

TEXT_VALID = {
    "size": ["48x32", "64x64"],
    "patch_wh": ["64x64"],
    "calibration_size": ["48x32"],
    "value_range": ["auto", "shared", "0:64", "2.5:3"],
    "scale_range": ["0.5:1", "1:1"],
    "shard": ["0/1", "0/2", "1/2"],
    "model_options": ["stereo_hint=false", "features=8"],
    "refocus_disparity": ["auto", "0", "0.5"],
    "device": ["cpu", "auto"],
    "scene_preset": ["flying"],
}
"""What the free-text options accept, for the run layer's valid cases."""

MODES = ("any", "mixed", "valid")
"""How hostile drawn values are: any (the parse layer), mixed (a hostile run: in range two
times in three), valid (a benign run: in range, so the run goes on to write its maps)."""


def param_values(param: click.Parameter, paths: list[str], mode: str = "any"):
    """Values for one parameter, from its Click type (or its name, for free text)."""
    kind = param.type
    if param.name in TEXT_OPTIONS:
        hostile = TEXT_OPTIONS[param.name]()
        valid = st.sampled_from(TEXT_VALID.get(param.name, ["x"]))
    elif isinstance(kind, click.Choice):
        hostile = st.one_of(st.sampled_from(list(kind.choices)), JUNK)
        valid = st.sampled_from(list(kind.choices))
    elif isinstance(kind, click.types.FloatParamType | click.types.IntParamType):
        hostile = float_values(kind) if _is_float(kind) else int_values(kind)
        valid = _in_range(kind)
    elif isinstance(kind, click.Path) or param.name in ("model_spec", "models"):
        hostile = st.one_of(st.sampled_from(paths), JUNK)
        valid = st.sampled_from(paths)
    else:
        hostile = st.one_of(st.sampled_from(paths), JUNK, _numbers())
        valid = st.sampled_from(paths)
    return {"any": hostile, "mixed": st.one_of(valid, valid, hostile), "valid": valid}[mode]


def _in_range(kind: click.ParamType) -> st.SearchStrategy[str]:
    low, high = getattr(kind, "min", None), getattr(kind, "max", None)
    if _is_float(kind):
        return st.floats(
            min_value=0.0 if low is None else low,
            max_value=high if high is not None else 1e3,
            allow_nan=False,
            exclude_min=bool(getattr(kind, "min_open", False)),
        ).map(repr)
    low = 0 if low is None else low
    return st.integers(min_value=low, max_value=high if high is not None else low + 8).map(str)


def _is_float(kind: click.ParamType) -> bool:
    return isinstance(kind, click.types.FloatParamType)


def options_of(command: click.Command) -> list[click.Option]:
    return [
        p
        for p in command.params
        if isinstance(p, click.Option) and p.name not in LEFT_OUT and not p.hidden
    ]


@st.composite
def option_tokens(
    draw, command: click.Command, paths: list[str], chosen=None, mode: str = "any"
) -> list[str]:
    """argv tokens for a drawn subset of ``command``'s options (each with a drawn value);
    ``chosen``: only these (by parameter name); ``mode``: see `MODES`."""
    options = options_of(command)
    if chosen is not None:
        options = [o for o in options if o.name in chosen]
    most = 4 if mode == "any" else 3
    picked = draw(st.lists(st.sampled_from(options), max_size=most, unique_by=lambda o: o.name))
    tokens: list[str] = []
    for option in picked:
        if option.is_flag and not option.secondary_opts:
            tokens.append(draw(st.sampled_from(option.opts)))
        elif option.is_flag:
            tokens.append(draw(st.sampled_from(option.opts + option.secondary_opts)))
        elif option.count:
            tokens.append(option.opts[0])
        else:
            for _ in range(draw(st.integers(1, 2)) if option.multiple else 1):
                value = draw(param_values(option, paths, mode))
                long_names = [n for n in option.opts if n.startswith("--")] or option.opts
                if value.startswith("-"):  # else Click would take it for an option
                    tokens.append(f"{long_names[0]}={value}")
                else:
                    tokens += [draw(st.sampled_from(option.opts)), value]
    return tokens


def test_every_command_and_option_is_fuzzed():
    assert set(COMMANDS) == {"evaluate", "infer", "lf-extract", "models", "rectify", "synth"} | {
        "train"
    }
    for name, command in COMMANDS.items():
        for param in options_of(command):
            assert param_values(param, ["x"]) is not None, (name, param.name)


# ----------------------------------------------------------------------------- inputs


def _png_bytes(pixels: np.ndarray, suffix=".png", params=()) -> bytes:
    ok, data = cv2.imencode(suffix, pixels, list(params))
    assert ok
    return data.tobytes()


def _exif_jpeg(pixels: np.ndarray, orientation: int) -> bytes:
    """A JPEG carrying an EXIF orientation (APP1 written by hand: no Pillow needed)."""
    entry = (274).to_bytes(2, "little") + (3).to_bytes(2, "little") + (1).to_bytes(4, "little")
    tiff = b"II*\x00" + (8).to_bytes(4, "little") + (1).to_bytes(2, "little")
    tiff += entry + orientation.to_bytes(2, "little") + b"\x00\x00" + bytes(4)
    app1 = b"Exif\x00\x00" + tiff
    jpeg = _png_bytes(pixels, ".jpg")
    return jpeg[:2] + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1 + jpeg[2:]


@functools.cache
def image_pool() -> dict[str, tuple[str, bytes]]:
    """name -> (suffix, bytes) of a 32×48 image in every format and a few hostile ones."""
    rng = np.random.default_rng(0)
    rgb8 = rng.integers(0, 256, (32, 48, 3), dtype=np.uint8)
    rgb16 = rng.integers(0, 65536, (32, 48, 3), dtype=np.uint16)
    floats = rng.random((32, 48, 3)).astype(np.float32)
    with_nan = floats.copy()
    with_nan[3, 4] = np.nan
    pool = {
        "png8": (".png", _png_bytes(rgb8)),
        "png16": (".png", _png_bytes(rgb16)),
        "grey": (".png", _png_bytes(rgb8[:, :, 0])),
        "rgba": (".png", _png_bytes(np.dstack([rgb8, rgb8[:, :, :1]]))),
        "jpg": (".jpg", _png_bytes(rgb8, ".jpg")),
        "jpg-rotated": (".jpg", _exif_jpeg(rgb8, 6)),
        "jpg-mirrored": (".jpg", _exif_jpeg(rgb8, 2)),
        "webp": (".webp", _png_bytes(rgb8, ".webp", (cv2.IMWRITE_WEBP_QUALITY, 101))),
        "bmp": (".bmp", _png_bytes(rgb8, ".bmp")),
        "ppm": (".ppm", _png_bytes(rgb8, ".ppm")),
        "tif16": (".tif", _png_bytes(rgb16, ".tif")),
        "tif-float32": (".tif", _png_bytes(floats, ".tif")),
        "tif-float64": (".tif", _png_bytes(floats.astype(np.float64), ".tif")),
        "tif-int16": (".tif", _png_bytes(rgb16.astype(np.int16), ".tif")),
        "tif-nan": (".tif", _png_bytes(with_nan, ".tif")),
        "bomb": (".png", _bomb()),
        "truncated": (".png", _png_bytes(rgb8)[:300]),
        "other-size": (".png", _png_bytes(rgb8[:16])),
        "not-an-image": (".png", b"GIF89a" + bytes(64)),
        "empty": (".jpg", b""),
    }
    pool["dng"] = (".dng", _dng_bytes())
    return pool


def _bomb() -> bytes:
    import struct
    import zlib

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    ihdr = struct.pack(">IIBBBBB", 30000, 30000, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(bytes(10**5)))


def _dng_bytes() -> bytes:
    from dng import bayer, write_dng

    with tempfile.TemporaryDirectory() as folder:
        path = write_dng(Path(folder) / "a.dng", bayer((300, 600, 200), height=32, width=48))
        return path.read_bytes()


def _pfm(values) -> bytes:
    a = np.asarray(values, np.float32)
    return b"Pf\n%d %d\n-1\n" % (a.shape[1], a.shape[0]) + a[::-1].astype("<f4").tobytes()


def disparity_pool() -> dict[str, bytes]:
    base = np.full((32, 48), 6.0, np.float32)
    base[16:] = 12.0

    def changed(value, rows=slice(0, 4)):
        a = base.copy()
        a[rows] = value
        return _pfm(a)

    return {
        "ok": _pfm(base),
        "nan": changed(np.nan),
        "inf": changed(np.inf),
        "all-nan": changed(np.nan, slice(None)),
        "negative": changed(-3.0),
        "huge": changed(1e30),
        "1e10": changed(1e10),
        "zero": changed(0.0, slice(None)),
        "other-size": _pfm(base[:16]),
        "truncated": _pfm(base)[:100],
        "garbage": b"Pf\nx y\n-1\n",
    }


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats()
    | st.text(max_size=8)
    | st.sampled_from([1e308, -0.0, 1e-320]),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3)
    ),
    max_leaves=10,
)
CAMERA_KEYS = ["focus_disparity_px", "K", "focal_length_px", "baseline_m", "camera", "R1"]
CAMERA_KEYS += ["principal_point_px", "size_hw", "source", "optics"]


VALID_META = [b"{}", b'{"focus_disparity_px": 6.0, "K": 0.1}', b'{"seed": 1}']


def meta_values(hostile: bool = True) -> st.SearchStrategy[bytes]:
    """meta.json: the fields hdfd reads with values of any shape, any JSON, broken text."""
    if not hostile:
        return st.sampled_from(VALID_META)
    camera = st.dictionaries(st.sampled_from(CAMERA_KEYS), JSON_VALUES, max_size=4)
    return st.one_of(
        camera.map(lambda v: json.dumps(v, allow_nan=True).encode()),
        JSON_VALUES.map(lambda v: json.dumps(v, allow_nan=True).encode()),
        st.sampled_from([b"", b"{", b"[" * 3000, b'{"a":' * 2000, b"\xff\xfe", b"NaN", b"{}"]),
    )


def manifest_values(hostile: bool = True) -> st.SearchStrategy[bytes]:
    valid = {"samples": {"test": [{"name": "t0"}], "train": [{"name": "t0"}]}}
    if not hostile:
        return st.just(json.dumps(valid).encode())
    return st.one_of(
        st.just(json.dumps(valid).encode()),
        JSON_VALUES.map(lambda v: json.dumps({"samples": v}, allow_nan=True).encode()),
        st.sampled_from([b"[", b'{"samples": [1]}', b'{"samples": {"test": [{"name": 3}]}}']),
    )


GOOD_IMAGES = ["png8", "png16", "grey", "rgba", "jpg", "jpg-mirrored", "webp", "bmp", "ppm"]
GOOD_IMAGES += ["tif16", "tif-float32", "tif-float64", "dng"]


@st.composite
def triplets(draw, folder: Path, hostile: bool, with_disparity=True) -> Path:
    """A triplet folder: images of every format that reads (hostile: any of the pool, an
    image missing now and then), meta.json and disparity.pfm (hostile: of any content)."""
    pool = image_pool()
    images = st.sampled_from(sorted(pool) if hostile else GOOD_IMAGES)
    folder.mkdir(parents=True, exist_ok=True)
    for name in io.IMAGE_NAMES:
        if hostile and draw(st.integers(0, 9)) == 7:
            continue
        suffix, data = pool[draw(images)]
        (folder / f"{name}{suffix}").write_bytes(data)
    if draw(st.booleans()):
        (folder / "meta.json").write_bytes(draw(meta_values(hostile)))
    if with_disparity:
        gts = disparity_pool()
        choice = draw(st.sampled_from(sorted(gts))) if hostile else "ok"
        (folder / "disparity.pfm").write_bytes(gts[choice])
    return folder


@functools.cache
def checkpoint_pool() -> dict[str, bytes]:
    """A tiny dfd checkpoint in both formats, and damaged copies."""
    from hdfd_cli.models import build_model
    from hdfd_cli.models.checkpoint import save_checkpoint

    model = build_model("dfd", "tiny")
    out = {}
    with tempfile.TemporaryDirectory() as folder:
        for suffix in (".pt", ".safetensors"):
            path = save_checkpoint(Path(folder) / f"m{suffix}", model, "dfd", model.config)
            data = path.read_bytes()
            out[f"tiny{suffix}"] = data
            out[f"damaged{suffix}"] = data[: len(data) // 2] + bytes(64)
    return out


def _common_paths(root: Path) -> list[str]:
    """Paths a path option may be given: real files of each kind, folders, missing, odd."""
    odd = root / "odd name ü [1]"
    odd.mkdir(exist_ok=True)
    (root / "notes.txt").write_text("hello")
    return [str(root), str(odd), str(root / "missing"), str(root / "notes.txt"), "/dev/null", "."]


# ----------------------------------------------------------------------------- parse layer


def _valid_bases(root: Path, triplet: Path) -> dict[str, list[list[str]]]:
    """Per command, arguments that are right, so the drawn options are what is tested."""
    left, gt = str(triplet / "left.png"), str(triplet / "disparity.pfm")
    calibration = root / "cal.json"
    calibration.write_text("{}")
    capture = root / "a.lfp"
    capture.write_bytes(b"\x89LFP\r\n\x1a\n" + bytes(32))
    return {
        "evaluate": [[str(triplet), "--baseline", "sgbm"], [str(triplet), "--model", "dfd"]],
        "infer": [[str(triplet)], [str(triplet), "--model", "sgbm"]],
        "lf-extract": [[str(capture)], [str(capture), str(capture)]],
        "models": [[]],
        "rectify": [[str(calibration), left, left, left]],
        "synth": [
            ["--procedural"],
            ["--image", left, "--disparity", gt, "--focus-disparity", "3", "--max-kernel", "5"],
        ],
        "train": [[str(triplet)]],
    }


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_fuzz_options(name, tmp_path, capfd):
    """Every option of ``name`` with any value reaches the library or is refused cleanly."""
    command = COMMANDS[name]
    triplet = make_triplet(tmp_path / "t", h=32, w=48)
    paths = [*_common_paths(tmp_path), str(triplet), str(triplet / "left.png")]
    paths += ["sgbm", "classical", "hybrid", "dfd", str(triplet / "disparity.pfm")]
    bases = _valid_bases(tmp_path, triplet)[name]
    arguments = [p for p in command.params if isinstance(p, click.Argument)]

    @fuzz_settings(300)
    @given(st.data())
    def case(data):
        tokens = [name]
        if data.draw(st.integers(0, 4)) != 3:  # mostly right arguments, drawn options
            tokens += data.draw(st.sampled_from(bases))
        else:
            for argument in arguments:
                count = 1 if argument.nargs == 1 else data.draw(st.integers(1, 2))
                if not argument.required and data.draw(st.booleans()):
                    continue
                tokens += [data.draw(st.sampled_from(paths)) for _ in range(count)]
        if name in ("infer", "synth", "lf-extract", "rectify", "train"):
            tokens += ["--out", str(tmp_path / "out")]
        tokens += data.draw(option_tokens(command, paths))
        with _library_stubbed():
            code, err = invoke(tokens, capfd)
        check_outcome(tokens, code, err)

    case()


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_the_largest_finite_value_of_every_float_option_is_refused_or_taken(name, tmp_path, capfd):
    """1e308 (finite, but not once multiplied: ``--max-input-gib 1e308`` once overflowed an
    int and exited 70) for every float option, one at a time: parse layer, library stubbed."""
    command = COMMANDS[name]
    triplet = make_triplet(tmp_path / "t", h=32, w=48)
    base = _valid_bases(tmp_path, triplet)[name][0]
    out = (
        ["--out", str(tmp_path / "out")]
        if name in ("infer", "synth", "lf-extract", "rectify", "train")
        else []
    )
    floats = [o for o in options_of(command) if _is_float(o.type) and not o.is_flag]
    for option in floats:
        for value in ("1e308", "-1e308"):
            tokens = [name, *base, *out, f"{option.opts[-1]}={value}"]
            with _library_stubbed():
                code, err = invoke(tokens, capfd)
            check_outcome(tokens, code, err)


# ----------------------------------------------------------------------------- run layer


BASELINE_MODELS = ["sgbm", "classical"]


def _model_choices(folder: Path, hostile: bool) -> st.SearchStrategy[str]:
    """--model values: the baselines, a tiny checkpoint of each format, a shipped name; and
    (hostile) damaged checkpoints, unknown names, a missing file."""
    pool = checkpoint_pool()
    for key, data in pool.items():
        (folder / key).write_bytes(data)
    good = [*BASELINE_MODELS, str(folder / "tiny.pt"), str(folder / "tiny.safetensors"), "dfd"]
    bad = [str(folder / "damaged.pt"), str(folder / "damaged.safetensors"), "nope", "hybrid"]
    bad += [str(folder / "missing.pt"), str(folder)]
    return st.sampled_from(good + bad if hostile else good)


def _bounded(command: str, draw, paths, chosen, hostile: bool) -> list[str]:
    """The run layer's options of ``command``: only ``chosen`` ones, in range unless
    ``hostile`` (then one value in three is not)."""
    mode = "mixed" if hostile else "valid"
    return draw(option_tokens(COMMANDS[command], paths, chosen, mode))


INFER_OPTIONS = {
    o.name for o in options_of(COMMANDS["infer"]) if o.name not in {"out", "model_spec", "workers"}
} - {"device"}


def test_fuzz_infer_runs(scratch, capfd):
    @fuzz_settings(60)
    @given(st.data())
    def case(data):
        hostile = data.draw(st.booleans())
        with scratch() as root:
            triplet = data.draw(triplets(root / "in" / "t0", hostile))
            if data.draw(st.booleans()):
                data.draw(triplets(root / "in" / "t1", hostile))
            target = data.draw(st.sampled_from([triplet, root / "in", root / "in" / "t*"]))
            out = root / "pred"
            if hostile and data.draw(st.booleans()):  # an earlier run's sidecar, any content
                (out / "t0").mkdir(parents=True)
                (out / "t0" / "disparity.json").write_bytes(data.draw(meta_values()))
            paths = [*_common_paths(root), str(triplet)]
            args = ["infer", str(target), "--out", str(out), "--workers", "1", "--device", "cpu"]
            args += ["--model", data.draw(_model_choices(root, hostile))]
            args += _bounded("infer", data.draw, paths, INFER_OPTIONS, hostile)
            code, err = invoke(args, capfd)
            check_outcome(args, code, err, [out], root)

    case()


EVALUATE_OPTIONS = {o.name for o in options_of(COMMANDS["evaluate"])} - {
    "models",
    "workers",
    "baselines",
    "device",
}


@st.composite
def datasets(draw, folder: Path, hostile: bool) -> Path:
    for split in ("test", "train"):
        for i in range(draw(st.integers(1, 2))):
            draw(triplets(folder / split / f"t{i}", hostile))
    if draw(st.booleans()):
        (folder / "manifest.json").write_bytes(draw(manifest_values(hostile)))
    return folder


def test_fuzz_evaluate_runs(scratch, capfd):
    @fuzz_settings(50)
    @given(st.data())
    def case(data):
        hostile = data.draw(st.booleans())
        with scratch() as root:
            dataset = data.draw(datasets(root / "data", hostile))
            figures = [str(root / "fig.png"), str(root / "sub" / "fig.png")]
            paths = [*_common_paths(root), *figures] + ([str(root / "g.txt")] if hostile else [])
            args = ["evaluate", str(dataset), "--workers", "1", "--device", "cpu"]
            for _ in range(data.draw(st.integers(1, 2))):
                model = data.draw(_model_choices(root, hostile))
                flag = "--baseline" if model in BASELINE_MODELS else "--model"
                args += [flag, model]
            options = EVALUATE_OPTIONS if hostile else EVALUATE_OPTIONS - {"labels"}
            args += _bounded("evaluate", data.draw, paths, options, hostile)
            code, err = invoke(args, capfd)
            check_outcome(args, code, err, [], root)

    case()


SYNTH_OPTIONS = {o.name for o in options_of(COMMANDS["synth"])} - {
    "out",
    "workers",
    "root",
    "size",
    "n_train",
    "n_test",
    "procedural",
    "image",
    "disparity",
}


def test_fuzz_synth_runs(scratch, capfd):
    @fuzz_settings(60)
    @given(st.data())
    def case(data):
        hostile = data.draw(st.booleans())
        with scratch() as root:
            triplet = data.draw(triplets(root / "src", hostile))
            images = sorted(p for p in triplet.iterdir() if p.name.startswith("left"))
            paths = [*_common_paths(root), *(str(p) for p in images)]
            if images and data.draw(st.booleans()):
                outs = [root / "o" / "o.png", root / "o" / "o.tif"]
                outs += [root / "o" / "o.txt", root] if hostile else []
                out = data.draw(st.sampled_from(outs))
                args = ["synth", "--image", str(images[0]), "--out", str(out)]
                args += ["--disparity", str(triplet / "disparity.pfm")]
                optics = [["--focus-disparity", "6", "--max-kernel", "7"]]
                optics += [
                    ["--focus-disparity", "1e30", "--max-kernel", "1"],
                    ["--max-kernel", "9"],
                ]
                args += data.draw(st.sampled_from(optics if hostile else optics[:1]))
                written = [root / "o"]
            else:
                out = root / "ds"
                size = data.draw(st.sampled_from(["16x16", "48x32", "64x24", "15x15"]))
                args = ["synth", "--procedural", "--out", str(out), "--size", size]
                args += ["--train", str(data.draw(st.integers(0, 2))), "--test", "1"]
                written = [out]
            args += _bounded("synth", data.draw, paths, SYNTH_OPTIONS, hostile)
            code, err = invoke(args, capfd)
            check_outcome(args, code, err, written, root)

    case()


TRAIN_FIXED = {"run_dir", "workers", "device", "steps", "epochs", "patch_wh", "stride"}
TRAIN_FIXED |= {"batch_size", "init_from", "val_limit", "holdout", "val_data"}
TRAIN_OPTIONS = {o.name for o in options_of(COMMANDS["train"])} - TRAIN_FIXED


TRAIN_BASE = ["--arch", "fusion", "--preset", "tiny", "--patch", "64x64", "--stride", "64"]
TRAIN_BASE += ["--batch-size", "2", "--workers", "0", "--device", "cpu", "--steps", "1"]
TRAIN_BASE += ["--val-limit", "1"]


def test_fuzz_train_runs(scratch, capfd):
    """A 1-step run on a dataset with one damaged part, then (now and then) a resume from a
    damaged run file; the options that size the work stay fixed (TRAIN_FIXED)."""
    from fakes import write_random_dataset

    @fuzz_settings(8)
    @given(st.data())
    def case(data):
        hostile = data.draw(st.booleans())
        with scratch() as root:
            dataset = write_random_dataset(root / "data", n_train=2, n_test=1)
            damage = data.draw(st.sampled_from(["gt", "meta", "manifest", "image"]))
            target = dataset / "train" / "s0"
            if not hostile:
                pass
            elif damage == "gt":
                gts = disparity_pool()
                (target / "disparity.pfm").write_bytes(gts[data.draw(st.sampled_from(sorted(gts)))])
            elif damage == "meta":
                (target / "meta.json").write_bytes(data.draw(meta_values()))
            elif damage == "manifest":
                (dataset / "manifest.json").write_bytes(data.draw(manifest_values()))
            else:
                pool = image_pool()
                suffix, payload = pool[data.draw(st.sampled_from(sorted(pool)))]
                (target / "left.png").unlink()
                (target / f"left{suffix}").write_bytes(payload)
            run = root / "run"
            paths = [*_common_paths(root), str(dataset)]
            args = ["train", str(dataset), "--out", str(run), *TRAIN_BASE]
            args += _bounded("train", data.draw, paths, TRAIN_OPTIONS, hostile)
            code, err = invoke(args, capfd)
            check_outcome(args, code, err, [run], root)
            if code == 0 and (run / "last.pt").is_file():  # resume from a damaged run file
                name = data.draw(st.sampled_from(["config.json", "metrics.jsonl", "last.pt"]))
                (run / name).write_bytes(data.draw(meta_values()))
                again = ["train", str(dataset), "--out", str(run), *TRAIN_BASE, "--steps", "2"]
                again.append("--resume")
                code, err = invoke(again, capfd)
                check_outcome(again, code, err, [run], root)

    case()


def _calibration_json(draw, hostile: bool) -> bytes:
    """A stereo calibration of the 48×32 test images; hostile: one entry of any JSON."""
    camera = [[40.0, 0, 24], [0, 40.0, 16], [0, 0, 1]]
    good = {"K1": camera, "K2": camera, "D1": [0, 0, 0, 0, 0], "D2": [0, 0, 0, 0, 0]}
    good |= {"R": np.eye(3).tolist(), "T": [-0.1, 0, 0], "image_width": 48, "image_height": 32}
    if hostile:
        good[draw(st.sampled_from(sorted(good)))] = draw(JSON_VALUES)
    return json.dumps(good, allow_nan=True).encode()


RECTIFY_OPTIONS = {o.name for o in options_of(COMMANDS["rectify"])} - {"out", "extrinsics"}
OPENCV_FILES = [b"", b"%YAML:1.0\n", b"%YAML:1.0\nK1: 3\n", b"%YAML:1.0\nK1: !!opencv-matrix\n"]


def test_fuzz_rectify_runs(scratch, capfd):
    @fuzz_settings(60)
    @given(st.data())
    def case(data):
        hostile = data.draw(st.booleans())
        with scratch() as root:
            triplet = data.draw(triplets(root / "src", hostile, with_disparity=False))
            images = sorted(str(p) for p in triplet.iterdir() if p.name != "meta.json")
            name = data.draw(st.sampled_from(["cal.json", "cal.yml"])) if hostile else "cal.json"
            calibration = root / name
            if calibration.suffix == ".json":
                calibration.write_bytes(_calibration_json(data.draw, hostile))
            else:
                calibration.write_bytes(data.draw(st.sampled_from(OPENCV_FILES)))
            chosen = st.sampled_from(images or [str(root / "missing.png")])
            args = ["rectify", str(calibration), *(data.draw(chosen) for _ in range(3))]
            args += ["--out", str(root / "out")]
            paths = [*_common_paths(root), *images]
            args += _bounded("rectify", data.draw, paths, RECTIFY_OPTIONS, hostile)
            code, err = invoke(args, capfd)
            check_outcome(args, code, err, [root / "out"], root)

    case()


def test_fuzz_lf_extract_runs(scratch, capfd):
    """Captures of junk bytes (the Lytro container itself is fuzzed in test_lytro_fuzz)."""
    heads = [b"\x89LFP\r\n\x1a\n", b"\x89LFM\r\n\x1a\n", b"", b"PK\x03\x04", b"\x89PNG"]
    options = {o.name for o in options_of(COMMANDS["lf-extract"])} - {"out_dir"}

    @fuzz_settings(40)
    @given(st.data())
    def case(data):
        with scratch() as root:
            capture = root / data.draw(st.sampled_from(["a.lfp", "a.lfr", "a.raw", "a.png"]))
            capture.write_bytes(
                data.draw(st.sampled_from(heads)) + data.draw(st.binary(max_size=64))
            )
            args = ["lf-extract", str(capture), "--out", str(root / "out")]
            paths = [*_common_paths(root), str(capture)]
            args += _bounded("lf-extract", data.draw, paths, options, data.draw(st.booleans()))
            code, err = invoke(args, capfd)
            check_outcome(args, code, err, [root / "out"], root)

    case()


def test_fuzz_models_runs(capfd):
    options = {"archs", "presets", "fmt"}

    @fuzz_settings(25)
    @given(st.data())
    def case(data):
        size = data.draw(st.sampled_from(["64x64", "16x16", "1x1", "65x33", "0x5"]))
        args = ["models", "--size", size]
        args += data.draw(option_tokens(COMMANDS["models"], ["x"], options))
        if "--arch" not in args:
            args += ["--arch", data.draw(st.sampled_from(["dfd", "stereo", "hybrid"]))]
        code, err = invoke(args, capfd)
        check_outcome(args, code, err)

    case()
