"""The command line: `app` (the Click group, its commands and shared options), `docs` (the CLI
reference page, ``python -m hdfd_cli.cli.docs docs/cli.md``) and `readme` (the README's
examples run and their outputs written back, ``python -m hdfd_cli.cli.readme README.md``).

``hdfd_cli.cli`` was one module before 0.2.0; its public names are re-exported here for one
release (the entry point ``hdfd_cli.cli:main`` stays).
"""

from hdfd_cli.cli.app import *  # noqa: F403
from hdfd_cli.cli.app import cli, main

__all__ = ["cli", "main"]
