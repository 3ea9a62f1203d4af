"""The optics of a defocused image: in-focus disparity d_f and blur slope K.

Blur model (see `hdfd_cli.synth.defocus`): a point at disparity ``d`` px (between the left and
right views) images in the defocused left view as a disk of radius ``K·|d − d_f|`` px.

Where they come from, first match wins:

1. the command line (``--focus-disparity``, ``--aperture-k``, or K from a DSLR's lens:
   ``--focal-length-mm``, ``--f-number`` and ``--baseline-mm``);
2. the triplet's ``meta.json`` (``focus_disparity_px``, ``K``: written by ``hdfd synth``
   and ``hdfd lf-extract``);
3. neither: HybridNet estimates them from the triplet itself (`hdfd_cli.models.hybrid`).

``--optics estimate`` ignores 1 and 2 and always estimates; ``--optics off`` gives the
network no optics and no estimate, so its defocus evidence volume stays empty (the
stereo-only ablation).

Thin lens: with focal length f, f-number N (aperture diameter A = f/N) and stereo baseline
B, disparity is ``d = f·B/(Z·p)`` and the blur circle's diameter on the sensor is
``A·f·|1/Z − 1/Z_f|``; in px that is ``(A/B)·|d − d_f|``, so the radius is ``K·|d − d_f|``
with ``K = f / (2·N·B)`` (f and B in one unit). Example: 50 mm at f/2 on a 100 mm
baseline gives K = 0.125.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import io
from hdfd_cli.choices import OPTICS_MODES as OPTICS_MODES
from hdfd_cli.errors import InputError

OPTICS_KEY = "optics"
"""The name of a triplet's optics among a method's inputs and a training batch's arrays."""
META_KEYS = ("focus_disparity_px", "K")
GIVEN, META, ESTIMATED = "command line", "meta.json", "estimated"
"""Where an optics value came from (`Optics.source` joins those of d_f and K with ``+``)."""


