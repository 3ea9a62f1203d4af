"""The optics of a defocused image: in-focus disparity d_f and blur slope K.

Blur model (see `hdfd_cli.defocus`): a point at disparity ``d`` px (between the left and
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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hdfd_cli import io
from hdfd_cli.errors import InputError

META_KEYS = ("focus_disparity_px", "K")
OPTICS_MODES = ("auto", "estimate", "off")


def aperture_k_from_lens(focal_length_mm: float, f_number: float, baseline_mm: float) -> float:
    """K = f / (2·N·B): blur radius (px) per px of disparity from the focus plane.

    Raises:
        InputError: a value that is not positive and finite.
    """
    for name, value in (("focal length", focal_length_mm), ("f-number", f_number),
                        ("baseline", baseline_mm)):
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
            raise InputError(f"--optics must be one of {', '.join(OPTICS_MODES)}, got "
                             f"{self.mode!r}")
        if self.aperture_k is not None and not (math.isfinite(self.aperture_k)
                                                and self.aperture_k >= 0):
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


def triplet_optics(folder: Path, override: OpticsOverride | None = None) -> np.ndarray:
    """(d_f px, K) of a triplet as float32 (2,): flags, else ``meta.json``, else NaN.

    Raises:
        FormatError: ``meta.json`` exists but is not valid JSON.
    """
    override = override or OpticsOverride()
    if override.mode != "auto":
        return np.full(2, np.nan, dtype=np.float32)
    meta_path = Path(folder) / "meta.json"
    meta = io.read_json(meta_path) if meta_path.is_file() else {}
    recorded = optics_from_meta(meta)
    given = (override.focus_disparity_px, override.aperture_k)
    return np.asarray([g if g is not None else r for g, r in zip(given, recorded)],
                      dtype=np.float32)
