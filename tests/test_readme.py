"""The README is a quick start that works: its examples run (in a temporary folder, on data
they generate), every file they name exists, the outputs of its deterministic blocks are
what a new run prints, its `make` targets exist, and every link of it and of docs/ resolves.

Regenerate the outputs and pictures with `python -m hdfd_cli.cli.readme README.md`."""

from __future__ import annotations

import re
import shlex
import subprocess
from pathlib import Path

import pytest

from hdfd_cli.cli import readme

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
HINT = "run `python -m hdfd_cli.cli.readme README.md` to write the new output into the README"


def _blocks() -> list[readme.Block]:
    return readme.parse(README.read_text(encoding="utf-8"))


def test_size_contents_and_no_internal_history():
    text = README.read_text(encoding="utf-8")
    assert len(text.encode("utf-8")) < 15_000
    assert "## Contents" in text
    for internal in ("session", "commit `"):
        assert internal not in text, internal
    hashes = re.findall(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", text)
    assert not hashes, f"commit hashes? {hashes}"


def test_every_command_has_a_run_example():
    commands = [c.text for b in _blocks() if b.kind == "run" for c in b.commands]
    from hdfd_cli.cli.app import cli

    for name in cli.commands:
        assert any(c.startswith(f"hdfd {name} ") or f"hdfd -q {name} " in c for c in commands), (
            f"no README example runs `hdfd {name}`"
        )


@pytest.mark.slow
def test_readme_examples_run(tmp_path):
    blocks = [b for b in _blocks() if b.kind == "run"]
    results = readme.run_blocks(blocks, tmp_path, ROOT)
    for block, ran in zip(blocks, results, strict=False):
        for command, result in zip(block.commands, ran, strict=False):
            tail = "\n".join(result.output[-15:])
            assert result.returncode == 0, f"`{command.text}` exited {result.returncode}:\n{tail}"
            for lines in (result.output, command.shown):
                assert not readme.missing_paths(lines, tmp_path), (command.text, lines)
            for out in _out_arguments(command.text):
                assert (tmp_path / out).exists(), f"`{command.text}` wrote no {out}"
            if block.exact:
                got = [line.rstrip() for line in result.output]
                assert got == [line.rstrip() for line in command.shown], (command.text, HINT)
        assert len(ran) == len(block.commands)
        for spec in block.options.get("picture", []):
            source, _, dest = spec.partition(":")
            assert (tmp_path / source).is_file() and (ROOT / dest).is_file(), spec


def _out_arguments(command: str) -> list[str]:
    words = shlex.split(command.replace("\\\n", " "))
    return [words[i + 1] for i, w in enumerate(words[:-1]) if w == "--out"]


def test_make_targets_exist():
    text = README.read_text(encoding="utf-8")
    targets = set(re.findall(r"^make ([\w-]+)", text, flags=re.M))
    targets |= set(re.findall(r"\(make ([\w-]+):", text))
    assert {"install", "demo", "test"} <= targets
    for target in sorted(targets):
        dry = subprocess.run(["make", "-n", "-C", str(ROOT), target], capture_output=True)
        assert dry.returncode == 0, (target, dry.stderr.decode()[-500:])
    for block in _blocks():
        if block.kind == "include":
            (path,) = [k for k, v in block.options.items() if v == [""]]
            assert path in (ROOT / "Makefile").read_text(encoding="utf-8").replace(
                "$(DEMO)", "build/demo"
            )


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    text, in_fence, found = page.read_text(encoding="utf-8"), False, set()
    for line in text.split("\n"):
        if line.startswith("```"):
            in_fence = not in_fence
        elif not in_fence and line.startswith("#"):
            found.add(_slug(line.lstrip("#")))
    return found


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_links_resolve(page):
    text = re.sub(r"```.*?```", "", page.read_text(encoding="utf-8"), flags=re.S)
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        assert resolved.exists(), f"{page.name}: {target}"
        if anchor and resolved.suffix == ".md":
            assert anchor in _anchors(resolved), f"{page.name}: {target}"
