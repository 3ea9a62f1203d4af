"""Writing files so that an interrupted write never looks done (:func:`atomic_path`), and
JSON; the other ``io`` modules write through these.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.lock import TEMP_HEX_DIGITS, TEMP_TAG


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it into place when the block succeeds.

    The temporary name keeps the real suffix (``.left.hdfd-tmp-<16 hex digits>.png``) so
    that writers that choose a codec by extension still work; the ``hdfd-tmp`` tag and the
    exact digit count are what `lock.remove_orphans` recognises, so a user's own
    ``.notes.tmp-backup.txt`` is never taken for one. If the block raises, or leaves no file behind,
    the temporary file is removed and nothing appears at ``path``.

    Raises:
        FormatError: the block finished without writing the temporary file.
    """
    final = Path(path)
    token = secrets.token_hex(TEMP_HEX_DIGITS // 2)
    tmp = final.with_name(f".{final.stem}.{TEMP_TAG}{token}{final.suffix}")
    try:
        yield tmp
        if not tmp.exists():
            raise FormatError(f"{final}: the writer produced no file")
        os.replace(tmp, final)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and return the path."""
    final = Path(path)
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)
    return final


MAX_JSON_DEPTH = 64
"""Nesting limit of the JSON files hdfd reads (its own nest 5 deep): deeper ones are refused
at once instead of raising RecursionError in whatever later walks them."""


def read_json(path: str | os.PathLike[str]) -> Any:
    """Read a JSON file.

    Raises:
        InputError: the file does not exist.
        FormatError: the file is not valid JSON, or nests deeper than `MAX_JSON_DEPTH`.
    """
    p = Path(path)
    require_file(p)
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise FormatError(f"{p}: not valid JSON ({err})") from None
    return loads_json(text, p)


def loads_json(text: str | bytes, source: object) -> Any:
    """Parse JSON text from ``source`` (named in errors), nesting at most `MAX_JSON_DEPTH`.

    Raises:
        FormatError: not valid JSON, or nested too deeply.
    """
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise FormatError(f"{source}: not valid JSON ({err})") from None
    except RecursionError:
        value, deep = None, True
    else:
        deep = _deeper_than(value, MAX_JSON_DEPTH)
    if deep:
        raise FormatError(
            f"{source}: not valid JSON for hdfd (nested deeper than {MAX_JSON_DEPTH} levels)"
        )
    return value


def _deeper_than(value: Any, limit: int) -> bool:
    """Whether lists/objects nest more than ``limit`` levels (iterative: no recursion)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict):
            children = list(item.values())
        elif isinstance(item, list):
            children = item
        else:
            continue
        if depth > limit:
            return True
        stack.extend((child, depth + 1) for child in children)
    return False


def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as pretty JSON (sorted keys, 2-space indent) atomically.

    NaN and infinity are refused (they are not JSON); convert them to ``None`` first.
    """
    text = json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n"
    return write_bytes(path, text.encode("utf-8"))


def require_file(path: Path) -> None:
    if not path.is_file():
        what = "is a directory, not a file" if path.is_dir() else "no such file"
        raise InputError(f"{path}: {what}")
