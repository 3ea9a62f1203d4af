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


SAMPLE = """intro
<!-- run exact picture=out/a.png:docs/img/x.png -->
```console
$ hdfd synth --out data
old output
$ echo a \\
    b
a b
```
<!-- include build/t.md -->
stale
<!-- /include -->
tail
"""


def test_parse_and_rewrite(tmp_path):
    blocks = readme.parse(SAMPLE)
    run, include = blocks
    assert (
        run.kind == "run" and run.exact and run.options["picture"] == ["out/a.png:docs/img/x.png"]
    )
    assert [c.text for c in run.commands] == ["hdfd synth --out data", "echo a \\\n    b"]
    assert run.commands[0].shown == ["old output"]
    (tmp_path / "build").mkdir()
    (tmp_path / "build" / "t.md").write_text("| new |\n", encoding="utf-8")
    results = [[readme.Ran("", 0, ["data"]), readme.Ran("", 0, ["a b"])]]
    new = readme.rewrite(SAMPLE, blocks, results, tmp_path)
    assert "$ hdfd synth --out data\ndata\n$ echo a \\\n    b\na b\n```" in new
    assert "<!-- include build/t.md -->\n\n| new |\n\n<!-- /include -->\ntail" in new
    assert readme.parse(new)[0].commands[0].shown == ["data"]
    failed = [[readme.Ran("", 1, ["boom"])]]
    assert "old output" in readme.rewrite(SAMPLE, blocks, failed, tmp_path)  # kept on failure


def test_malformed_markers_are_refused():
    with pytest.raises(ValueError, match="fenced block"):
        readme.parse("<!-- run -->\ntext\n")
    with pytest.raises(ValueError, match="never closed"):
        readme.parse("<!-- run -->\n```console\n$ ls\n")
    with pytest.raises(ValueError, match="include"):
        readme.parse("<!-- include a.md -->\ntext\n")


def test_missing_paths_names_only_files_under_written_folders(tmp_path):
    (tmp_path / "pred" / "t").mkdir(parents=True)
    (tmp_path / "pred" / "t" / "disparity.pfm").write_bytes(b"")
    lines = [
        "pred/t/disparity.pfm",
        "pred/t/disparity.png",
        "refocus=0.18px/view NaN/inf (per image/row)",
        "lf/triplet\tsize=138x100",
    ]
    assert readme.missing_paths(lines, tmp_path) == ["pred/t/disparity.png"]
