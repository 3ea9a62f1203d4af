"""The commands about networks: ``train`` one, and ``models`` (the networks there are,
with their sizes)."""

from __future__ import annotations

import click

from hdfd_cli import choices
from hdfd_cli.cli.options import (
    AppState,
    FiniteFloatRange,
    check_device,
    parse_low_high,
    parse_size,
    pass_state,
)
from hdfd_cli.models import names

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


HYBRID_COUNT_MAX_PIXELS = 3840 * 2160
"""`models --size` limit when the hybrid is listed: its MAC count runs on the CPU (about 90 s
and 4 GB at 3840×2160 on a 2-core machine); the paper networks count on the meta device."""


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


@click.command("train", epilog=_TRAIN_EPILOG)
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
    callback=check_device,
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


@click.command("models")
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
    help="Input size for the MAC count (padded to the network stride, as predict does); at "
    "most 3840x2160 when the hybrid is listed (its count runs on the CPU).",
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

    archs_known, presets_known = names.ARCHS, names.PRESETS
    chosen_archs = archs or archs_known
    chosen_presets = presets_known if "all" in presets else (presets or ("paper", "base"))
    for name, value, known in (
        ("--arch", archs, archs_known),
        ("--preset", chosen_presets, presets_known),
    ):
        unknown = [v for v in value if v not in known]
        if unknown:
            raise click.BadParameter(
                f"unknown {unknown[0]!r}; choose from {', '.join(known)}", param_hint=name
            )
    width, height = parse_size(size, "--size")
    if any(names.ARCH_SPECS[a].family == "hybrid" for a in chosen_archs) and (
        width * height > HYBRID_COUNT_MAX_PIXELS
    ):
        raise click.BadParameter(
            f"{width}x{height}: the hybrid's count runs on the CPU and is limited to "
            f"{HYBRID_COUNT_MAX_PIXELS:,} px (3840x2160); leave the hybrid out (--arch) "
            "for a larger size",
            param_hint="--size",
        )
    from hdfd_cli.models.summary import SummaryConfig, summarize_models

    config = SummaryConfig(archs=chosen_archs, presets=chosen_presets, width=width, height=height)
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
