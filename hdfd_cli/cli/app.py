"""The command-line layer: options → config, one library call, rendered result, exit codes.

This is the only module that parses arguments or writes to stdout. It imports only Click and
the standard library at module level; every heavy module (torch, cv2, numpy) is imported
inside the command that needs it, so `hdfd --help` and shell completion stay instant.

Exit codes: 0 success, 1 runtime failure (one line on stderr), 2 usage error, 130 on Ctrl-C.
"""

from __future__ import annotations

import logging
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import click

from hdfd_cli import __version__, choices
from hdfd_cli.choices import RANGE_MODES
from hdfd_cli.errors import HdfdError
from hdfd_cli.models import names
from hdfd_cli.runtime import enable_huge_page_tensors

CONTEXT_SETTINGS = {
    "help_option_names": ["-h", "--help"],
    "show_default": True,
    "max_content_width": 100,
}

ENVIRONMENT = {
    "HDFD_MODEL": "infer --model: checkpoint or shipped model",
    "HDFD_DEVICE": "--device of infer, evaluate and train: auto, cpu, cuda, cuda:N",
    "HDFD_PRECISION": "--precision of infer, evaluate and train: auto, fp32, bf16 (train: fp16)",
    "HDFD_WORKERS": "--workers of infer and evaluate: decoding/encoding threads",
}
"""The environment variables hdfd reads (each the default of the options named; a flag on
the command line wins). Listed in the README and in each option's --help."""

logger = logging.getLogger("hdfd_cli")


@dataclass
class AppState:
    """Global options shared by every command."""

    verbosity: int = 0
    quiet: bool = False
    debug: bool = False

    @property
    def show_progress(self) -> bool | None:
        """tqdm's `disable` argument: True silences, None means 'only on a terminal'."""
        return True if self.quiet else None


pass_state = click.make_pass_decorator(AppState, ensure=True)


def _configure_logging(verbosity: int, quiet: bool) -> None:
    level = logging.WARNING
    if quiet:
        level = logging.ERROR
    elif verbosity == 1:
        level = logging.INFO
    elif verbosity >= 2:
        level = logging.DEBUG
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("hdfd: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    logging.captureWarnings(True)


@click.group(context_settings=CONTEXT_SETTINGS)
@click.version_option(__version__, "--version", prog_name="hdfd")
@click.option("-v", "--verbose", count=True, help="More messages on stderr (-vv: debug).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors; no progress bars.")
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: bool, debug: bool) -> None:
    """hdfd: dense disparity from an all-focus stereo pair plus a defocused left image.

    \b
    Typical pipeline:
      hdfd synth --procedural --out data/          # build a training set
      hdfd train data/ --arch fusion --out run/    # train a network
      hdfd infer data/test --model run/best.pt --out pred/
      hdfd evaluate data/ --model run/best.pt --baseline sgbm
    """
    ctx.obj = AppState(verbosity=verbose, quiet=quiet, debug=debug)
    _configure_logging(verbose, quiet)


# --- infer ---


def _guard_option(func):
    return click.option(
        "--guard/--no-guard",
        default=True,
        show_default=True,
        help="Hybrid: align the defocused image, then keep SGBM where it is reliable and take "
        "the network where the stereo and blur evidence prefer it (--no-guard: the network "
        "alone).",
    )(func)


def _optics_options(func):
    """--focus-disparity, --aperture-k and the DSLR lens options (K = f / (2·N·B))."""
    options = [
        click.option(
            "--focus-disparity",
            "focus_disparity_px",
            type=FiniteFloatRange(),
            default=None,
            metavar="PX",
            help="In-focus disparity of defocus.png, px "
            "of left-right disparity [default: meta.json, else estimated].",
        ),
        click.option(
            "--aperture-k",
            type=FiniteFloatRange(min=0),
            default=None,
            metavar="K",
            help="Blur radius per px of |d - focus| [default: meta.json, else estimated].",
        ),
        click.option(
            "--focal-length-mm",
            type=FiniteFloatRange(min=0, min_open=True),
            default=None,
            metavar="MM",
            help="DSLR lens focal length: with --f-number and --baseline-mm gives K = f / (2 N B).",
        ),
        click.option(
            "--f-number",
            type=FiniteFloatRange(min=0, min_open=True),
            default=None,
            metavar="N",
            help="f-number of the defocused shot.",
        ),
        click.option(
            "--baseline-mm",
            type=FiniteFloatRange(min=0, min_open=True),
            default=None,
            metavar="MM",
            help="Stereo baseline of the pair, mm.",
        ),
        click.option(
            "--optics",
            "optics_mode",
            type=click.Choice(choices.OPTICS_MODES),
            default="auto",
            show_default=True,
            help="auto: flags, else meta.json, "
            "else estimated from the triplet; estimate: always estimated; off: no "
            "optics (hybrid then ignores the blur).",
        ),
    ]
    for option in reversed(options):
        func = option(func)
    return func


