"""docs/cli.md's reference must match the commands' --help output."""

from pathlib import Path

from hdfd_cli.cli import docs as clidoc
from hdfd_cli.cli.app import cli

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / clidoc.PAGE


def test_cli_reference_is_current():
    expected = clidoc.render_reference(cli).strip("\n")
    actual = clidoc.current_block(PAGE.read_text(encoding="utf-8"))
    hint = f"{clidoc.PAGE} is stale: run `python -m hdfd_cli.cli.docs {clidoc.PAGE}`"
    assert actual == expected, hint


def test_every_command_is_documented_and_linked():
    text = PAGE.read_text(encoding="utf-8")
    for name in cli.commands:
        assert f"## `hdfd {name}`" in text
    assert "(docs/cli.md)" in (ROOT / "README.md").read_text(encoding="utf-8")


def test_replace_block_round_trip():
    doc = f"intro\n{clidoc.START}\nold\n{clidoc.END}\noutro\n"
    new = clidoc.replace_block(doc, "NEW")
    assert clidoc.current_block(new) == "NEW" and new.endswith("outro\n")


def test_main_writes_a_new_page_and_rewrites_an_old_one(tmp_path):
    page = tmp_path / "cli.md"
    assert clidoc.main([str(page)]) == 0
    text = page.read_text(encoding="utf-8")
    assert text.startswith(clidoc.PAGE_HEAD)
    assert clidoc.current_block(text) == clidoc.render_reference(cli).strip("\n")
    page.write_text(text.replace("## `hdfd infer`", "## `hdfd infer` (stale)"), encoding="utf-8")
    page.write_text("my notes\n" + page.read_text(encoding="utf-8"), encoding="utf-8")
    clidoc.main([str(page)])
    again = page.read_text(encoding="utf-8")
    assert again.startswith("my notes\n") and "(stale)" not in again
