"""The commands that make triplets: ``synth`` (rendered), ``lf-extract`` (Lytro captures)
and ``rectify`` (a calibrated DSLR pair)."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import click

from hdfd_cli import choices
from hdfd_cli.cli.options import (
    AppState,
    FiniteFloatRange,
    parse_size,
    pass_state,
)
from hdfd_cli.limits import NOISE_PEAK_PHOTONS


def _parse_size(value: str) -> tuple[int, int]:
    return parse_size(value, "--size", minimum=16)


def _parse_shard(value: str) -> tuple[int, int]:
    try:
        index, count = (int(v) for v in value.split("/"))
    except ValueError:
        raise click.BadParameter(f"expected i/n, got {value!r}") from None
    if count < 1 or not 0 <= index < count:
        raise click.BadParameter(f"need 0 <= i < n, got {value!r}")
    return index, count


@click.command("synth")
@click.option(
    "--root",
    type=click.Path(exists=True, file_okay=False),
    default=None,
    help="FlyingThings3D (full or subset) or Middlebury 2014 tree.",
)
@click.option("--procedural", is_flag=True, help="Use the built-in procedural scenes.")
@click.option(
    "--image",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="One all-focus image to defocus (with --disparity).",
)
@click.option(
    "--disparity",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Disparity of --image (PFM or 16-bit disparity PNG).",
)
@click.option(
    "--focus-disparity",
    type=FiniteFloatRange(),
    default=None,
    help="Sharp disparity, px (a dataset: fixed for every sample instead of drawn).",
)
@click.option(
    "--max-kernel",
    type=click.IntRange(min=1),
    default=None,
    help="Largest kernel diameter N, px (r_max = (N-1)/2; a dataset: fixed N "
    "instead of drawn from 7-23).",
)
@click.option(
    "--aperture-k",
    type=FiniteFloatRange(min=0),
    default=None,
    help="A dataset with fixed optics: blur radius r = K x |d - focus| px "
    "(instead of K from N per sample).",
)
@click.option(
    "--noise-peak",
    type=FiniteFloatRange(*NOISE_PEAK_PHOTONS),
    default=None,
    help="Poisson photon peak at white: for --image (default: no noise), or one "
    "peak for every sample of a dataset (default: see --preset).",
)
@click.option("--out", required=True, type=click.Path(), help="Dataset folder or image path.")
@click.option(
    "--train",
    "n_train",
    type=click.IntRange(min=0),
    default=750,
    help="Training samples (drawn from TRAIN).",
)
@click.option(
    "--test",
    "n_test",
    type=click.IntRange(min=0),
    default=160,
    help="Test samples (drawn from TEST).",
)
@click.option(
    "--seed", type=int, default=0, help="Selection and per-sample seed (same seed, same bytes)."
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=1,
    help="Processes; the output does not depend on it.",
)
@click.option("--shard", default="0/1", help="i/n: write every n-th sample from i.")
@click.option("--overwrite", is_flag=True, help="Redo finished samples.")
@click.option(
    "--preset",
    type=click.Choice(choices.SYNTH_PRESETS),
    default="default",
    help="paper: noise peak 1000 photons (default: log-uniform 300-3000).",
)
@click.option("--no-noise", is_flag=True, help="Clean set: no Poisson noise.")
@click.option(
    "--renderer",
    type=click.Choice(choices.SYNTH_RENDERERS),
    default="virtual",
    help="virtual: occlusion-aware light-field rendering; naive: per-pixel gather.",
)
@click.option(
    "--max-disparity",
    type=FiniteFloatRange(min=0, min_open=True),
    default=None,
    metavar="FLOAT",
    help="Skip frames whose maximum disparity reaches this, px [default: 100; "
    "procedural: 100 x width/960]. Procedural scenes stay below 0.96 x this.",
)
@click.option(
    "--pass",
    "frames_pass",
    type=click.Choice(choices.FRAME_PASSES),
    default="clean",
    help="FlyingThings3D render pass.",
)
@click.option("--scene-preset", default="flying", help="Procedural scene preset.")
@click.option("--size", default="960x540", help="Procedural frame size WxH.")
@pass_state
def synth_command(
    state: AppState,
    root,
    procedural,
    image,
    disparity,
    focus_disparity,
    max_kernel,
    aperture_k,
    noise_peak,
    out,
    n_train,
    n_test,
    seed,
    workers,
    shard,
    overwrite,
    preset,
    no_noise,
    renderer,
    max_disparity,
    frames_pass,
    scene_preset,
    size,
) -> None:
    """Synthesize defocused triplets (stereo pair + defocused left view + disparity).

    \b
    hdfd synth --root FlyingThings3D/ --out data/          # paper recipe, 750/160
    hdfd synth --procedural --out data/ --size 480x270     # built-in scenes
    hdfd synth --procedural --out cam/ --focus-disparity 0 --aperture-k 0.25   # one camera
    hdfd synth --image L.png --disparity D.pfm --focus-disparity 30 --max-kernel 15 --out X.png
    """
    modes = sum([root is not None, procedural, image is not None])
    if modes != 1:
        raise click.UsageError("give exactly one of --root, --procedural or --image")
    if image is not None:
        if disparity is None or focus_disparity is None or max_kernel is None:
            raise click.UsageError("--image needs --disparity, --focus-disparity, --max-kernel")
        if aperture_k is not None:
            raise click.UsageError("--aperture-k is for datasets; --image takes --max-kernel")
        from hdfd_cli.synth.datasets import synthesize_image

        peak = None if no_noise else noise_peak
        path = synthesize_image(
            image,
            disparity,
            out,
            focus_disparity,
            max_kernel,
            noise_peak=peak,
            seed=seed,
            renderer=renderer,
        )
        click.echo(str(path))
        return
    from hdfd_cli.synth.datasets import SynthConfig, synthesize

    config = SynthConfig(
        train=n_train,
        test=n_test,
        seed=seed,
        workers=workers,
        shard=_parse_shard(shard),
        overwrite=overwrite,
        preset=preset,
        noise=not no_noise,
        noise_peak=noise_peak,
        focus_disparity_px=focus_disparity,
        max_kernel_px=max_kernel,
        aperture_k=aperture_k,
        renderer=renderer,
        max_disparity_px=max_disparity,
        frames_pass=frames_pass,
        scene_preset=scene_preset,
        size=_parse_size(size),
    )
    summary = synthesize(root, out, config, progress=state.show_progress)
    for split, reasons in summary.skipped.items():
        for reason, count in reasons.items():
            click.echo(f"hdfd: {split}: skipped {count} frames ({reason})", err=True)
    if summary.manifest is None:
        click.echo("hdfd: dataset incomplete (other shards pending); no manifest yet", err=True)
    click.echo(str(summary.out))


@click.command("lf-extract")
@click.argument("left", type=click.Path(exists=True, dir_okay=False))
@click.argument("right", required=False, type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False),
    help="Output folder (the triplet).",
)
@click.option(
    "--white-left",
    type=click.Path(exists=True),
    help="White image of the left camera: MOD_*.RAW(+.TXT), white LFP, Desktop export.",
)
@click.option(
    "--white-right",
    type=click.Path(exists=True),
    help="White image of the right camera (same forms).",
)
@click.option(
    "--calibration",
    multiple=True,
    type=click.Path(exists=True),
    help="Calibration folder (or a folder of them / of tars), data.C.0 archive or "
    "caldata-<serial>.tar; repeat for one per camera. The white image matching each "
    "capture's serial, zoom and focus is chosen.",
)
@click.option(
    "--refocus-disparity",
    default="auto",
    show_default=True,
    help="In-focus disparity of the defocused image, px per view, or 'auto'.",
)
@click.option(
    "--aperture",
    "aperture_views",
    type=FiniteFloatRange(min=1),
    default=None,
    help="Radius of the disk of views averaged (views) [default: all valid views].",
)
@click.option(
    "--views",
    "n_views",
    type=click.IntRange(3, 31),
    default=None,
    help="Views per axis [default: 11 on the F01, 15 on the Illum].",
)
@click.option(
    "--view-disparity-ratio",
    type=FiniteFloatRange(-10, 10),
    default=None,
    help="Per-view disparity per px of stereo disparity of the rig (view baseline / stereo "
    "baseline), either sign, not 0 [default: fitted on the pair].",
)
@click.option(
    "--view-axes",
    type=click.Choice(choices.VIEW_AXES),
    default="sensor",
    show_default=True,
    help="View order: sensor (LF Toolbox's: u, v grow with the sample's offset on the "
    "sensor) or flipped (both reversed); per-view disparities follow it.",
)
@click.option(
    "--force",
    is_flag=True,
    help="Use a white image whose lenslet lattice disagrees with the capture (warn, not refuse).",
)
@click.option(
    "--max-input-gib",
    type=FiniteFloatRange(min=0, min_open=True, max=2.0**20),  # up to 1 PiB: bytes fit an int64
    default=1.0,
    show_default=True,
    help="Largest Lytro file or calibration-archive member read.",
)
@click.option(
    "--color",
    type=click.Choice(choices.COLOR_MODES),
    default="srgb",
    show_default=True,
    help="srgb: clipped, sRGB-encoded PNGs. linear: 16-bit linear PNGs (value/65535*4), "
    "highlights kept, for your own grading.",
)
@click.option("--save-lightfield", is_flag=True, help="Also write views.png and lightfield.npy.")
@click.option("--eslf", is_flag=True, help="Also write lightfield.eslf.png (ESLF mosaic).")
@click.option(
    "--bits", type=click.Choice(choices.PNG_BITS), default="16", help="PNG bits per channel."
)
@click.option("--overwrite", is_flag=True, help="Redo a complete output folder.")
@pass_state
def lf_extract(
    state: AppState,
    left: str,
    right: str | None,
    out_dir: str,
    white_left,
    white_right,
    calibration,
    refocus_disparity: str,
    aperture_views,
    n_views,
    view_disparity_ratio,
    view_axes: str,
    force: bool,
    max_input_gib: float,
    color: str,
    save_lightfield: bool,
    eslf: bool,
    bits: str,
    overwrite: bool,
) -> None:
    """Decode Lytro captures (F01 .lfp, Illum .lfr/.lfp) into a triplet.

    LEFT and RIGHT are captures from two positions: their central sub-aperture views become
    left.png and right.png, and a shift-and-add refocus of the left light field becomes
    defocus.png; meta.json records the calibration. With LEFT alone the folder holds its
    views and refocus, for inspection.

    \b
    Example:
      hdfd lf-extract a.lfr b.lfr --out real/0001 --calibration caldata-B5143909630.tar
    """
    from pathlib import Path

    from hdfd_cli.lightfield.extract import LfConfig, extract

    if refocus_disparity.strip().lower() == "auto":
        focus = None
    else:
        try:
            focus = float(refocus_disparity)
        except ValueError:
            focus = math.nan
        if not (math.isfinite(focus) and abs(focus) <= 50):
            raise click.BadParameter(
                "a finite number of px per view within ±50, or 'auto'",
                param_hint="--refocus-disparity",
            )
    if view_disparity_ratio == 0:
        raise click.BadParameter("must not be 0", param_hint="--view-disparity-ratio")
    if white_right is not None and right is None:
        raise click.UsageError("--white-right needs a RIGHT capture")

    def opt_path(p):
        return None if p is None else Path(p)

    config = LfConfig(
        white_left=opt_path(white_left),
        white_right=opt_path(white_right),
        calibration=tuple(Path(p) for p in calibration),
        refocus_disparity_px_per_view=focus,
        aperture_views=aperture_views,
        n_views=n_views,
        view_disparity_ratio=view_disparity_ratio,
        view_axes=view_axes,
        force=force,
        max_input_bytes=int(max_input_gib * 2**30),
        color=color,
        save_lightfield=save_lightfield,
        eslf=eslf,
        overwrite=overwrite,
        bits=int(bits),
        progress_disable=state.show_progress,
    )
    result = extract(Path(left), opt_path(right), Path(out_dir), config)
    if result.skipped:
        click.echo(f"{out_dir}: complete, skipped (--overwrite to redo)", err=True)
        return
    refocus = result.meta["refocus"]
    click.echo(
        f"{out_dir}\tsize={result.meta['size_hw'][1]}x{result.meta['size_hw'][0]}"
        f"\tviews={result.meta['n_views']}\trefocus={refocus['disparity_px_per_view']}"
        f"px/view\taperture={refocus['aperture_views']}"
        f"\tK={result.meta['K']}\tfocus_disparity={result.meta['focus_disparity_px']}px"
    )


@click.command("rectify")
@click.argument("calibration", type=click.Path(path_type=Path))
@click.argument("left", type=click.Path(path_type=Path, dir_okay=False))
@click.argument("right", type=click.Path(path_type=Path, dir_okay=False))
@click.argument("defocus", type=click.Path(path_type=Path, dir_okay=False))
@click.option(
    "--out",
    required=True,
    type=click.Path(path_type=Path, file_okay=False),
    help="The triplet folder to write.",
)
@click.option(
    "--extrinsics",
    type=click.Path(path_type=Path, dir_okay=False),
    help="A second calibration file with R and T (OpenCV's intrinsics.yml + extrinsics.yml).",
)
@click.option(
    "--unit",
    type=click.Choice(tuple(choices.CALIBRATION_UNITS)),
    default="m",
    help="Unit of the calibration's T (the square size's unit when calibrating).",
)
@click.option(
    "--alpha",
    type=FiniteFloatRange(0, 1),
    default=0.0,
    help="0: crop to valid pixels; 1: keep every pixel (black corners, marked in valid.png).",
)
@click.option(
    "--calibration-size",
    metavar="WxH",
    help="Image size the calibration was made at, when its files do not say.",
)
@click.option(
    "--scale-intrinsics",
    is_flag=True,
    help="Photos of another size than the calibration's: scale the camera matrices to them.",
)
@click.option(
    "--focus-distance",
    type=FiniteFloatRange(min=0, min_open=True),
    metavar="M",
    help="Defocused shot: distance focused on (m); with --f-number and --focal-length-mm "
    "meta.json gets focus_disparity_px and K.",
)
@click.option(
    "--f-number",
    type=FiniteFloatRange(min=0, min_open=True),
    help="Defocused shot: the f-number.",
)
@click.option(
    "--focal-length-mm",
    type=FiniteFloatRange(min=0, min_open=True),
    metavar="MM",
    help="Defocused shot: the lens's focal length (mm).",
)
@click.option(
    "--bits", type=click.Choice(choices.PNG_BITS), default="16", help="PNG bits per channel."
)
@click.option("--overwrite", is_flag=True, help="Redo a finished triplet folder.")
def rectify_command(
    calibration: Path,
    left: Path,
    right: Path,
    defocus: Path,
    out: Path,
    extrinsics: Path | None,
    unit: str,
    alpha: float,
    calibration_size: str | None,
    scale_intrinsics: bool,
    focus_distance: float | None,
    f_number: float | None,
    focal_length_mm: float | None,
    bits: str,
    overwrite: bool,
) -> None:
    """Rectify a calibrated DSLR pair (plus the defocused left shot) into a triplet.

    CALIBRATION is an OpenCV stereo calibration, YAML/XML (cv2.FileStorage) or JSON, with
    K1, D1, K2, D2, R, T (X2 = R X1 + T), or a folder in OpenCV's two-file layout
    (intrinsics.yml + extrinsics.yml). LEFT and DEFOCUS are shot from camera 1's position
    and both warped by its map; RIGHT by camera 2's. Photos must be at the calibration's
    resolution (or --scale-intrinsics). meta.json records the rectified focal length (px),
    baseline (m), principal point and OpenCV's R1, R2, P1, P2, Q, which infer --depth uses;
    valid.png marks the pixels every view covers. A finished folder is skipped.

    \b
    Example:
      hdfd rectify stereo.yml L.jpg R.jpg L_f2.8.jpg --out real/0001 --unit mm \\
          --focus-distance 2.5 --f-number 2.8 --focal-length-mm 50
      hdfd infer real/0001 --out pred --depth
    """
    from hdfd_cli.steps.rectify import LensSettings, RectifyConfig, rectify_triplet

    lens_values = (focus_distance, f_number, focal_length_mm)
    if any(v is not None for v in lens_values) and any(v is None for v in lens_values):
        raise click.UsageError(
            "the defocused shot's lens needs all of --focus-distance, --f-number and "
            "--focal-length-mm"
        )
    config = RectifyConfig(
        translation_unit=unit,
        alpha=alpha,
        bits=int(bits),
        overwrite=overwrite,
        extrinsics=extrinsics,
        calibration_size_wh=(
            None
            if calibration_size is None
            else parse_size(calibration_size, "--calibration-size", minimum=1)
        ),
        scale_intrinsics=scale_intrinsics,
        lens=None if focus_distance is None else LensSettings(*lens_values),
    )
    result = rectify_triplet(calibration, left, right, defocus, out, config)
    if result.skipped:
        logging.getLogger("hdfd_cli").info(
            "%s: already rectified, skipped (--overwrite to redo)", result.folder
        )
    camera = result.camera
    click.echo(
        f"{result.folder}\tfocal_length={camera.focal_length_px:.2f}px"
        f"\tbaseline={camera.baseline_m:.5g}m"
    )