def _optics_override(
    focus_disparity_px, aperture_k, focal_length_mm, f_number, baseline_mm, optics_mode="auto"
):
    """The OpticsOverride of the optics options (K from the lens when all three are given)."""
    from hdfd_cli.optics import OpticsOverride, aperture_k_from_lens

    lens = (focal_length_mm, f_number, baseline_mm)
    if any(v is not None for v in lens):
        if any(v is None for v in lens):
            raise click.UsageError(
                "K from a lens needs all of --focal-length-mm, --f-number and --baseline-mm"
            )
        if aperture_k is not None:
            raise click.UsageError(
                "give --aperture-k or the lens (--focal-length-mm, "
                "--f-number, --baseline-mm), not both"
            )
        aperture_k = aperture_k_from_lens(*lens)
    return OpticsOverride(focus_disparity_px, aperture_k, optics_mode)


def _device_option(func):
    return click.option(
        "--device",
        default="auto",
        metavar="auto|cpu|cuda[:N]",
        envvar="HDFD_DEVICE",
        show_envvar=True,
        help="Where the networks run (auto: CUDA when available).",
    )(func)


def _precision_option(func):
    return click.option(
        "--precision",
        type=click.Choice(names.PRECISIONS),
        default="auto",
        envvar="HDFD_PRECISION",
        show_envvar=True,
        help="Network precision (auto: bf16 on CUDA and AMX/AVX512-BF16 CPUs for a model "
        "whose bf16 output was verified against fp32, else fp32).",
    )(func)


def _workers_option(help_text: str):
    return click.option(
        "--workers",
        type=click.IntRange(min=1),
        default=2,
        envvar="HDFD_WORKERS",
        show_envvar=True,
        help=help_text,
    )


class FiniteFloatRange(click.FloatRange):
    """A float option that refuses NaN and ±inf (usage error, exit 2) besides its range: no
    numeric option reaches the library as a non-finite number."""

    name = "finite float"

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


def parse_size(value: str, option: str, minimum: int | None = None) -> tuple[int, int]:
    """The one WxH parser: '512x256' -> (width, height), each at least ``minimum``.

    Raises:
        click.BadParameter: not two integers joined by x, or below ``minimum``.
    """
    try:
        width, height = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(
            f"expected WIDTHxHEIGHT such as 512x256, got {value!r}", param_hint=option
        ) from None
    if minimum is not None and (width < minimum or height < minimum):
        raise click.BadParameter(
            f"size must be at least {minimum}x{minimum}, got {value!r}", param_hint=option
        )
    return width, height


def parse_low_high(value: str, option: str, example: str) -> tuple[float, float]:
    """The one LOW:HIGH parser: '0.5:1' -> (0.5, 1.0) (the order is the caller's check).

    Raises:
        click.BadParameter: not two numbers joined by a colon.
    """
    try:
        low, high = (float(v) for v in value.split(":"))
    except ValueError:
        raise click.BadParameter(
            f"expected LOW:HIGH such as {example}, got {value!r}", param_hint=option
        ) from None
    if not (math.isfinite(low) and math.isfinite(high)):
        raise click.BadParameter(
            f"LOW and HIGH must be finite numbers, got {value!r}", param_hint=option
        )
    return low, high


def _parse_range(value: str) -> str | tuple[float, float]:
    if value in RANGE_MODES:
        return value
    try:
        low, high = parse_low_high(value, "--range", "0:96")
    except click.BadParameter:
        raise click.BadParameter("use auto, shared or LOW:HIGH in px (e.g. 0:96)") from None
    if not low < high:
        raise click.BadParameter(f"LOW must be below HIGH, got {value}")
    return low, high


