"""The README's CLI reference must match the commands' --help output."""

from pathlib import Path

from hdfd_cli.cli import docs as clidoc
from hdfd_cli.cli.app import cli

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_cli_reference_is_current():
    expected = clidoc.render_reference(cli).strip("\n")
    actual = clidoc.current_block(README.read_text(encoding="utf-8"))
    hint = "README CLI reference is stale: run `python -m hdfd_cli.cli.docs README.md`"
    assert actual == expected, hint


def test_every_command_is_documented():
    text = README.read_text(encoding="utf-8")
    for name in cli.commands:
        assert f"### `hdfd {name}`" in text


def test_replace_block_round_trip():
    doc = f"intro\n{clidoc.START}\nold\n{clidoc.END}\noutro\n"
    new = clidoc.replace_block(doc, "NEW")
    assert clidoc.current_block(new) == "NEW" and new.endswith("outro\n")
