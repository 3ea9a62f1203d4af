"""The command-line layer: options → config, one library call, rendered result, exit codes.

This is the only module that parses arguments or writes to stdout. It imports only Click and
the standard library at module level; every heavy module (torch, cv2, numpy) is imported
inside the command that needs it, so `hdfd --help` and shell completion stay instant.

Exit codes: 0 success, 1 runtime failure (one line on stderr), 2 usage error, 130 on Ctrl-C.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass

import click

from hdfd_cli import __version__
from hdfd_cli.errors import HdfdError

CONTEXT_SETTINGS = {
    "help_option_names": ["-h", "--help"],
    "auto_envvar_prefix": "HDFD",
    "show_default": True,
    "max_content_width": 100,
}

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


# --- models ---
@cli.command("models")
@click.option("--arch", "archs", multiple=True, metavar="ARCH",
              help="Architecture(s) to list (repeatable; default: all six).")
@click.option("--preset", "presets", multiple=True, metavar="PRESET",
              help="Width preset(s): paper, medium, small, tiny, or 'all'.  [default: paper]")
@click.option("--size", default="960x540", metavar="WxH",
              help="Input size for the MAC count (padded to the network stride, as predict does).")
@click.option("--format", "fmt", type=click.Choice(["table", "json"]), default="table")
def models_command(archs: tuple[str, ...], presets: tuple[str, ...], size: str, fmt: str) -> None:
    """List the networks with their inputs, parameter counts and multiply-accumulates.

    \b
    Examples:
      hdfd models                              # the six architectures, paper widths
      hdfd models --preset all --size 512x256 --format json
    """
    import json

    from hdfd_cli.models import ARCHS, PRESETS
    from hdfd_cli.models.summary import SummaryConfig, summarize_models

    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WxH, got {size!r}", param_hint="--size") from None
    chosen_presets = PRESETS if "all" in presets else (presets or ("paper",))
    for name, value, known in (("--arch", archs, ARCHS), ("--preset", chosen_presets, PRESETS)):
        unknown = [v for v in value if v not in known]
        if unknown:
            raise click.BadParameter(f"unknown {unknown[0]!r}; choose from {', '.join(known)}",
                                     param_hint=name)
    config = SummaryConfig(archs=archs or ARCHS, presets=chosen_presets, width=width,
                           height=height)
    rows = summarize_models(config)
    if fmt == "json":
        click.echo(json.dumps(rows, indent=2))
        return
    click.echo(f"{'arch':<16} {'preset':<7} {'inputs':<22} {'parameters':>11} {'outputs':>7} "
               f"{'GMAC':>8}  padded size")
    for row in rows:
        click.echo(f"{row['arch']:<16} {row['preset']:<7} {','.join(row['inputs']):<22} "
                   f"{row['parameters']:>11,} {row['outputs']:>7} {row['macs'] / 1e9:>8.2f}  "
                   f"{row['padded_size']}")


# --- end models ---


def main() -> None:
    """Console-script entry point: runs the group and maps library errors to exit codes."""
    debug = "--debug" in sys.argv[1:]
    try:
        cli.main(prog_name="hdfd", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("hdfd: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as err:
        err.show()
        sys.exit(err.exit_code)
    except click.exceptions.Exit as err:
        sys.exit(err.exit_code)
    except KeyboardInterrupt:
        click.echo("hdfd: interrupted", err=True)
        sys.exit(130)
    except HdfdError as err:
        if debug:
            raise
        click.echo(f"hdfd: error: {err}", err=True)
        sys.exit(1)
    except OSError as err:
        if debug:
            raise
        click.echo(f"hdfd: error: {err}", err=True)
        sys.exit(1)
    sys.exit(0)