@cli.command("infer")
@click.argument("triplets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--model",
    "model_spec",
    default=names.DEFAULT_MODEL,
    show_default=True,
    metavar="CKPT|NAME",
    envvar="HDFD_MODEL",
    show_envvar=True,
    help="Checkpoint (.pt or .safetensors) or shipped model (hybrid, dfd, stereo, "
    "fusion), or a baseline (sgbm, classical: training-free stereo + defocus); "
    "its arch decides which images are read.",
)
@click.option(
    "--out",
    required=True,
    type=click.Path(path_type=Path),
    help="Output folder; one sub-folder per triplet.",
)
@click.option("--overwrite", is_flag=True, help="Redo triplets whose outputs exist.")
@click.option(
    "--batch-size",
    type=click.IntRange(min=1),
    default=4,
    help="Triplets per forward pass (same-size triplets only).",
)
@_device_option
@_precision_option
@click.option(
    "--range",
    "value_range",
    default="auto",
    metavar="auto|shared|LOW:HIGH",
    help="Preview colour range: per map, shared by all maps of the run, or fixed px.",
)
@click.option(
    "--match-exposure",
    is_flag=True,
    help="Normalise the defocused image's brightness to the all-focus image "
    "(DSLR captures with a changed aperture).",
)
@_workers_option("Threads decoding inputs and encoding outputs (each).")
@click.option(
    "--keep-going",
    is_flag=True,
    help="Log a triplet that cannot be read or written, go on with the others, and "
    "exit 1 at the end with the count.",
)
@click.option(
    "--legend",
    is_flag=True,
    help="Also write disparity_legend.png: the preview's colour bar, in px.",
)
@click.option(
    "--depth",
    is_flag=True,
    help="Also write depth.pfm (metres) and points.ply (coloured point cloud); "
    "needs the focal length and baseline (flags or meta.json).",
)
@click.option(
    "--focal-length",
    "focal_length_px",
    type=FiniteFloatRange(min=0, min_open=True),
    default=None,
    metavar="PX",
    help="Rectified focal length for --depth, px [default: meta.json].",
)
@click.option(
    "--baseline",
    "baseline_m",
    type=FiniteFloatRange(min=0, min_open=True),
    default=None,
    metavar="M",
    help="Baseline for --depth, metres [default: meta.json].",
)
@click.option(
    "--max-disparity",
    "search_range_px",
    type=FiniteFloatRange(min=0, min_open=True),
    default=None,
    metavar="PX",
    help="Disparity range searched by cost-volume models "
    "(hybrid) [default: 20 %% of the width, at least 32 px].",
)
@_optics_options
@_guard_option
@pass_state
def infer_command(
    state: AppState,
    triplets: tuple[Path, ...],
    model_spec: str,
    out: Path,
    overwrite: bool,
    batch_size: int,
    device: str,
    precision: str,
    value_range: str,
    match_exposure: bool,
    workers: int,
    keep_going: bool,
    legend: bool,
    depth: bool,
    focal_length_px: float | None,
    baseline_m: float | None,
    search_range_px: float | None,
    guard: bool,
    **optics,
) -> None:
    """Predict disparity for triplet folders, dataset folders or globs of them.

    Quoted globs ('data/j*') are expanded by hdfd, unquoted ones by the shell.

    \b
    Writes, per triplet, OUT/<triplet>/:
      disparity.pfm        float32 px (left view, positive)
      disparity.png        16-bit, value = disparity x 256, 0 = invalid
      disparity_color.png  turbo preview
      disparity.json       sidecar: model, precision, device, time, size, range
    and with --legend disparity_legend.png, with --depth depth.pfm and points.ply.
    Prints each triplet's files on stdout, one per line, as soon as they are written;
    a triplet done by an earlier run is skipped and its files are printed too, so a rerun
    prints the same list. DfD reads defocus+left, stereo left+right, fusion and hybrid all
    three; hybrid also uses the optics (flags, else meta.json, else estimated and said so).
    """
    from hdfd_cli.methods.model import resolve_model
    from hdfd_cli.steps import infer as infer_lib

    config = infer_lib.InferConfig(
        batch_size=batch_size,
        value_range=_parse_range(value_range),
        overwrite=overwrite,
        match_exposure=match_exposure,
        workers=workers,
        keep_going=keep_going,
        legend=legend,
        depth=depth,
        focal_length_px=focal_length_px,
        baseline_m=baseline_m,
        optics=_optics_override(**optics),
    )
    if model_spec in choices.BASELINES:  # a baseline (hdfd_cli.methods.baselines), not a file
        from hdfd_cli.methods.baselines import build_baseline

        method = build_baseline(model_spec, search_range_px)
    else:
        method = resolve_model(
            model_spec,
            device=device,
            precision=precision,
            search_range_px=search_range_px,
            estimate_optics=config.optics.mode != "off",
            guard=guard,
        )

    def echo_files(outcome) -> None:
        for path in outcome.files:
            click.echo(str(path))  # click.echo flushes: a pipe gets each line at once

    infer_lib.infer(
        triplets, method, out, config, progress=state.show_progress, on_triplet=echo_files
    )


