"""What the commands share: the global state, option bundles (device, precision, workers,
optics, guard), the finite-float type and the one WxH and LOW:HIGH parsers.

Click and the standard library only at module level, like every ``cli`` module.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import click

from hdfd_cli import choices, limits
from hdfd_cli.choices import RANGE_MODES
from hdfd_cli.errors import HdfdError
from hdfd_cli.models import names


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


def guard_option(func):
    """--guard/--no-guard and --guard-mode (infer, evaluate)."""
    func = click.option(
        "--guard-mode",
        type=click.Choice(choices.GUARD_MODES),
        default=choices.GUARD_MODES[0],
        show_default=True,
        help="How the guard combines network and measurements: sgm (one semi-global matching "
        "of the stereo and blur costs with the network as a soft prior) or pick (per pixel, "
        "SGBM's map or the network's: about 1.5x faster, less accurate on real photographs and "
        "large scenes).",
    )(func)
    return click.option(
        "--guard/--no-guard",
        default=True,
        show_default=True,
        help="Hybrid: align the defocused image, then let the stereo and blur measurements "
        "correct the network where they are reliable (how: --guard-mode; --no-guard: the "
        "network alone).",
    )(func)


def optics_options(func):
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


def optics_override(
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


DEVICE_PATTERN = re.compile(r"auto|cpu|cuda(:\d+)?")
"""What --device / HDFD_DEVICE accept (whether that CUDA device exists is checked later)."""


def complete_model(ctx: click.Context, param: click.Parameter, incomplete: str):
    """Shell completion of --model: the shipped names and the baselines, then files."""
    from click.shell_completion import CompletionItem

    known = (*names.shipped_model_names(), *choices.BASELINES)
    items = [CompletionItem(n) for n in known if n.startswith(incomplete)]
    return items + [CompletionItem(incomplete, type="file")]


def check_device(ctx: click.Context, param: click.Parameter, value: str) -> str:
    """A misspelt device is a usage error (exit 2), as a misspelt precision is."""
    if DEVICE_PATTERN.fullmatch(value.strip().lower()) is None:
        raise click.BadParameter(f"{value!r} is not auto, cpu, cuda or cuda:N", ctx, param)
    return value.strip().lower()


def device_option(func):
    """--device (env HDFD_DEVICE)."""
    return click.option(
        "--device",
        default="auto",
        metavar="auto|cpu|cuda[:N]",
        envvar="HDFD_DEVICE",
        show_envvar=True,
        callback=check_device,
        help="Where the networks run (auto: CUDA when available).",
    )(func)


def precision_option(func):
    """--precision (env HDFD_PRECISION)."""
    return click.option(
        "--precision",
        type=click.Choice(names.PRECISIONS),
        default="auto",
        envvar="HDFD_PRECISION",
        show_envvar=True,
        help="Network precision (auto: bf16 on CUDA and AMX/AVX512-BF16 CPUs for a model "
        "whose bf16 output was verified against fp32, else fp32).",
    )(func)


def workers_option(help_text: str):
    """--workers threads (env HDFD_WORKERS) with the command's own help text."""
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

    def _describe_range(self) -> str:
        """No bounds: nothing to show (click would print ``x<=None``)."""
        if self.min is None and self.max is None:
            return ""
        return super()._describe_range()

    def convert(self, value, param, ctx):
        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return number


def parse_size(
    value: str, option: str, minimum: int | None = None, max_pixels: int | None = None
) -> tuple[int, int]:
    """The one WxH parser: '512x256' -> (width, height), each at least ``minimum``, and at
    most ``max_pixels`` in all (default: the per-image limit, ``HDFD_MAX_PIXELS``).

    Raises:
        click.BadParameter: not two integers joined by x, below ``minimum``, or too many
            pixels.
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
    try:
        problem = limits.pixel_limit_problem(width, height, max_pixels)
    except HdfdError as err:  # HDFD_MAX_PIXELS itself is malformed
        raise click.BadParameter(str(err), param_hint=option) from None
    if problem is not None:
        raise click.BadParameter(problem, param_hint=option)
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


def parse_range(value: str) -> str | tuple[float, float]:
    """infer --range: a mode (auto, shared) or LOW:HIGH px with LOW < HIGH."""
    if value in RANGE_MODES:
        return value
    try:
        low, high = parse_low_high(value, "--range", "0:96")
    except click.BadParameter:
        raise click.BadParameter(
            "use auto, shared or LOW:HIGH in px (e.g. 0:96)", param_hint="--range"
        ) from None
    if not low < high:
        raise click.BadParameter(f"LOW must be below HIGH, got {value}", param_hint="--range")
    return low, high
