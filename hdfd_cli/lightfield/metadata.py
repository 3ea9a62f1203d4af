"""Lytro frame metadata by camera generation: parsed and checked, or built (the inverse).

Frame metadata paths differ by generation: F01 (and the Illum's ``B01`` white images) keep the
raw description under ``image.rawDetails``; the Illum puts it directly under ``image``. Every
value read is checked for its type and a plausible range (`parse_frame_info`).

`hdfd_cli.lightfield.container` re-exports every public name.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hdfd_cli.errors import FormatError

#: camera model -> (generation, metadata path style)
CAMERA_MODELS = {
    "F01": ("F01", "rawDetails"),
    "ILLUM": ("ILLUM", "flat"),
    "B01": ("ILLUM", "rawDetails"),
}
#: views per axis the decoder samples by default (LFToolbox: 11 on the F01, 15 on the Illum)
DEFAULT_VIEWS = {"F01": 11, "ILLUM": 15}
_BAYER_CODES = ("r", "gr", "gb", "b")


@dataclass(frozen=True)
class RawFormat:
    """How the raw chunk is laid out: size, packing, levels per Bayer site, mosaic.

    `bayer` is the 2×2 pattern starting at pixel (0, 0), e.g. "BGGR" (F01) or "GRBG" (Illum).
    Levels are digital numbers per site "r", "gr", "gb", "b".
    """

    width: int
    height: int
    bits: int
    endianness: str
    black: dict
    white: dict
    bayer: str
    origin_on_sensor: tuple[int, int] = (0, 0)


@dataclass(frozen=True)
class MlaModel:
    """Microlens array as the metadata describes it (metres, radians)."""

    tiling: str
    lens_pitch_m: float
    pixel_pitch_m: float
    rotation_rad: float = 0.0
    scale_xy: tuple[float, float] = (1.0, 1.0)
    sensor_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    exit_pupil_z_m: float | None = None

    @property
    def hexagonal(self) -> bool:
        return self.tiling.lower().startswith("hex")


@dataclass(frozen=True)
class ColorInfo:
    """White-balance gains (r, g, b), 3×3 camera-RGB→sRGB-primaries matrix (row-major), gamma."""

    wb_gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ccm: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    gamma: float | None = None

    def matrix(self) -> np.ndarray:
        return np.asarray(self.ccm, dtype=np.float64).reshape(3, 3)


@dataclass(frozen=True)
class FrameInfo:
    """Everything hdfd needs from a frame's metadata and private metadata."""

    model: str
    generation: str
    raw: RawFormat
    mla: MlaModel
    color: ColorInfo = field(default_factory=ColorInfo)
    serial: str | None = None
    sensor_serial: str | None = None
    zoom_step: float | None = None
    focus_step: float | None = None
    modulation: bool = False


def _get(d: dict, dotted: str, where: str, default: Any = ...) -> Any:
    """The value at a dotted path; `default` when absent (FormatError when none is given).

    Raises:
        FormatError: a required field is missing, or a step of the path is not an object.
    """
    cur: Any = d
    walked = []
    for key in dotted.split("."):
        if not isinstance(cur, dict):
            raise FormatError(
                f"{where}: metadata field {'.'.join(walked)} is {_show(cur)}, expected an object"
            )
        walked.append(key)
        if key not in cur or cur[key] is None:
            if default is ...:
                raise FormatError(f"{where}: metadata lacks required field {dotted}")
            return default
        cur = cur[key]
    return cur


def _show(value: Any) -> str:
    """A short description of a JSON value for error messages."""
    try:
        text = json.dumps(value)[:40] if not isinstance(value, float) else repr(value)
    except (RecursionError, ValueError):  # nested too deeply to print
        text = "(deeply nested)"
    return f"{type(value).__name__} {text}"