# --- end infer ---

# --- rectify ---


@cli.command("rectify")
@click.argument("calibration", type=click.Path(path_type=Path, dir_okay=False))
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
    "--unit",
    type=click.Choice(tuple(choices.CALIBRATION_UNITS)),
    default="m",
    help="Unit of the calibration's T (the square size's unit when calibrating).",
)
@click.option(
    "--alpha",
    type=FiniteFloatRange(0, 1),
    default=0.0,
    help="0: crop to valid pixels (no black border); 1: keep every pixel.",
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
    unit: str,
    alpha: float,
    bits: str,
    overwrite: bool,
) -> None:
    """Rectify a calibrated DSLR pair (plus the defocused left shot) into a triplet.

    CALIBRATION is an OpenCV stereo calibration, YAML/XML (cv2.FileStorage) or JSON, with
    K1, D1, K2, D2, R, T (X2 = R X1 + T). LEFT and DEFOCUS are shot from camera 1's position
    and both warped by its map; RIGHT by camera 2's. meta.json records the rectified focal
    length (px), baseline (m) and principal point, which infer --depth uses.

    \b
    Example:
      hdfd rectify stereo.yml L.jpg R.jpg L_f2.8.jpg --out real/0001 --unit mm
      hdfd infer real/0001 --out pred --depth
    """
    from hdfd_cli.steps.rectify import RectifyConfig, rectify_triplet

    config = RectifyConfig(translation_unit=unit, alpha=alpha, bits=int(bits), overwrite=overwrite)
    folder, camera = rectify_triplet(calibration, left, right, defocus, out, config)
    click.echo(
        f"{folder}\tfocal_length={camera.focal_length_px:.2f}px\tbaseline={camera.baseline_m:.5g}m"
    )


# --- end rectify ---

# --- evaluate ---


def _rich_table(rep, console) -> None:
    from rich.table import Table

    from hdfd_cli.steps import report

    table = Table(title=f"{rep.triplets} test triplets")
    for key, heading in report.COLUMNS:
        table.add_column(heading, justify="left" if key == "method" else "right")
    for row in rep.rows():
        table.add_row(*(report.format_value(k, row[k]) for k, _ in report.COLUMNS))
    console.print(table)
    console.print(report.policy_sentence(rep.policy), style="dim", highlight=False)