@dataclass(frozen=True)
class Optics:
    """The optics of one triplet's defocused image, and where they came from.

    Attributes:
        focus_disparity_px: in-focus disparity d_f, px (None: unknown).
        k: K, px of blur radius per px of |d − d_f| (None: unknown).
        source: where the known values came from: ``command line``, ``meta.json`` or
            ``estimated``, joined with ``+`` when d_f and K came from different places
            (``meta.json+estimated``); ``none`` when neither is known, ``off`` when the
            optics were switched off (``--optics off``).
        confidence: how well the optics explain the defocused image's blur, when measured:
            the stereo guard's blur agreement (`methods.guard.blur_agreement`, the share of
            checked pixels whose stated blur fits better than none), None when not measured.
    """

    focus_disparity_px: float | None = None
    k: float | None = None
    source: str = "none"
    confidence: float | None = None

    @property
    def complete(self) -> bool:
        """Both d_f and K are known."""
        return self.focus_disparity_px is not None and self.k is not None

    def as_array(self) -> np.ndarray:
        """(d_f px, K) float32 (2,), NaN where unknown (the network's input row)."""
        return np.asarray(
            [math.nan if v is None else v for v in (self.focus_disparity_px, self.k)],
            dtype=np.float32,
        )

    @classmethod
    def from_array(cls, values: Any, source: str = GIVEN) -> Optics:
        """Optics from a (d_f, K) pair with NaN (or None) where unknown."""
        if values is None:
            return cls()
        if isinstance(values, Optics):
            return values
        d_f, k = (
            None if v is None or not math.isfinite(float(v)) else float(v)
            for v in np.asarray(values, dtype=np.float64).reshape(2).tolist()
        )
        known = d_f is not None or k is not None
        return cls(d_f, k, source if known else "none")

    def filled(self, estimate: Any) -> Optics:
        """These optics with their unknown values taken from an estimated (d_f, K) row
        (NaN: not estimated); unchanged when nothing new is finite."""
        values = np.asarray(estimate, dtype=np.float64).reshape(2).tolist()
        d_f, k = self.focus_disparity_px, self.k
        origins = list(_origins(self))
        new = [
            None if known is not None or not math.isfinite(v) else float(v)
            for known, v in zip((d_f, k), values)
        ]
        if all(v is None for v in new):
            return self
        d_f = d_f if new[0] is None else new[0]
        k = k if new[1] is None else new[1]
        origins = [o if n is None else ESTIMATED for o, n in zip(origins, new)]
        return replace(self, focus_disparity_px=d_f, k=k, source=_join(origins))

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: ``focus_disparity_px``, ``K`` (None: unknown), ``source``, ``confidence``."""
        return {
            "focus_disparity_px": self.focus_disparity_px,
            "K": self.k,
            "source": self.source,
            "confidence": self.confidence,
        }


def _origins(optics: Optics) -> tuple[str | None, str | None]:
    """The origin of d_f and of K (None: unknown), from ``source``."""
    parts = optics.source.split("+")
    known = (optics.focus_disparity_px is not None, optics.k is not None)
    focus_origin, k_origin = parts if len(parts) == 2 else (parts[0], parts[0])
    return (focus_origin if known[0] else None, k_origin if known[1] else None)


def _join(origins) -> str:
    named = [o for o in origins if o is not None]
    if not named:
        return "none"
    if len(set(named)) == 1:
        return named[0]
    return "+".join(o or "none" for o in origins)


def aperture_k_from_lens(focal_length_mm: float, f_number: float, baseline_mm: float) -> float:
    """K = f / (2·N·B): blur radius (px) per px of disparity from the focus plane.

    Raises:
        InputError: a value that is not positive and finite.
    """
    for name, value in (
        ("focal length", focal_length_mm),
        ("f-number", f_number),
        ("baseline", baseline_mm),
    ):
        if not (math.isfinite(value) and value > 0):
            raise InputError(f"{name} must be positive, got {value}")
    return focal_length_mm / (2.0 * f_number * baseline_mm)


@dataclass(frozen=True)
class OpticsOverride:
    """Optics given on the command line; None fields fall back to ``meta.json``.

    Attributes:
        focus_disparity_px: in-focus disparity d_f of the defocused image, px.
        aperture_k: K, px of blur radius per px of |d − d_f|.
        mode: ``auto`` (flags, meta.json, else estimated), ``estimate`` (always estimated)
            or ``off`` (none, and no estimate).
    """

    focus_disparity_px: float | None = None
    aperture_k: float | None = None
    mode: str = "auto"

    def __post_init__(self) -> None:
        if self.mode not in OPTICS_MODES:
            raise InputError(
                f"--optics must be one of {', '.join(OPTICS_MODES)}, got {self.mode!r}"
            )
        if self.aperture_k is not None and not (
            math.isfinite(self.aperture_k) and self.aperture_k >= 0
        ):
            raise InputError(f"--aperture-k must be >= 0, got {self.aperture_k}")
        if self.focus_disparity_px is not None and not math.isfinite(self.focus_disparity_px):
            raise InputError(f"--focus-disparity must be finite, got {self.focus_disparity_px}")


def _meta_value(meta: object, key: str) -> float:
    value = meta.get(key) if isinstance(meta, dict) else None
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    return float(value) if math.isfinite(value) else math.nan


def optics_from_meta(meta: object) -> np.ndarray:
    """(d_f px, K) recorded in a parsed ``meta.json`` as float32 (2,); NaN where absent."""
    return np.asarray([_meta_value(meta, key) for key in META_KEYS], dtype=np.float32)


def resolve_optics(
    meta: Mapping[str, Any] | None, override: OpticsOverride | None = None
) -> Optics:
    """A triplet's optics from its parsed ``meta.json`` and the command line: each of d_f
    and K from the flags, else ``meta.json``, else unknown (to be estimated)."""
    override = override or OpticsOverride()
    if override.mode == "off":
        return Optics(source="off")
    if override.mode == "estimate":
        return Optics()
    recorded = optics_from_meta(dict(meta or {})).tolist()
    given = (override.focus_disparity_px, override.aperture_k)
    values: list[float | None] = []
    origins: list[str | None] = []
    for flag, stored in zip(given, recorded):
        if flag is not None:
            values.append(float(np.float32(flag)))
            origins.append(GIVEN)
        elif math.isfinite(stored):
            values.append(float(stored))
            origins.append(META)
        else:
            values.append(None)
            origins.append(None)
    return Optics(values[0], values[1], _join(origins))


def read_meta(folder: Path) -> dict[str, Any]:
    """A triplet's parsed ``meta.json`` ({} when absent).

    Raises:
        FormatError: ``meta.json`` exists but is not valid JSON.
    """
    meta_path = Path(folder) / "meta.json"
    meta = io.read_json(meta_path) if meta_path.is_file() else {}
    return meta if isinstance(meta, dict) else {}


def triplet_optics(folder: Path, override: OpticsOverride | None = None) -> np.ndarray:
    """(d_f px, K) of a triplet as float32 (2,): flags, else ``meta.json``, else NaN (reads
    ``meta.json``; with the file already read, use `resolve_optics`).

    Raises:
        FormatError: ``meta.json`` exists but is not valid JSON.
    """
    return resolve_optics(read_meta(folder), override).as_array()
