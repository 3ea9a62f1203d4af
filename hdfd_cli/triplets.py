"""The owner of a triplet read for a method: its images (sRGB-encoded, RAW ones converted,
exposure matched on request), ground truth, the files they came from, its ``meta.json``
(read once, with the images) and its optics (`hdfd_cli.optics.Optics`).

``infer``, ``evaluate`` and the examples read triplets through :func:`load_triplet`; the
on-disk layout and the decoding are ``hdfd_cli.io``'s (``io.read_triplet``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import io
from hdfd_cli.color import linear_to_srgb, srgb_to_linear
from hdfd_cli.exposure import ExposureConfig, match_exposure
from hdfd_cli.optics import OPTICS_KEY, Optics, OpticsOverride, resolve_optics


@dataclass
class Triplet:
    """A triplet read for a method: its images, ground truth, ``meta.json`` and optics.

    Attributes:
        path: the triplet folder.
        images: name → float32 (H, W, 3) sRGB-encoded RGB in [0, 1].
        image_paths: name → the file each image was read from (None: not recorded).
        ground_truth_px: float32 (H, W) when loaded with ``need_disparity``, else None.
        exposure: the exposure fit (JSON-ready) when ``match_exposure`` ran.
        linear_inputs: names of the images that were read linear (RAW).
        camera: the rectified camera (``steps.rectify.RectifiedCamera``) when depth is
            written.
        optics: for models that use optics: the optics known before the run (flags, else
            ``meta.json``), and after it the optics the model used (estimates filled in).
        meta: the parsed ``meta.json`` ({} when absent), read once with the images.
        guard: the stereo guard's summary of this triplet's prediction (JSON-ready; None
            when no guard ran).
    """

    path: Path
    images: dict[str, np.ndarray]
    ground_truth_px: np.ndarray | None = None
    exposure: dict[str, Any] | None = None
    linear_inputs: tuple[str, ...] = ()
    camera: Any = None
    optics: Optics | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    image_paths: dict[str, Path] | None = None
    guard: dict[str, Any] | None = None

    def method_inputs(self) -> dict[str, Any]:
        """What a method's ``predict`` takes: the images, and the optics when known."""
        if self.optics is None:
            return self.images
        return {**self.images, OPTICS_KEY: self.optics}

    def with_optics(self, override: OpticsOverride | None) -> Triplet:
        """This triplet with its optics from the flags and its ``meta.json``."""
        return dataclasses.replace(self, optics=resolve_optics(self.meta, override))

    @property
    def size_hw(self) -> tuple[int, int]:
        """(H, W) of the images."""
        first = next(iter(self.images.values()))
        return first.shape[0], first.shape[1]


def load_triplet(
    folder: Path,
    inputs: Sequence[str],
    match_exposure_first: bool = False,
    need_disparity: bool = False,
    ground_truth_px: np.ndarray | None = None,
) -> Triplet:
    """Read the images ``inputs`` of a triplet, sRGB-encode RAW ones, match exposure.

    With ``match_exposure_first`` and a defocused image among ``inputs``, the left image is
    read too (as the reference) and the defocused image is normalised to it in linear light.
    The ground truth ``disparity.pfm`` is read (and checked) only with ``need_disparity``;
    ``ground_truth_px``, when given, is that file already read (``io.read_ground_truth``).

    Raises:
        InputError: missing image, sizes differ, missing ground truth when needed.
        FormatError: undecodable file.
    """
    wanted = list(inputs)
    matching = match_exposure_first and "defocus" in wanted
    if matching and "left" not in wanted:
        wanted.append("left")
    found = {n: io.find_image(folder, n) for n in wanted}
    triplet = io.read_triplet(
        folder,
        images=wanted,
        need_disparity=need_disparity,
        read_disparity=need_disparity,
        ground_truth_px=ground_truth_px,
    )
    paths = {n: p for n, p in found.items() if p is not None}  # read_triplet found them all
    linear = tuple(n for n in wanted if paths[n].suffix.lower() in io.RAW_SUFFIXES)
    images = {n: triplet.image(n) for n in wanted}
    fit = None
    if matching:
        images["defocus"], fit = _matched_defocus(images, linear)
    for name in linear:
        images[name] = np.clip(linear_to_srgb(images[name]), 0, 1).astype(np.float32)
    selected = {n: np.ascontiguousarray(images[n], dtype=np.float32) for n in inputs}
    return Triplet(
        folder,
        selected,
        triplet.disparity,
        fit,
        linear,
        meta=triplet.meta,
        image_paths={n: paths[n] for n in inputs},
    )


def _matched_defocus(images: dict[str, np.ndarray], linear: tuple[str, ...]):
    """The defocused image normalised to the left one; same encoding as it came in."""

    def to_linear(name):
        return images[name] if name in linear else srgb_to_linear(images[name])

    corrected, fit = match_exposure(to_linear("defocus"), to_linear("left"), ExposureConfig())
    if "defocus" not in linear:
        corrected = np.clip(linear_to_srgb(corrected), 0, 1).astype(np.float32)
    return corrected, fit.as_dict()