@cli.command("evaluate")
@click.argument("data", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--model",
    "models",
    multiple=True,
    metavar="CKPT|NAME",
    help="Checkpoint or shipped model (hybrid, dfd, stereo, fusion) to score (repeat "
    "for several). Rows are labelled by run folder (best/last.pt) or file stem, "
    "or by the shipped name.",
)
@click.option(
    "--label",
    "labels",
    multiple=True,
    metavar="NAME",
    help="Row label of the --model at the same position (give one per --model, in order, or none).",
)
@click.option(
    "--baseline",
    "baselines",
    multiple=True,
    type=click.Choice(choices.BASELINES),
    help="Classical baseline to score (repeat for several); classical: the "
    "training-free stereo + defocus SGM (uses the optics).",
)
@click.option(
    "--max-disparity",
    type=FiniteFloatRange(min=0, min_open=True),
    default=None,
    help="Do not score ground truth at or above this many px (also the range "
    "cost-volume models search; default there: 20 %% of the width).",
)
@click.option(
    "--averaging",
    type=click.Choice(choices.AVERAGING_MODES),
    default="image",
    help="Mean of per-image metrics (paper style) or pooled over all pixels.",
)
@click.option(
    "--split",
    type=click.Choice(choices.SPLITS),
    default=None,
    help="Dataset split [default: test when the folder has one].",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(choices.REPORT_FORMATS),
    default="table",
    help="What goes to stdout (json/csv/markdown: the table is then shown on stderr).",
)
@click.option(
    "--figure",
    type=click.Path(path_type=Path, dir_okay=False),
    default=None,
    help="Write a picture grid (inputs, ground truth, disparity and error per method) to this PNG.",
)
@click.option(
    "--figure-rows", type=click.IntRange(min=1), default=4, help="Triplets shown in the figure."
)
@_device_option
@_precision_option
@_workers_option("Decoding threads.")
@_optics_options
@_guard_option
@pass_state
def evaluate_command(
    state: AppState,
    data: tuple[Path, ...],
    models: tuple[str, ...],
    labels: tuple[str, ...],
    baselines: tuple[str, ...],
    max_disparity: float | None,
    averaging: str,
    split: str | None,
    fmt: str,
    figure: Path | None,
    figure_rows: int,
    device: str,
    precision: str,
    workers: int,
    guard: bool,
    **optics,
) -> None:
    """Score checkpoints and baselines on test triplets: >1/>3/>5 px, MAE, time per image.

    The columns of the paper's Table 1. NaN/inf ground truth (and, with --max-disparity,
    large values) is not scored; the rules are printed with the results.
    """
    from rich.console import Console

    from hdfd_cli.methods import baselines as baselines_lib
    from hdfd_cli.methods.model import resolve_model
    from hdfd_cli.steps import evaluate as evaluate_lib
    from hdfd_cli.steps import report

    if not models and not baselines:
        raise click.UsageError("give at least one --model or --baseline")
    if labels and len(labels) != len(models):
        raise click.UsageError(
            f"give one --label per --model (in order) or none; got {len(labels)} for {len(models)}"
        )
    config = evaluate_lib.EvaluateConfig(
        max_disparity_px=max_disparity,
        averaging=averaging,
        split=split,
        figure=figure,
        figure_rows=figure_rows,
        workers=workers,
        optics=_optics_override(**optics),
    )
    methods = [
        resolve_model(
            m,
            device=device,
            precision=precision,
            label=label,
            search_range_px=max_disparity,
            estimate_optics=config.optics.mode != "off",
            guard=guard,
        )
        for m, label in zip(models, labels or [None] * len(models))
    ]
    methods += [baselines_lib.build_baseline(b) for b in baselines]
    rep = evaluate_lib.evaluate(data, methods, config, progress=state.show_progress)
    if fmt == "table":
        _rich_table(rep, Console())
    else:
        if not state.quiet:
            _rich_table(rep, Console(stderr=True))
        render = {
            "json": report.render_json,
            "csv": report.render_csv,
            "markdown": report.render_markdown,
        }[fmt]
        click.echo(render(rep).rstrip("\n"))
    if figure is not None:
        click.echo(f"hdfd: figure written to {figure}", err=True)


# --- end evaluate ---


# --- lf-extract ---
@cli.command("lf-extract")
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
    type=FiniteFloatRange(min=0, min_open=True),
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


# --- end lf-extract ---


# --- train ---

_TRAIN_EPILOG = """\b
Multi-GPU / multi-node (one process per GPU; --batch-size is per process):
  torchrun --standalone --nproc-per-node=N -m hdfd_cli train DATA --out RUN ...
  torchrun --nnodes=2 --node-rank=R --nproc-per-node=N \\
           --rdzv-backend=c10d --rdzv-endpoint=HOST:29500 -m hdfd_cli train ...
Only rank 0 writes the run folder and shows progress. On CPU, torchrun uses gloo.
\b
Run folder: config.json, metrics.jsonl, last.pt (resumable), best.pt.
Horizontal flips are used for dfd only (a mirrored stereo pair would need the right
view's disparity, which triplets lack); vertical flips for every arch.
"""


