"""hdfd: hybrid depth sensing from defocus and stereo.

The package is a library with a thin Click layer, in capability sub-packages; each imports
only from the top-level modules and the packages listed before it:

- top level: ``errors``, ``choices`` (the names each step accepts), ``color``, ``runtime``,
  ``io`` (file formats), ``lock``, ``optics``, ``triplets``, ``sgbm``, ``pictures``, ``exposure``;
- ``synth`` (procedural scenes, defocus rendering, dataset synthesis), ``lightfield`` (the
  Lytro container, decoding, white images, triplet extraction, simulated captures) and
  ``models`` (the networks, inference, checkpoints), independent of each other;
- ``methods`` (models and baselines behind one predictor interface);
- ``steps`` (infer, evaluate, train with its patches and camera effects, report, metrics,
  rectify);
- ``cli`` (the Click app, the CLI reference page and the README's examples run).

Importing it pulls in no heavy dependency; its one side effect is the finder that keeps the
module paths of 0.1 importable for one release (`hdfd_cli._moved`).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("hdfd")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]

from hdfd_cli import _moved

_moved.install()
