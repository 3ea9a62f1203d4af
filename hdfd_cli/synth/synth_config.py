"""How ``hdfd synth`` builds a dataset (:class:`SynthConfig`) and the constants of the
recipe (split ids of the seeds, the kernel sizes drawn, the paper's disparity limit);
the recipe itself is described in :mod:`hdfd_cli.synth.datasets`.
"""

from __future__ import annotations

from dataclasses import dataclass

from hdfd_cli.synth.defocus import DEFAULT_VIEW_SPACING_PX

SPLIT_IDS = {"train": 0, "test": 1}


KERNEL_SIZES_PX = tuple(range(7, 24, 2))


DEFAULT_MAX_DISPARITY_PX = 100.0
"""The paper's frame filter (FlyingThings3D, 960 px wide): maximum disparity below this."""


@dataclass(frozen=True)
class SynthConfig:
    """How `synthesize` builds a dataset.

    Attributes:
        train, test: samples per split.
        seed: global seed (frame selection and every per-sample draw).
        workers: processes (1 = in-process).
        shard: ``(i, n)``: this run writes samples whose index ≡ i (mod n) of each split.
        overwrite: redo finished samples.
        preset: ``default`` (noise peak log-uniform 300–3000) or ``paper`` (peak 1000).
        noise: False builds the clean set (no Poisson noise anywhere).
        noise_peak: one photon peak for every sample (overrides ``preset``; e.g. a low
            peak builds a harder, noisier test set).
        focus_disparity_px: fixed focus disparity d_f, px (None: uniform per sample).
        max_kernel_px: fixed largest kernel diameter N, px (None: drawn from 7…23).
        aperture_k: fixed K, px of blur radius per px of |d − d_f| (None: from N); not
            together with ``max_kernel_px``.
        renderer: `hdfd_cli.synth.defocus.RENDERERS` name.
        view_spacing_px: lens-sample spacing of the virtual renderer.
        max_disparity_px: frames whose maximum disparity reaches this are skipped; None:
            `DEFAULT_MAX_DISPARITY_PX`, scaled by width/960 for procedural scenes (see
            `resolved_max_disparity_px`).
        frames_pass: FlyingThings3D render pass, ``clean`` or ``final``.
        scene_preset: procedural scene preset (`hdfd_cli.synth.scenes.PRESETS`).
        size: procedural frame size ``(width, height)`` px.
        bits: PNG bit depth of the written images.
    """

    train: int = 750
    test: int = 160
    seed: int = 0
    workers: int = 1
    shard: tuple[int, int] = (0, 1)
    overwrite: bool = False
    preset: str = "default"
    noise: bool = True
    noise_peak: float | None = None
    focus_disparity_px: float | None = None
    max_kernel_px: int | None = None
    aperture_k: float | None = None
    renderer: str = "virtual"
    view_spacing_px: float = DEFAULT_VIEW_SPACING_PX
    max_disparity_px: float | None = None
    frames_pass: str = "clean"
    scene_preset: str = "flying"
    size: tuple[int, int] = (960, 540)
    bits: int = 16

    def noise_peak_range(self) -> tuple[float, float] | None:
        """(low, high) photon peak, log-uniform; None without noise."""
        if not self.noise:
            return None
        if self.noise_peak is not None:
            return (float(self.noise_peak), float(self.noise_peak))
        return (1000.0, 1000.0) if self.preset == "paper" else (300.0, 3000.0)


def resolved_max_disparity_px(config: SynthConfig, procedural: bool) -> float:
    """The frame filter's limit (px): ``config.max_disparity_px``, or by default the paper's
    `DEFAULT_MAX_DISPARITY_PX`, for procedural scenes scaled to the frame width
    (``100 · width / 960``) so that small frames keep the paper's disparity-to-width ratio.
    """
    if config.max_disparity_px is not None:
        return float(config.max_disparity_px)
    if procedural:
        return DEFAULT_MAX_DISPARITY_PX * config.size[0] / 960.0
    return DEFAULT_MAX_DISPARITY_PX
