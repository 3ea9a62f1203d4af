"""The command-line layer: options → config, one library call, rendered result, exit codes.

The ``cli`` package is the only one that parses arguments or writes to stdout. This module
holds the group, its logging set-up and the entry point, and registers the commands of
``run_commands`` (infer, evaluate), ``data_commands`` (synth, lf-extract, rectify) and
``train_commands`` (train, models); their shared options live in ``options``. The package
imports only Click and the standard library at module level; every heavy module (torch, cv2,
numpy) is imported inside the command that needs it, so `hdfd --help` and shell completion
stay instant.

Exit codes: 0 success, 1 runtime failure (one line on stderr), 2 usage error, 130 on Ctrl-C,
143 on SIGTERM.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable

import click

from hdfd_cli import __version__
from hdfd_cli.cli.data_commands import lf_extract, rectify_command, synth_command
from hdfd_cli.cli.options import (
    AppState,
    FiniteFloatRange,
    parse_low_high,
    parse_size,
    pass_state,
)
from hdfd_cli.cli.run_commands import evaluate_command, infer_command
from hdfd_cli.cli.train_commands import models_command, train_command
from hdfd_cli.errors import HdfdError, Terminated
from hdfd_cli.runtime import enable_huge_page_tensors, terminate_gracefully

__all__ = [
    "CONTEXT_SETTINGS",
    "ENVIRONMENT",
    "INTERNAL_ERROR_EXIT",
    "TERMINATED_EXIT",
    "cli",
    "main",
    "run_guarded",
    # defined in options and the command modules; importable from here as before the split
    "AppState",
    "FiniteFloatRange",
    "parse_low_high",
    "parse_size",
    "pass_state",
    "evaluate_command",
    "infer_command",
    "lf_extract",
    "models_command",
    "rectify_command",
    "synth_command",
    "train_command",
]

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
the command line wins). Listed in docs/cli.md and in each option's --help."""

logger = logging.getLogger("hdfd_cli")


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


_GROUP_EPILOG = """\b
Limits: an input image (PNG, JPEG, TIFF, WebP, BMP, PNM, RAW) may have at most
HDFD_MAX_PIXELS pixels (default 134217728, 2^27, e.g. 16384x8192), checked from its header
before it is decoded; --size and --patch too. Set the variable to read larger photos.
The sgm guard's cost volume may take HDFD_SGM_MAX_GIB GiB (default 8: a 1920x1080 image
with a 200 px range needs about 3.3); a larger one runs with --guard-mode pick, with a
warning.

\b
Exit status: 0 done, 1 error (one line), 2 usage, 70 internal error, 130 Ctrl-C,
143 SIGTERM (handled like Ctrl-C: locks released, temporaries removed).
"""


@click.group(context_settings=CONTEXT_SETTINGS, epilog=_GROUP_EPILOG)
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


for _command in (
    infer_command,
    rectify_command,
    evaluate_command,
    lf_extract,
    train_command,
    synth_command,
    models_command,
):
    cli.add_command(_command)


INTERNAL_ERROR_EXIT = 70
"""Exit status of an error no check anticipated (sysexits' EX_SOFTWARE): a bug to report."""
TERMINATED_EXIT = 143
"""Exit status after SIGTERM (128 + 15, what the shell reports for a process it killed)."""


def main() -> None:
    """Console-script entry point: runs the group and maps library errors to exit codes."""
    enable_huge_page_tensors()
    run_guarded(lambda: cli.main(prog_name="hdfd", standalone_mode=False), "hdfd")


def run_guarded(func: Callable[[], object], prog: str) -> None:
    """Run an entry point; every failure becomes one line on stderr and an exit status.

    0 success, 1 an error the library names (bad input, bad file, OS error), 2 usage
    (Click), 70 an error no check anticipated, 130 interrupted (Ctrl-C), 143 terminated
    (SIGTERM, handled like Ctrl-C: locks released, temporaries removed). ``--debug`` among the
    arguments re-raises with the traceback. Also used by the ``examples/`` scripts.
    """
    debug = "--debug" in sys.argv[1:]
    try:
        with terminate_gracefully():
            func()
    except Terminated:
        click.echo(f"{prog}: terminated (SIGTERM)", err=True)
        sys.exit(TERMINATED_EXIT)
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