def _number(
    value: Any, where: str, name: str, lo: float = -math.inf, hi: float = math.inf
) -> float:
    """A finite JSON number within [lo, hi] (booleans are not numbers).

    Raises:
        FormatError: naming the file and the field.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FormatError(f"{where}: metadata field {name} is {_show(value)}, expected a number")
    out = float(value)
    if not math.isfinite(out) or not lo <= out <= hi:
        raise FormatError(f"{where}: metadata field {name} is {value!r}, expected {lo:g}…{hi:g}")
    return out


def _integer(value: Any, where: str, name: str, lo: int, hi: int) -> int:
    """A whole JSON number within [lo, hi] (3280 and 3280.0 both accepted)."""
    out = _number(value, where, name, lo, hi)
    if out != int(out):
        raise FormatError(f"{where}: metadata field {name} is {value!r}, expected a whole number")
    return int(out)


def _text(value: Any, where: str, name: str) -> str:
    if not isinstance(value, str):
        raise FormatError(f"{where}: metadata field {name} is {_show(value)}, expected a string")
    return value


def _object(value: Any, where: str, name: str) -> dict:
    if not isinstance(value, dict):
        raise FormatError(f"{where}: metadata field {name} is {_show(value)}, expected an object")
    return value


_ABSENT = object()


def _get_number(
    d: dict, dotted: str, where: str, default: Any = ..., lo=-math.inf, hi=math.inf
) -> Any:
    """`_get` then `_number` (the default, if given, is returned unchecked when absent)."""
    value = _get(d, dotted, where, ... if default is ... else _ABSENT)
    if value is _ABSENT:
        return default
    return _number(value, where, dotted, lo, hi)


def _serial(value: Any, where: str, name: str) -> str | None:
    """A serial number: a string, or a number (firmware-1 Illums), or absent."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (str, int)):
        raise FormatError(f"{where}: metadata field {name} is {_show(value)}, expected a string")
    return str(value)


def bayer_pattern(tile: Any, upper_left: Any, where: str) -> str:
    """The 2×2 pattern at pixel (0, 0), e.g. "BGGR", from a mosaic ``tile`` + ``upperLeftPixel``."""
    tile = _text(tile, where, "mosaic.tile")
    upper_left = _text(upper_left, where, "mosaic.upperLeftPixel")
    rows = [r.split(",") for r in tile.split(":")]
    if (
        len(rows) != 2
        or any(len(r) != 2 for r in rows)
        or sorted(sum(rows, [])) != sorted(_BAYER_CODES)
    ):
        raise FormatError(f"{where}: unsupported mosaic tile {tile!r}")
    flat = sum(rows, [])
    if upper_left not in flat:
        raise FormatError(f"{where}: mosaic upperLeftPixel {upper_left!r} not in tile {tile!r}")
    k = flat.index(upper_left)
    ri, ci = divmod(k, 2)
    grid = [[rows[(ri + y) % 2][(ci + x) % 2] for x in range(2)] for y in range(2)]
    return "".join(c[0].upper() for c in sum(grid, []))


def _levels(d: Any, where: str, name: str) -> dict:
    """Levels per Bayer site ("r", "gr", "gb", "b"), digital numbers (one number: all sites)."""
    if not isinstance(d, dict):
        return dict.fromkeys(_BAYER_CODES, _number(d, where, name, 0, 65535))
    if not all(k in d for k in _BAYER_CODES):
        raise FormatError(f"{where}: metadata field {name} lacks r/gr/gb/b levels")
    return {k: _number(d[k], where, f"{name}.{k}", 0, 65535) for k in _BAYER_CODES}


def parse_frame_info(
    meta: dict, private: dict | None, where: str, modulation: bool = False
) -> FrameInfo:
    """Read a frame's metadata (and private metadata) by camera generation.

    Every value is checked for its type and a plausible range, so that nothing downstream
    meets a string where a number belongs.

    Raises:
        FormatError: unknown camera model, a missing required field, or a field of the wrong
            type, structure or range (the file and the field are named).
    """
    meta = _object(meta, where, "(metadata)")
    model = _text(_get(meta, "camera.model", where), where, "camera.model")
    if model.upper() not in CAMERA_MODELS:
        known = ", ".join(CAMERA_MODELS)
        raise FormatError(f"{where}: unknown camera model {model!r} (known: {known})")
    generation, style = CAMERA_MODELS[model.upper()]
    raw = _parse_raw_format(meta, style, generation, where)
    mla = _parse_mla(meta, where)
    private = _object(private or {}, where, "(private metadata)")
    sensor_serial = _get(private, "devices.sensor.sensorSerial", where, None)
    if sensor_serial is None:
        sensor_serial = _get(private, "devices.sensor.serialNumber", where, None)
    serial = _get(private, "camera.serialNumber", where, None)
    steps = {
        k: _get_number(meta, f"devices.lens.{k}", where, None) for k in ("zoomStep", "focusStep")
    }
    return FrameInfo(
        model=model.upper(),
        generation=generation,
        raw=raw,
        mla=mla,
        color=_parse_color(meta, where),
        serial=_serial(serial, where, "camera.serialNumber"),
        sensor_serial=_serial(sensor_serial, where, "devices.sensor serial"),
        zoom_step=steps["zoomStep"],
        focus_step=steps["focusStep"],
        modulation=modulation,
    )


