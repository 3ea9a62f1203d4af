"""The CLI shell: version, help, exit codes, error mapping, lazy imports."""

from __future__ import annotations

import subprocess
import sys

import click
import pytest
from click.testing import CliRunner

from hdfd_cli import __version__
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import InputError


def _run_main(monkeypatch, argv):
    monkeypatch.setattr(sys, "argv", ["hdfd", *argv])
    with pytest.raises(SystemExit) as info:
        cli.main()
    return info.value.code


def test_version_and_help():
    runner = CliRunner()
    result = runner.invoke(cli.cli, ["--version"])
    assert result.exit_code == 0 and __version__ in result.stdout
    result = runner.invoke(cli.cli, ["-h"])
    assert result.exit_code == 0 and "Usage:" in result.stdout


def test_help_does_not_import_heavy_modules():
    code = (
        "import sys\n"
        "from hdfd_cli import cli\n"
        "try:\n    cli.cli.main(['--help'], standalone_mode=False)\nexcept SystemExit: pass\n"
        "names = ('torch', 'cv2', 'numpy', 'rawpy', 'rich', 'numba')\n"
        "heavy = [m for m in names if m in sys.modules]\n"
        "print(heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().endswith("[]"), out.stdout


def test_usage_error_exits_2(monkeypatch, capsys):
    assert _run_main(monkeypatch, ["--no-such-option"]) == 2
    assert "No such option" in capsys.readouterr().err


def test_library_error_is_one_line_exit_1(monkeypatch, capsys):
    @cli.cli.command("boom-test")
    def boom():
        raise InputError("some/file.png: missing left image")

    try:
        assert _run_main(monkeypatch, ["boom-test"]) == 1
        err = capsys.readouterr().err
        assert err.strip() == "hdfd: error: some/file.png: missing left image"
        assert "Traceback" not in err
        with pytest.raises(InputError):
            monkeypatch.setattr(sys, "argv", ["hdfd", "--debug", "boom-test"])
            cli.main()
    finally:
        cli.cli.commands.pop("boom-test")


def test_ctrl_c_exits_non_zero_without_traceback(monkeypatch, capsys):
    @cli.cli.command("interrupt-test")
    def interrupt():
        raise KeyboardInterrupt

    try:
        assert _run_main(monkeypatch, ["interrupt-test"]) == 130
        err = capsys.readouterr().err
        assert "interrupted" in err and "Traceback" not in err
    finally:
        cli.cli.commands.pop("interrupt-test")


def test_quiet_disables_progress():
    seen = {}

    @cli.cli.command("state-test")
    @cli.pass_state
    def state(s):
        seen["progress"] = s.show_progress

    try:
        CliRunner().invoke(cli.cli, ["-q", "state-test"], catch_exceptions=False)
        assert seen["progress"] is True
        CliRunner().invoke(cli.cli, ["state-test"], catch_exceptions=False)
        assert seen["progress"] is None
    finally:
        cli.cli.commands.pop("state-test")


def test_python_dash_m_entry_point():
    out = subprocess.run(
        [sys.executable, "-m", "hdfd_cli", "--version"], capture_output=True, text=True
    )
    assert out.returncode == 0 and __version__ in out.stdout


def test_click_group_is_a_click_group():
    assert isinstance(cli.cli, click.Group)
