"""The README's examples, run: every marked command block is executed and its real output
written back (``python -m hdfd_cli.cli.readme README.md``); ``tests/test_readme.py`` runs
them too and fails when one fails, names a file it did not write, or (``exact`` blocks)
printed something else than the README shows.

A fenced ``console`` block runs when the line before it is a marker comment::

    <!-- run -->                        run it; the output shown is the last regeneration's
    <!-- run exact -->                  ... and its output must match a new run exactly
    <!-- run picture=SRC:DEST -->       ... and DEST (in the repository) is a copy of SRC
                                        (in the run folder), refreshed by the regeneration

Inside the block a line ``$ command`` is a command (a trailing ``\\`` continues it on the
next line) and the lines after it, up to the next ``$``, its output (stdout and stderr as a
terminal shows them). The blocks run in document order in one folder, each seeing what the
earlier ones wrote, with ``hdfd`` = ``python -m hdfd_cli`` and ``python`` the running
interpreter, ``examples/`` linked from the repository, one torch thread (quick and the same
on a shared machine), no colours and no ``HDFD_*`` variable of the caller's.

The text between ``<!-- include PATH -->`` and ``<!-- /include -->`` is replaced by the file's
(a path in the repository, e.g. ``build/demo/table.md`` after ``make demo``) when it exists.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

MARKER = re.compile(r"^<!--\s*(run|include)\b(.*?)-->\s*$")
PROMPT = "$ "
INCLUDE_END = "<!-- /include -->"
COMMAND_TIMEOUT_S = 600
PATH_TOKEN = re.compile(r"^[\w.-]+(?:/[\w.-]+)+/?$")


@dataclass
class Command:
    """One ``$`` command of a block and the output the README shows for it."""

    text: str
    shown: list[str]


@dataclass
class Block:
    """A marked block: the lines ``start`` and ``end`` around its body (a run block's
    fences, an include block's two markers)."""

    kind: str
    options: dict[str, list[str]]
    start: int
    end: int
    commands: list[Command] = field(default_factory=list)

    @property
    def exact(self) -> bool:
        return "exact" in self.options


@dataclass
class Ran:
    """What a command did in a run."""

    command: str
    returncode: int
    output: list[str]


def parse(document: str) -> list[Block]:
    """The marked blocks of a Markdown document, in order.

    Raises:
        ValueError: a run marker not followed by a fenced block, a block never closed, or
            an include marker without its end marker.
    """
    lines = document.split("\n")
    blocks = []
    for i, line in enumerate(lines):
        match = MARKER.match(line.strip())
        if not match:
            continue
        kind, options = match.group(1), _options(match.group(2))
        if kind == "include":
            end = next((j for j in range(i + 1, len(lines)) if INCLUDE_END in lines[j]), None)
            if end is None:
                raise ValueError(f"line {i + 1}: an include marker needs {INCLUDE_END} after it")
            blocks.append(Block(kind, options, i, end))
            continue
        if i + 1 >= len(lines) or not lines[i + 1].startswith("```"):
            raise ValueError(f"line {i + 1}: a run marker needs a fenced block after it")
        end = next((j for j in range(i + 2, len(lines)) if lines[j].startswith("```")), None)
        if end is None:
            raise ValueError(f"line {i + 2}: fenced block never closed")
        blocks.append(Block(kind, options, i + 1, end, _commands(lines[i + 2 : end])))
    return blocks


def _options(text: str) -> dict[str, list[str]]:
    options: dict[str, list[str]] = {}
    for token in text.split():
        key, _, value = token.partition("=")
        options.setdefault(key, []).append(value)
    return options


def _commands(body: list[str]) -> list[Command]:
    commands: list[Command] = []
    continuing = False
    for line in body:
        if continuing:
            commands[-1].text += "\n" + line
            continuing = line.endswith("\\")
        elif line.startswith(PROMPT):
            commands.append(Command(line[len(PROMPT) :], []))
            continuing = line.endswith("\\")
        elif commands:
            commands[-1].shown.append(line)
    return commands


def prepare_folder(folder: Path, repo: Path) -> dict[str, str]:
    """Make ``folder`` a run folder: ``hdfd`` and ``python`` on its PATH, ``examples/``
    linked in. Returns the environment the commands run with."""
    bin_dir = folder / ".readme-bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    for name, command in (
        ("hdfd", f"{shlex.quote(sys.executable)} -m hdfd_cli"),
        ("python", shlex.quote(sys.executable)),
    ):
        script = bin_dir / name
        script.write_text(f'#!/bin/sh\nexec {command} "$@"\n', encoding="utf-8")
        script.chmod(0o755)
    link = folder / "examples"
    if not link.exists():
        link.symlink_to(repo / "examples", target_is_directory=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("HDFD_")}
    env.update(
        PATH=f"{bin_dir}{os.pathsep}{env.get('PATH', '')}",
        PYTHONPATH=str(repo),
        PYTHONUNBUFFERED="1",
        OMP_NUM_THREADS="1",
        NO_COLOR="1",
        COLUMNS="100",
        TERM="dumb",
    )
    return env