#: largest raw size accepted (px per side): the Illum is 7728 wide
MAX_SENSOR_PX = 1 << 15


def _parse_raw_format(meta: dict, style: str, generation: str, where: str) -> RawFormat:
    base = "image.rawDetails." if style == "rawDetails" else "image."
    width = _integer(_get(meta, "image.width", where), where, "image.width", 1, MAX_SENSOR_PX)
    height = _integer(_get(meta, "image.height", where), where, "image.height", 1, MAX_SENSOR_PX)
    name = base + "pixelPacking.bitsPerPixel"
    bits = _integer(_get(meta, name, where), where, name, 1, 16)
    name = base + "pixelPacking.endianness"
    endian = _text(_get(meta, name, where), where, name)
    black = _levels(
        _get(meta, base + "pixelFormat.black", where), where, base + "pixelFormat.black"
    )
    white = _levels(
        _get(meta, base + "pixelFormat.white", where), where, base + "pixelFormat.white"
    )
    if any(white[k] <= black[k] for k in _BAYER_CODES):
        raise FormatError(f"{where}: metadata white level {white} is not above black {black}")
    default_ul = "b" if generation == "F01" else "gr"
    tile = _get(meta, base + "mosaic.tile", where, "r,gr:gb,b")
    upper_left = _get(meta, base + "mosaic.upperLeftPixel", where, default_ul)
    origin = _object(
        _get(meta, "image.originOnSensor", where, {"x": 0, "y": 0}), where, "image.originOnSensor"
    )
    ox, oy = (
        _integer(origin.get(k, 0), where, f"image.originOnSensor.{k}", 0, MAX_SENSOR_PX)
        for k in ("x", "y")
    )
    return RawFormat(
        width, height, bits, endian, black, white, bayer_pattern(tile, upper_left, where), (ox, oy)
    )


def _parse_mla(meta: dict, where: str) -> MlaModel:
    """The microlens array; ranges bound what real cameras write (µm pitches, mrad rotations)."""
    _object(_get(meta, "devices.mla", where), where, "devices.mla")
    lens = _get_number(meta, "devices.mla.lensPitch", where, lo=1e-7, hi=1e-3)
    pixel = _get_number(meta, "devices.sensor.pixelPitch", where, lo=1e-8, hi=1e-4)
    if not 2.0 <= lens / pixel <= 200.0:
        raise FormatError(
            f"{where}: metadata lensPitch / pixelPitch = {lens / pixel:.3g} px, expected 2…200"
        )

    def num(key: str, default: float, lo: float, hi: float) -> float:
        return _get_number(meta, "devices.mla." + key, where, default, lo, hi)

    pupil = _get_number(meta, "devices.lens.exitPupilOffset.z", where, None, 1e-4, 100.0)
    return MlaModel(
        tiling=_text(
            _get(meta, "devices.mla.tiling", where, "hexUniformRowMajor"), where, "tiling"
        ),
        lens_pitch_m=lens,
        pixel_pitch_m=pixel,
        rotation_rad=num("rotation", 0.0, -0.1, 0.1),
        scale_xy=(num("scaleFactor.x", 1.0, 0.5, 2.0), num("scaleFactor.y", 1.0, 0.5, 2.0)),
        sensor_offset_m=(
            num("sensorOffset.x", 0.0, -1e-2, 1e-2),
            num("sensorOffset.y", 0.0, -1e-2, 1e-2),
            num("sensorOffset.z", 0.0, 0.0, 1e-2),
        ),
        exit_pupil_z_m=pupil,
    )


