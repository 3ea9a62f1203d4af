"""The names each step accepts: one source for the library's checks and the CLI's choices.

Imports nothing (no torch, no numpy), so ``hdfd_cli.cli.app`` builds its ``click.Choice`` lists
from here and ``hdfd --help`` stays instant. The library modules re-export the tables they
check (``optics.OPTICS_MODES``, ``train.LR_SCHEDULES``...). The networks' names (archs,
presets, precisions) are in the torch-free ``hdfd_cli.models.names``.
"""

from __future__ import annotations

OPTICS_MODES: tuple[str, ...] = ("auto", "estimate", "off")
"""``--optics``: flags, else meta.json, else estimated; always estimated; none."""
RANGE_MODES: tuple[str, ...] = ("auto", "shared")
"""``infer --range`` besides LOW:HIGH: each map's own min..max, or shared by the run."""
SPLITS: tuple[str, ...] = ("train", "test")
"""Dataset splits (``synth`` writes them, ``evaluate --split`` picks one)."""
SYNTH_PRESETS: tuple[str, ...] = ("default", "paper")
"""``synth --preset``: the noise model."""
SYNTH_RENDERERS: tuple[str, ...] = ("virtual", "naive")
"""The defocus renderers ``synth`` offers (``defocus.RENDERERS`` also has a reference one)."""
FRAME_PASSES: tuple[str, ...] = ("clean", "final")
"""FlyingThings3D render passes."""
COLOR_MODES: tuple[str, ...] = ("srgb", "linear")
"""``lf-extract --color``: the encoding of the written PNGs."""
VIEW_AXES: tuple[str, ...] = ("sensor", "flipped")
"""``lf-extract --view-axes``: the order of the decoded views."""
PNG_BITS: tuple[str, ...] = ("8", "16")
"""PNG bits per channel of written triplets."""
CALIBRATION_UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}
"""``rectify --unit``: the calibration's length unit, in metres."""
BASELINES: tuple[str, ...] = ("sgbm", "classical")
"""Baseline methods (``baselines.build_baseline``)."""
AVERAGING_MODES: tuple[str, ...] = ("image", "pixel")
"""``evaluate --averaging``: per image then mean, or pooled over all pixels."""
REPORT_FORMATS: tuple[str, ...] = ("table", "json", "csv", "markdown")
"""``evaluate --format``."""
GUARD_MODES: tuple[str, ...] = ("sgm", "pick")
"""``infer``/``evaluate --guard-mode``: how a hybrid's guard combines the network and the
measurements (`hdfd_cli.methods.prior_sgm`, `hdfd_cli.methods.guard`)."""
FIGURE_LAYOUTS: tuple[str, ...] = ("wide", "tall")
"""``evaluate --figure-layout``: one row per triplet, or one column per triplet."""
LISTING_FORMATS: tuple[str, ...] = ("table", "json")
"""``models --format``."""
LR_SCHEDULES: tuple[str, ...] = ("constant", "cosine")
BN_MODES: tuple[str, ...] = ("batch", "sync", "frozen")
READOUT_INITS: tuple[str, ...] = ("mean", "he")
