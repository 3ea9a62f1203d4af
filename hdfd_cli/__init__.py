"""hdfd: hybrid depth sensing from defocus and stereo.

The package is a library with a thin Click layer (`hdfd_cli.cli`). Importing it has no side
effects and pulls in no heavy dependency.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("hdfd")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