def _parse_patch(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, int]:
    """'512x256' -> (width, height)."""
    return parse_size(value, "--patch")


def _parse_model_options(
    ctx: click.Context, param: click.Parameter, values: tuple[str, ...]
) -> dict:
    """('stereo_hint=false', 'features=24') -> {'stereo_hint': False, 'features': 24}."""
    options = {}
    for item in values:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise click.BadParameter(f"expected NAME=VALUE, got {item!r}")
        lowered = text.strip().lower()
        if lowered in ("true", "false"):
            value: object = lowered == "true"
        else:
            try:
                value = int(text)
            except ValueError:
                try:
                    value = float(text)
                except ValueError:
                    value = text
        options[key.strip()] = value
    return options


def _parse_scale_range(value: str) -> tuple[float, float]:
    """'0.5:1' -> (0.5, 1.0)."""
    return parse_low_high(value, "--scale-aug", "0.5:1")


@cli.command("train", epilog=_TRAIN_EPILOG)
@click.argument("data", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--arch", type=click.Choice(names.ARCHS), default="fusion", help="Network.")
@click.option(
    "--preset",
    type=click.Choice(names.PRESETS),
    default=None,
    help="Widths [default: the arch's first]. Paper nets: paper (as described), "
    "medium, small, tiny; hybrid: base, small, tiny.",
)
@click.option(
    "--out", "run_dir", required=True, type=click.Path(file_okay=False), help="Run folder."
)
@click.option("--epochs", type=click.IntRange(min=1), default=10, help="Passes over the patches.")
@click.option(
    "--steps",
    type=click.IntRange(min=1),
    default=None,
    help="Total optimizer steps (overrides --epochs).",
)
@click.option(
    "--batch-size", type=click.IntRange(min=1), default=4, help="Patches per step and process."
)
@click.option(
    "--patch",
    "patch_wh",
    default="512x256",
    callback=_parse_patch,
    help="Patch WIDTHxHEIGHT, multiples of the network stride (64).",
)
@click.option("--stride", type=click.IntRange(min=1), default=64, help="Patch grid step, px.")
@click.option(
    "--lr", type=FiniteFloatRange(min=0, min_open=True), default=1e-3, help="Adam learning rate."
)
@click.option(
    "--weight-decay", type=FiniteFloatRange(min=0), default=0.002, help="L2 (coupled, MXNet's wd)."
)
@click.option("--lr-schedule", type=click.Choice(choices.LR_SCHEDULES), default="constant")
@click.option("--warmup-steps", type=click.IntRange(min=0), default=0)
@click.option(
    "--hflip/--no-hflip",
    default=None,
    help="Horizontal flips [default: on for dfd, off when the right image is used].",
)
@click.option("--vflip/--no-vflip", default=True, help="Vertical flips.")
@click.option("--workers", type=click.IntRange(min=0), default=2, help="DataLoader workers.")
@click.option(
    "--device",
    default="auto",
    envvar="HDFD_DEVICE",
    show_envvar=True,
    help="auto, cpu, cuda or cuda:N.",
)
@click.option(
    "--scale-aug",
    "scale_range",
    default=None,
    metavar="MIN:MAX",
    help="Scale and crop augmentation: random crops resized by a factor in "
    "[MIN, MAX] (e.g. 0.5:1; default: the fixed patch grid).",
)
@click.option(
    "--precision",
    type=click.Choice(names.TRAIN_PRECISIONS),
    default="auto",
    envvar="HDFD_PRECISION",
    show_envvar=True,
    help="auto: bf16 on CUDA and AMX/AVX512-BF16 CPUs for an arch whose bf16 "
    "output was verified against fp32, else fp32.",
)
@click.option("--seed", type=int, default=0, help="Initialisation, patch order and flips.")
@click.option(
    "--val",
    "val_data",
    multiple=True,
    type=click.Path(exists=True),
    help="Extra test triplets (a dataset's test/ split is used anyway).",
)
@click.option(
    "--val-every",
    type=click.IntRange(min=0),
    default=1,
    help="Validate every N epochs (0: only at the end).",
)
@click.option(
    "--val-limit",
    type=click.IntRange(min=1),
    default=None,
    help="Validate on the first N test images only.",
)
@click.option(
    "--holdout",
    type=click.IntRange(min=0),
    default=0,
    help="Validate (and pick best.pt) on N training triplets set aside by seed, "
    "not on the test split.",
)
@click.option(
    "--save-every",
    type=click.IntRange(min=0),
    default=500,
    help="Also save last.pt every N steps (0: per epoch only).",
)
@click.option(
    "--log-every",
    type=click.IntRange(min=1),
    default=10,
    help="Write a step record to metrics.jsonl every N steps.",
)
@click.option(
    "--cache-gib",
    type=FiniteFloatRange(min=0),
    default=8.0,
    help="Keep decoded triplets in memory up to this size.",
)
@click.option(
    "--batch-norm",
    type=click.Choice(choices.BN_MODES),
    default="batch",
    help="BN statistics: per-process batch, synced across GPUs, or frozen.",
)
@click.option(
    "--readout-init",
    type=click.Choice(choices.READOUT_INITS),
    default="mean",
    help="Start the disparity read-outs at the training mean (or He init).",
)
@click.option(
    "--max-minutes",
    type=FiniteFloatRange(min=0, min_open=True),
    default=None,
    help="Stop (validate, save) after this much training time; --resume goes on.",
)
@click.option(
    "--model-option",
    "model_options",
    multiple=True,
    metavar="NAME=VALUE",
    callback=_parse_model_options,
    help="Replace a field of the preset's network config (repeatable), e.g. stereo_hint=false.",
)
@click.option(
    "--init-from",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="Start from this checkpoint of the same arch (an older layout's layers that "
    "gained inputs start with zero weights for them).",
)
@click.option(
    "--camera-effects",
    type=FiniteFloatRange(0.0, 1.0),
    default=0.0,
    metavar="RATE",
    help="Probability per patch of each real-camera effect on the defocused image "
    "and optics (wrong K/d_f, exposure mismatch, sub-pixel shift, blur absent).",
)
@click.option("--resume", is_flag=True, help="Continue the run in --out exactly where it stopped.")
@click.option("--overwrite", is_flag=True, help="Delete the run in --out and start again.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@pass_state
def train_command(
    state: AppState, data, run_dir, patch_wh, val_data, resume, overwrite, as_json, **options
) -> None:
    """Train a network on triplets (a synth dataset folder, triplet folders, or their parents).

    \b
    Example:
      hdfd synth --procedural --out data/
      hdfd train data/ --arch fusion --preset small --out runs/fusion-small
      hdfd train data/ --arch fusion --preset small --out runs/fusion-small --resume
    """
    import json

    from hdfd_cli.steps.train import TrainConfig, train

    width, height = patch_wh
    options["patch_stride"] = options.pop("stride")
    scale_range = options.pop("scale_range")
    if scale_range is not None:
        options["scale_min"], options["scale_max"] = _parse_scale_range(scale_range)
    config = TrainConfig(patch_width=width, patch_height=height, **options)
    result = train(
        list(data),
        run_dir,
        config,
        progress=state.show_progress,
        val_data=list(val_data),
        resume=resume,
        overwrite=overwrite,
    )
    summary = {
        "run_dir": str(result.run_dir),
        "steps": result.steps,
        "epochs": result.epochs,
        "best_checkpoint": str(result.best_checkpoint),
        "train_loss": result.train_loss,
        "val": result.val,
        "start_val": result.start_val,
        "mean_disparity_baseline": result.mean_baseline,
    }
    if as_json:
        click.echo(json.dumps(summary, indent=2, sort_keys=True))
        return
    val = result.val or {}
    line = f"{result.run_dir}: {result.steps} steps ({result.epochs:g} epochs)"
    if val:
        line += (
            f", test MAE {val['mae_px']:.3f} px, >1px {val['bad1_percent']:.1f} %, "
            f">3px {val['bad3_percent']:.1f} %, >5px {val['bad5_percent']:.1f} %"
        )
    click.echo(line + f"; best: {result.best_checkpoint}")


# --- end train ---


# --- synth ---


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


@cli.command("synth")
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
    type=FiniteFloatRange(min=0, min_open=True),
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


# --- end synth ---


# --- models ---
@cli.command("models")
@click.option(
    "--arch",
    "archs",
    multiple=True,
    metavar="ARCH",
    help="Architecture(s) to list (repeatable; default: all).",
)
@click.option(
    "--preset",
    "presets",
    multiple=True,
    metavar="PRESET",
    help="Width preset(s): paper, medium, small, tiny (paper nets), base, small, "
    "tiny (hybrid), or 'all'.  [default: paper and base]",
)
@click.option(
    "--size",
    default="960x540",
    metavar="WxH",
    help="Input size for the MAC count (padded to the network stride, as predict does).",
)
@click.option("--format", "fmt", type=click.Choice(choices.LISTING_FORMATS), default="table")
def models_command(archs: tuple[str, ...], presets: tuple[str, ...], size: str, fmt: str) -> None:
    """List the networks with their inputs, parameter counts and multiply-accumulates.

    \b
    Examples:
      hdfd models                              # paper nets at paper widths, hybrid base
      hdfd models --preset all --size 512x256 --format json
    """
    import json

    from hdfd_cli.models import ARCHS, PRESETS
    from hdfd_cli.models.summary import SummaryConfig, summarize_models

    width, height = parse_size(size, "--size")
    chosen_presets = PRESETS if "all" in presets else (presets or ("paper", "base"))
    for name, value, known in (("--arch", archs, ARCHS), ("--preset", chosen_presets, PRESETS)):
        unknown = [v for v in value if v not in known]
        if unknown:
            raise click.BadParameter(
                f"unknown {unknown[0]!r}; choose from {', '.join(known)}", param_hint=name
            )
    config = SummaryConfig(archs=archs or ARCHS, presets=chosen_presets, width=width, height=height)
    rows = summarize_models(config)
    if fmt == "json":
        click.echo(json.dumps(rows, indent=2))
        return
    click.echo(
        f"{'arch':<16} {'preset':<7} {'inputs':<22} {'parameters':>11} {'outputs':>7} "
        f"{'GMAC':>8}  padded size"
    )
    for row in rows:
        click.echo(
            f"{row['arch']:<16} {row['preset']:<7} {','.join(row['inputs']):<22} "
            f"{row['parameters']:>11,} {row['outputs']:>7} {row['macs'] / 1e9:>8.2f}  "
            f"{row['padded_size']}"
        )


# --- end models ---


INTERNAL_ERROR_EXIT = 70
"""Exit status of an error no check anticipated (sysexits' EX_SOFTWARE): a bug to report."""


def main() -> None:
    """Console-script entry point: runs the group and maps library errors to exit codes."""
    enable_huge_page_tensors()
    run_guarded(lambda: cli.main(prog_name="hdfd", standalone_mode=False), "hdfd")


def run_guarded(func: Callable[[], object], prog: str) -> None:
    """Run an entry point; every failure becomes one line on stderr and an exit status.

    0 success, 1 an error the library names (bad input, bad file, OS error), 2 usage
    (Click), 70 an error no check anticipated, 130 interrupted. ``--debug`` among the
    arguments re-raises with the traceback. Also used by the ``examples/`` scripts.
    """
    debug = "--debug" in sys.argv[1:]
    try:
        func()
    except click.exceptions.Abort:
        click.echo(f"{prog}: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as err:
        err.show()
        sys.exit(err.exit_code)
    except click.exceptions.Exit as err:
        sys.exit(err.exit_code)
    except KeyboardInterrupt:
        click.echo(f"{prog}: interrupted", err=True)
        sys.exit(130)
    except (HdfdError, OSError) as err:
        if debug:
            raise
        click.echo(f"{prog}: error: {err}", err=True)
        sys.exit(1)
    except Exception as err:  # the last line of defence: one line, no traceback
        if debug:
            raise
        first = (str(err).strip().splitlines() or [""])[0][:300]
        click.echo(
            f"{prog}: internal error: {type(err).__name__}: {first} "
            "(run with --debug for the traceback)",
            err=True,
        )
        sys.exit(INTERNAL_ERROR_EXIT)
    sys.exit(0)
