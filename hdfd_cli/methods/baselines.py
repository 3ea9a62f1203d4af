"""Classical baselines behind the same "method" interface as a trained model.

A *method* has a ``name``, the triplet images it ``inputs`` (from ``"defocus"``, ``"left"``,
``"right"``), ``predict(images) -> disparity`` for one triplet, and ``describe()`` returning
its parameters for reports. ``hdfd_cli.methods.model`` wraps checkpoints in the same interface, so
``hdfd evaluate`` scores baselines and networks side by side.

OpenCV StereoSGBM, as run here (:class:`SGBMBaseline`):

* Input: the all-focus stereo pair, quantised to 8 bits, three channels (colour SGBM).
* Search range: disparities 0 … ``num_disparities − 1`` with ``num_disparities`` the smallest
  multiple of 16 above ``max_disparity_px``. ``hdfd evaluate`` sets ``max_disparity_px`` from
  the data: the largest finite ground-truth disparity of the test set (or the
  ``--max-disparity`` cap when smaller), as Middlebury hands ``ndisp`` to every method.
* Parameters (OpenCV's documented guidance): ``blockSize`` 5, ``P1 = 8·3·5²``,
  ``P2 = 32·3·5²``, ``uniquenessRatio`` 10, ``speckleWindowSize`` 100, ``speckleRange`` 2,
  ``disp12MaxDiff`` 1, ``preFilterCap`` 63, mode ``SGBM_3WAY``.
* Left border: SGBM cannot match the leftmost ``num_disparities`` columns, so both images are
  padded on the left by that many replicated columns and the result is cropped back.
* Holes (pixels SGBM marks invalid: occlusions, uniqueness and left-right check failures,
  speckles) are filled by the *background rule* of the KITTI devkit: along each row, a hole
  takes the smaller of the nearest valid disparities to its left and right (one side when the
  other has none); a row without any valid pixel takes the image's smallest valid disparity;
  an image without any takes 0. The fraction SGBM left valid is ``last_valid_fraction``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from hdfd_cli.choices import BASELINES as BASELINES
from hdfd_cli.errors import InputError

if TYPE_CHECKING:
    from hdfd_cli.optics import Optics
from hdfd_cli.search_range import searched_range_px
from hdfd_cli.sgbm import fill_holes_background as fill_holes_background
from hdfd_cli.sgbm import run_sgbm as run_sgbm
from hdfd_cli.sgbm import sgbm_num_disparities as sgbm_num_disparities
from hdfd_cli.sgbm import to_uint8 as to_uint8

DEFAULT_MAX_DISPARITY_PX = 127.0
"""Search range of SGBM when nothing better is known (128 disparities)."""


class Method(Protocol):
    """What ``hdfd evaluate`` scores: a model or a baseline (each a dataclass, so that a copy
    under another name is ``dataclasses.replace(method, name=...)``)."""

    __dataclass_fields__: ClassVar[dict[str, Any]]
    name: str
    inputs: tuple[str, ...]

    def predict(self, images: dict[str, np.ndarray]) -> np.ndarray:
        """images: name → float32 (H, W, 3) RGB in [0, 1]; returns float32 (H, W) px."""
        ...

    def describe(self) -> dict[str, Any]:
        """JSON-ready parameters for reports."""
        ...


class OpticsMethod(Method, Protocol):
    """A method that takes each triplet's optics (``uses_optics`` true): the hybrid network,
    the classical hybrid."""

    uses_optics: bool

    def predict_with_optics(
        self, batch: Sequence[dict[str, Any]], optics: list[Optics]
    ) -> list[tuple[np.ndarray, Optics | None]]:
        """One disparity per triplet, with the optics the method used."""
        ...


@dataclass
class SGBMBaseline:
    """OpenCV StereoSGBM with the documented parameters and hole filling (see module doc).

    Attributes:
        max_disparity_px: the largest disparity to search, px; None = "from the data"
            (``hdfd evaluate`` fills it in; ``DEFAULT_MAX_DISPARITY_PX`` when run alone).
        block_size: matching block size (odd).
    """

    max_disparity_px: float | None = None
    block_size: int = 5
    name: str = "sgbm"
    inputs: tuple[str, ...] = ("left", "right")
    last_valid_fraction: float = field(default=float("nan"), compare=False)

    @property
    def num_disparities(self) -> int:
        """Smallest multiple of 16 strictly above ``max_disparity_px`` (at least 16)."""
        top = DEFAULT_MAX_DISPARITY_PX if self.max_disparity_px is None else self.max_disparity_px
        return sgbm_num_disparities(top)

    def describe(self) -> dict[str, Any]:
        """Parameters as run, for reports."""
        return {
            "kind": "baseline",
            "algorithm": "OpenCV StereoSGBM (SGBM_3WAY), colour, 8-bit input",
            "max_disparity_px": self.max_disparity_px,
            "num_disparities": self.num_disparities,
            "block_size": self.block_size,
            "P1": 8 * 3 * self.block_size**2,
            "P2": 32 * 3 * self.block_size**2,
            "uniqueness_ratio": 10,
            "speckle_window_size": 100,
            "speckle_range": 2,
            "disp12_max_diff": 1,
            "pre_filter_cap": 63,
            "left_padding": "num_disparities replicated columns, cropped back",
            "hole_filling": "row-wise min of nearest valid left/right (KITTI background rule)",
        }

    def predict(self, images: dict[str, np.ndarray]) -> np.ndarray:
        """Disparity of the left view, float32 (H, W) px, holes filled.

        Raises:
            InputError: the left or right image is missing or their sizes differ.
        """
        left, right = _stereo_pair(images)
        top = DEFAULT_MAX_DISPARITY_PX if self.max_disparity_px is None else self.max_disparity_px
        count = sgbm_num_disparities(searched_range_px(top, left.shape[1]))
        raw = run_sgbm(to_uint8(left), to_uint8(right), count, self.block_size)
        valid = raw >= 0
        self.last_valid_fraction = float(valid.mean())
        disparity = raw.astype(np.float32) / 16.0
        return fill_holes_background(disparity, valid)


def build_baseline(name: str, max_disparity_px: float | None = None) -> Method:
    """Return the baseline called ``name`` (one of ``BASELINES``).

    Raises:
        InputError: unknown name.
    """
    if name == "classical":
        from hdfd_cli.methods.classical import ClassicalHybrid

        return ClassicalHybrid(max_disparity_px=max_disparity_px)
    if name != "sgbm":
        raise InputError(f"unknown baseline {name!r}; available: {', '.join(BASELINES)}")
    return SGBMBaseline(max_disparity_px=max_disparity_px)


def _stereo_pair(images: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    missing = [n for n in ("left", "right") if images.get(n) is None]
    if missing:
        raise InputError(f"SGBM needs the left and right images; missing {', '.join(missing)}")
    left, right = images["left"], images["right"]
    if left.shape != right.shape:
        raise InputError(f"SGBM: left {left.shape} and right {right.shape} differ in size")
    return left, right