def _parse_color(meta: dict, where: str) -> ColorInfo:
    color = _object(_get(meta, "image.color", where, {}), where, "image.color")
    gains = _object(color.get("whiteBalanceGain", {}), where, "image.color.whiteBalanceGain")

    def gain(key: str) -> float:
        value = gains.get(key, 1.0)
        return _number(value, where, f"image.color.whiteBalanceGain.{key}", 1e-3, 1e3)

    wb = (gain("r"), 0.5 * (gain("gr") + gain("gb")), gain("b"))
    name = "ccmRgbToSrgbArray" if "ccmRgbToSrgbArray" in color else "ccm"
    ccm = color.get(name)
    if ccm is None:
        ccm = ColorInfo().ccm
    if not isinstance(ccm, list) or len(ccm) != 9:
        raise FormatError(
            f"{where}: metadata field image.color.{name} is {_show(ccm)}, expected 9 numbers"
        )
    ccm = tuple(_number(c, where, f"image.color.{name}[{i}]", -100, 100) for i, c in enumerate(ccm))
    gamma = color.get("gamma")
    gamma = None if gamma is None else _number(gamma, where, "image.color.gamma", 0.01, 10.0)
    return ColorInfo(wb, ccm, gamma)


def build_frame_metadata(info: FrameInfo) -> tuple[dict, dict]:
    """Metadata and private-metadata JSON objects for `info`, in its generation's layout.

    The inverse of `parse_frame_info` (used by the synthetic-capture writer and tests).
    """
    generation, style = CAMERA_MODELS[info.model]
    r = info.raw
    raw_desc = {
        "pixelPacking": {"endianness": r.endianness, "bitsPerPixel": r.bits},
        "pixelFormat": {"rightShift": 0, "black": dict(r.black), "white": dict(r.white)},
        "mosaic": {"tile": "r,gr:gb,b", "upperLeftPixel": _upper_left_code(r.bayer)},
    }
    c = info.color
    gains = {"r": c.wb_gains[0], "gr": c.wb_gains[1], "gb": c.wb_gains[1], "b": c.wb_gains[2]}
    color: dict[str, Any] = {"whiteBalanceGain": gains}
    image: dict[str, Any] = {"width": r.width, "height": r.height, "orientation": 1}
    if style == "rawDetails":
        image["representation"] = "rawPacked"
        image["rawDetails"] = raw_desc
        color["ccmRgbToSrgbArray"] = list(c.ccm)
        if c.gamma is not None:
            color["gamma"] = c.gamma
    else:
        image.update(raw_desc)
        image["originOnSensor"] = {"x": r.origin_on_sensor[0], "y": r.origin_on_sensor[1]}
        color["ccm"] = list(c.ccm)
    image["color"] = color
    meta = {
        "type": "lightField",
        "image": image,
        "devices": _devices_json(info),
        "camera": {"make": "Lytro, Inc.", "model": info.model, "firmware": "hdfd-synthetic"},
    }
    if generation == "ILLUM" and style == "flat":
        meta["generator"] = "lightning"
    sensor_key = "sensorSerial" if info.generation == "F01" else "serialNumber"
    private = {
        "devices": {"sensor": {sensor_key: info.sensor_serial or "0"}},
        "camera": {"serialNumber": info.serial or ""},
    }
    return meta, private


def _devices_json(info: FrameInfo) -> dict:
    m = info.mla
    lens: dict[str, Any] = {}
    if info.zoom_step is not None:
        lens["zoomStep"] = info.zoom_step
    if info.focus_step is not None:
        lens["focusStep"] = info.focus_step
    if m.exit_pupil_z_m is not None:
        lens["exitPupilOffset"] = {"z": m.exit_pupil_z_m}
    sensor: dict[str, Any] = {"pixelPitch": m.pixel_pitch_m, "bitsPerPixel": info.raw.bits}
    if info.generation == "ILLUM":
        sensor.update(pixelWidth=info.raw.width, pixelHeight=info.raw.height)
    mla = {
        "tiling": m.tiling,
        "lensPitch": m.lens_pitch_m,
        "rotation": m.rotation_rad,
        "scaleFactor": {"x": m.scale_xy[0], "y": m.scale_xy[1]},
        "sensorOffset": dict(zip("xyz", m.sensor_offset_m, strict=True)),
        "config": "com.lytro.mla.synthetic",
    }
    return {"sensor": sensor, "lens": lens, "mla": mla}


def _upper_left_code(bayer: str) -> str:
    first = bayer[0].lower()
    if first != "g":
        return first
    return "gr" if bayer[1].upper() == "R" else "gb"
