"""Photometric matching of a defocused capture to its all-focus partner (``--match-exposure``).

Changing the aperture of a DSLR between the two left shots changes the light throughput, and
not uniformly: the paper's appendix notes a brightness mismatch that is worst near the image
borders (vignetting differs between apertures). The networks were trained on triplets whose
defocused image has exactly the brightness of the all-focus image, so the mismatch must be
removed before inference.

Model, in linear light: ``defocus(x, y, c) ≈ gain_c · field(x, y) · blur(allfocus)(x, y, c)``
with a per-channel global gain and a smooth, achromatic field ``exp(P(x, y))``, P a
polynomial of total degree ``degree`` in normalised coordinates (x, y ∈ [−1, 1]) with
P averaging 0 over the image. Blur conserves local mean brightness, so both images are
compared after a Gaussian smoothing of half a cell (σ = 0.5 · longest side / ``grid``) and
averaging over a coarse grid of cells (``grid`` cells along the longer side), which washes out
the blur difference. The default degree 4 holds the r² and r⁴ terms of a vignetting law.
Fit:

1. Cells that are too dark in the reference (mean < ``dark``) or touch clipped pixels
   (> ``bright`` in either image) are not used.
2. ``gain_c`` = median over used cells of the per-channel ratio defocus / reference (robust).
3. ``P`` is fitted by least squares to the log of the channel-averaged, gain-normalised
   ratio, twice re-fitted without the cells whose residual exceeds 3 robust sigmas
   (1.4826 · MAD, at least 0.005), so edges and small moving objects do not bend the field.

The corrected image is ``defocus / (gain_c · field)``, clipped to [0, 1]. No torch here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hdfd_cli.errors import InputError


@dataclass(frozen=True)
class ExposureConfig:
    """Parameters of the exposure match.

    Attributes:
        degree: total degree of the smooth log-field polynomial (0 = global gain only).
        grid: cells along the longer image side for the comparison.
        dark: reference cells darker than this (linear) are ignored.
        bright: pixels above this (linear) count as clipped; their cells are ignored.
        outlier_sigmas: residual cut-off of the robust re-fit, in robust sigmas.
    """

    degree: int = 4
    grid: int = 24
    dark: float = 0.01
    bright: float = 0.98
    outlier_sigmas: float = 3.0


@dataclass(frozen=True)
class ExposureFit:
    """The fitted correction: per-channel gains and the field polynomial.

    Attributes:
        gain: (3,) defocus / all-focus brightness ratio per RGB channel.
        coefficients: polynomial coefficients of log(field), order of :func:`_monomials`.
        degree: polynomial degree.
        cells_used: cells that entered the final fit.
        field_min, field_max: extremes of the field over the image.
    """

    gain: tuple[float, float, float]
    coefficients: tuple[float, ...]
    degree: int
    cells_used: int
    field_min: float
    field_max: float

    def as_dict(self) -> dict:
        """JSON-ready form (for sidecars)."""
        return {
            "gain_rgb": list(self.gain),
            "field_degree": self.degree,
            "field_coefficients": list(self.coefficients),
            "field_range": [self.field_min, self.field_max],
            "cells_used": self.cells_used,
        }


def match_exposure(
    defocus_linear: np.ndarray,
    reference_linear: np.ndarray,
    config: ExposureConfig = ExposureConfig(),
) -> tuple[np.ndarray, ExposureFit]:
    """Normalise a defocused image photometrically to the all-focus reference.

    Args:
        defocus_linear: float32 (H, W, 3) linear RGB in [0, 1].
        reference_linear: float32 (H, W, 3) linear RGB in [0, 1], same size.
        config: fit parameters.

    Returns:
        The corrected defocused image, float32 (H, W, 3) linear in [0, 1], and the fit.

    Raises:
        InputError: sizes differ, or too few usable cells (image nearly black or clipped).
    """
    if defocus_linear.shape != reference_linear.shape:
        raise InputError(
            f"match-exposure: defocus {defocus_linear.shape} and all-focus "
            f"{reference_linear.shape} differ in size"
        )
    h, w = defocus_linear.shape[:2]
    ratio, usable, ys, xs = _cell_ratios(defocus_linear, reference_linear, config)
    n_terms = len(_monomials(np.zeros(1), np.zeros(1), config.degree))
    if usable.sum() < max(4, 2 * n_terms):
        raise InputError(
            f"match-exposure: only {int(usable.sum())} usable cells (image too "
            "dark or clipped); cannot estimate the brightness difference"
        )
    gain = np.median(ratio[usable], axis=0)
    log_residual = np.log(np.mean(ratio / gain, axis=1))
    coeffs, used = _robust_poly_fit(xs[usable], ys[usable], log_residual[usable], config)
    log_field = _log_field(h, w, coeffs, config.degree)
    mean_log = float(log_field.mean())
    log_field -= mean_log
    gain = gain * np.exp(mean_log)
    coeffs = coeffs.copy()
    coeffs[0] -= mean_log
    field = np.exp(log_field).astype(np.float32)
    corrected = defocus_linear / (field[:, :, None] * gain[None, None, :].astype(np.float32))
    fit = ExposureFit(
        gain=tuple(float(g) for g in gain),
        coefficients=tuple(float(c) for c in coeffs),
        degree=config.degree,
        cells_used=used,
        field_min=float(field.min()),
        field_max=float(field.max()),
    )
    return np.clip(corrected, 0.0, 1.0).astype(np.float32), fit


def _cell_ratios(defocus, reference, config: ExposureConfig):
    """Per-cell mean ratios (N, 3), usable mask (N,), cell centres y, x in [−1, 1]."""
    import cv2

    h, w = defocus.shape[:2]
    scale = config.grid / max(h, w)
    gw, gh = max(2, round(w * scale)), max(2, round(h * scale))
    area = cv2.INTER_AREA
    sigma_px = 0.5 * max(h, w) / config.grid  # half a cell: swamps the unknown defocus blur
    smooth = [
        cv2.GaussianBlur(im.astype(np.float32), (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
        for im in (defocus, reference)
    ]
    d_cells = cv2.resize(smooth[0], (gw, gh), interpolation=area)
    r_cells = cv2.resize(smooth[1], (gw, gh), interpolation=area)
    clipped = (defocus.max(axis=2) > config.bright) | (reference.max(axis=2) > config.bright)
    clip_cells = cv2.resize(clipped.astype(np.float32), (gw, gh), interpolation=area)
    usable = (r_cells.min(axis=2) > config.dark) & (d_cells.min(axis=2) > 0) & (clip_cells == 0)
    ratio = d_cells / np.maximum(r_cells, 1e-12)
    ys, xs = np.meshgrid(
        (np.arange(gh) + 0.5) / gh * 2 - 1, (np.arange(gw) + 0.5) / gw * 2 - 1, indexing="ij"
    )
    return ratio.reshape(-1, 3), usable.ravel(), ys.ravel(), xs.ravel()


def _monomials(x: np.ndarray, y: np.ndarray, degree: int) -> np.ndarray:
    """Columns x^i y^j for i + j ≤ degree, constant first: (N, n_terms)."""
    terms = [x**i * y ** (total - i) for total in range(degree + 1) for i in range(total + 1)]
    return np.stack(terms, axis=1)


def _robust_poly_fit(x, y, values, config: ExposureConfig) -> tuple[np.ndarray, int]:
    """Least squares, then two re-fits without > ``outlier_sigmas`` residuals."""
    design = _monomials(x, y, config.degree)
    keep = np.ones(values.shape, bool)
    coeffs = np.zeros(design.shape[1])
    for _ in range(3):
        coeffs = np.linalg.lstsq(design[keep], values[keep], rcond=None)[0]
        residual = values - design @ coeffs
        sigma = 1.4826 * np.median(np.abs(residual[keep] - np.median(residual[keep])))
        new_keep = np.abs(residual) <= config.outlier_sigmas * max(sigma, 0.005)
        if new_keep.sum() < design.shape[1] or (new_keep == keep).all():
            break
        keep = new_keep
    return coeffs, int(keep.sum())


def _log_field(h: int, w: int, coeffs: np.ndarray, degree: int) -> np.ndarray:
    """Evaluate the polynomial at every pixel centre: float64 (H, W)."""
    y = (np.arange(h) + 0.5) / h * 2 - 1
    x = (np.arange(w) + 0.5) / w * 2 - 1
    out = np.zeros((h, w))
    col = 0
    for total in range(degree + 1):
        for i in range(total + 1):
            out += coeffs[col] * np.outer(y ** (total - i), x**i)
            col += 1
    return out
