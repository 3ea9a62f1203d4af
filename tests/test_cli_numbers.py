"""Every float option refuses NaN and ±inf as a usage error (exit 2, one message, no traceback)
before any work starts."""

from __future__ import annotations

import click
import pytest
from click.testing import CliRunner

from hdfd_cli.cli import app as cli


def _float_params():
    """(command, option) for every float option of every command."""
    for name, command in sorted(cli.cli.commands.items()):
        for param in command.params:
            if isinstance(param, click.Option) and isinstance(
                param.type, click.types.FloatParamType
            ):
                yield name, param


FLOAT_OPTIONS = [(name, param.opts[0]) for name, param in _float_params()]


def test_every_float_option_is_a_finite_range():
    assert FLOAT_OPTIONS, "no float options found"
    for name, param in _float_params():
        assert isinstance(param.type, cli.FiniteFloatRange), (name, param.opts)


@pytest.mark.parametrize(("command", "option"), FLOAT_OPTIONS)
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_values_are_usage_errors(tmp_path, command, option, value):
    result = CliRunner().invoke(cli.cli, [command, str(tmp_path), option, value])
    assert result.exit_code == 2, (command, option, value, result.output)
    refused = "not a finite number" in result.output or "is not in the range" in result.output
    assert refused and "Traceback" not in result.output


def test_refocus_disparity_nan_is_refused(tmp_path):
    capture = tmp_path / "a.lfp"
    capture.write_bytes(b"\x89LFP")
    result = CliRunner().invoke(
        cli.cli,
        ["lf-extract", str(capture), "--refocus-disparity", "nan", "--out", str(tmp_path / "o")],
    )
    assert result.exit_code == 2 and "finite number" in result.output