def run_command(command: str, folder: Path, env: dict[str, str]) -> Ran:
    """Run one README command with bash in ``folder``; stdout and stderr in one stream."""
    done = subprocess.run(
        ["bash", "-o", "pipefail", "-c", command],
        cwd=folder,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        timeout=COMMAND_TIMEOUT_S,
    )
    return Ran(
        command, done.returncode, done.stdout.rstrip("\n").split("\n") if done.stdout else []
    )


def missing_paths(lines: list[str], folder: Path) -> list[str]:
    """Paths (``a/b``, relative) named in ``lines`` whose first part exists in ``folder``
    but which do not exist themselves: files a command says it wrote and did not."""
    missing = []
    for line in lines:
        for token in re.split(r"[\s,;()]+", line):
            token = token.rstrip(".:")
            if not PATH_TOKEN.match(token) or token.startswith("/"):
                continue
            if (folder / token.split("/")[0]).exists() and not (folder / token).exists():
                missing.append(token)
    return missing


def run_blocks(blocks: list[Block], folder: Path, repo: Path) -> list[list[Ran]]:
    """Run every ``run`` block in ``folder`` (in order); per block, what each command did.
    A failing command stops the run (its :class:`Ran` is the last one)."""
    env = prepare_folder(folder, repo)
    results: list[list[Ran]] = []
    for block in blocks:
        ran: list[Ran] = []
        results.append(ran)
        for command in block.commands:
            ran.append(run_command(command.text, folder, env))
            if ran[-1].returncode != 0:
                return results
    return results


def rewrite(document: str, blocks: list[Block], results: list[list[Ran]], repo: Path) -> str:
    """``document`` with each run block's output replaced by what its commands printed, and
    each include block's body by its file (when present)."""
    lines = document.split("\n")
    runs = iter(results)
    replacements = []
    for block in blocks:
        if block.kind == "run":
            ran = next(runs, [])
            body = []
            for command, result in zip(block.commands, ran):
                body.append(PROMPT + command.text)
                body += [line.rstrip() for line in result.output]
            if len(ran) == len(block.commands):
                replacements.append((block, body))
        else:
            source = _include_path(block, repo)
            if source.is_file():
                text = source.read_text(encoding="utf-8").rstrip("\n")
                replacements.append((block, ["", *text.split("\n"), ""]))
    for block, body in reversed(replacements):
        lines[block.start + 1 : block.end] = body
    return "\n".join(lines)


def _include_path(block: Block, repo: Path) -> Path:
    names = [key for key, values in block.options.items() if values == [""]]
    if len(names) != 1:
        raise ValueError("an include marker names one file: <!-- include PATH -->")
    return repo / names[0]


def copy_pictures(blocks: list[Block], folder: Path, repo: Path) -> list[Path]:
    """Copy each run block's ``picture=SRC:DEST`` from the run folder into the repository."""
    copied = []
    for block in blocks:
        for spec in block.options.get("picture", []):
            source, _, dest = spec.partition(":")
            shutil.copyfile(folder / source, repo / dest)
            copied.append(repo / dest)
    return copied


def main(argv: list[str]) -> int:
    """Regenerate the outputs (and pictures) of the Markdown files named in ``argv``."""
    import tempfile

    repo = Path(__file__).resolve().parents[2]
    status = 0
    for name in argv:
        path = Path(name)
        document = path.read_text(encoding="utf-8")
        blocks = parse(document)
        with tempfile.TemporaryDirectory(prefix="hdfd-readme-") as tmp:
            results = run_blocks([b for b in blocks if b.kind == "run"], Path(tmp), repo)
            failed = [r for ran in results for r in ran if r.returncode != 0]
            for result in failed:
                sys.stderr.write(f"{path}: `{result.command}` exited {result.returncode}:\n")
                sys.stderr.write("\n".join(result.output[-20:]) + "\n")
                status = 1
            path.write_text(rewrite(document, blocks, results, repo), encoding="utf-8")
            if not failed:
                for picture in copy_pictures(blocks, Path(tmp), repo):
                    sys.stderr.write(f"{picture}\n")
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
