"""The commands that run models on triplets: ``infer`` (disparity maps) and ``evaluate``
(scores against ground truth)."""

from __future__ import annotations

from pathlib import Path

import click

from hdfd_cli import choices
from hdfd_cli.cli.options import (
    AppState,
    FiniteFloatRange,
    complete_model,
    device_option,
    guard_option,
    optics_options,
    optics_override,
    parse_range,
    pass_state,
    precision_option,
    workers_option,
)
from hdfd_cli.models import names


@click.command("infer")
@click.argument("triplets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--model",
    "model_spec",
    default=names.DEFAULT_MODEL,
    show_default=True,
    shell_complete=complete_model,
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
@device_option
@precision_option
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
@workers_option("Threads decoding inputs and encoding outputs (each).")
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
    "--legend-inside",
    is_flag=True,
    help="Draw the colour bar (px; with --depth also m) under the map inside "
    "disparity_color.png [default: the raw preview, pixel for pixel, for pipelines].",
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
    "--point-frame",
    type=click.Choice(("rectified", "camera")),
    default="rectified",
    show_default=True,
    help="Frame of points.ply: the rectified left camera's, or the left camera's own "
    "(meta.json's R1 from hdfd rectify).",
)
@click.option(
    "--confidence",
    is_flag=True,
    help="Also write confidence.pfm: per-pixel confidence in [0, 1] of the disparity, the "
    "same for every method (0 where occluded in the right view, outside it or invalid; "
    "texture x max(ZNCC match, SGBM's left-right-checked agreement) elsewhere); reads the "
    "right image.",
)
@click.option(
    "--min-confidence",
    type=FiniteFloatRange(min=0, max=1),
    default=0.0,
    show_default=True,
    metavar="C",
    help="points.ply keeps only the pixels of confidence >= C (depth.pfm stays dense); "
    "needs --depth; above 0 also writes confidence.pfm.",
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
@optics_options
@guard_option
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
    legend_inside: bool,
    depth: bool,
    focal_length_px: float | None,
    baseline_m: float | None,
    point_frame: str,
    confidence: bool,
    min_confidence: float,
    search_range_px: float | None,
    guard: bool,
    guard_mode: str,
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
    and with --legend disparity_legend.png, with --depth depth.pfm and points.ply,
    with --confidence (or --min-confidence above 0) confidence.pfm;
    --legend-inside draws the colour bar under the map in disparity_color.png.
    Prints each triplet's files on stdout, one per line, as soon as they are written;
    a triplet done by an earlier run is skipped and its files are printed too, so a rerun
    prints the same list. DfD reads defocus+left, stereo left+right, fusion and hybrid all
    three; hybrid also uses the optics (flags, else meta.json, else estimated and said so).
    """
    from hdfd_cli.methods.model import resolve_model
    from hdfd_cli.steps import infer as infer_lib

    config = infer_lib.InferConfig(
        batch_size=batch_size,
        value_range=parse_range(value_range),
        overwrite=overwrite,
        match_exposure=match_exposure,
        workers=workers,
        keep_going=keep_going,
        legend=legend,
        legend_inside=legend_inside,
        depth=depth,
        focal_length_px=focal_length_px,
        baseline_m=baseline_m,
        point_frame=point_frame,
        confidence=confidence,
        min_confidence=min_confidence,
        optics=optics_override(**optics),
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
            guard_mode=guard_mode,
        )

    def echo_files(outcome) -> None:
        for path in outcome.files:
            click.echo(str(path))  # click.echo flushes: a pipe gets each line at once

    infer_lib.infer(
        triplets, method, out, config, progress=state.show_progress, on_triplet=echo_files
    )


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


@click.command("evaluate")
@click.argument("data", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--model",
    "models",
    multiple=True,
    shell_complete=complete_model,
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
@click.option(
    "--figure-layout",
    type=click.Choice(choices.FIGURE_LAYOUTS),
    default="wide",
    show_default=True,
    help="wide: one row per triplet (inputs, ground truth, each method's disparity and "
    "|error|); tall: one column per triplet, one row per image kind, named at the left "
    "(4 triplets: about 1100 px wide, for pages).",
)
@device_option
@precision_option
@workers_option("Decoding threads.")
@optics_options
@guard_option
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
    figure_layout: str,
    device: str,
    precision: str,
    workers: int,
    guard: bool,
    guard_mode: str,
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
        figure_layout=figure_layout,
        workers=workers,
        optics=optics_override(**optics),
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
            guard_mode=guard_mode,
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
