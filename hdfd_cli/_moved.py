"""The module paths of hdfd 0.1, kept importable for one release (removed in 0.3.0).

0.2.0 grouped the flat modules into capability sub-packages (see ``CHANGELOG.md``). An old
path such as ``hdfd_cli.infer`` is served by a finder on ``sys.meta_path`` that returns the
moved module itself (``hdfd_cli.infer is hdfd_cli.steps.infer``), with a
``DeprecationWarning``. There are no files at the old paths, so git follows each move as a
rename. ``hdfd_cli.cli``, ``hdfd_cli.lightfield`` and ``hdfd_cli.methods`` are packages now
whose ``__init__`` re-exports the old module's public names.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

MOVED: dict[str, str] = {
    "hdfd_cli.clidoc": "hdfd_cli.cli.docs",
    "hdfd_cli.infer": "hdfd_cli.steps.infer",
    "hdfd_cli.evaluate": "hdfd_cli.steps.evaluate",
    "hdfd_cli.train": "hdfd_cli.steps.train",
    "hdfd_cli.report": "hdfd_cli.steps.report",
    "hdfd_cli.metrics": "hdfd_cli.steps.metrics",
    "hdfd_cli.rig": "hdfd_cli.steps.rectify",
    "hdfd_cli.patches": "hdfd_cli.steps.patches",
    "hdfd_cli.camera_effects": "hdfd_cli.steps.camera_effects",
    "hdfd_cli.lytro": "hdfd_cli.lightfield.container",
    "hdfd_cli.lfwhite": "hdfd_cli.lightfield.white",
    "hdfd_cli.lfextract": "hdfd_cli.lightfield.extract",
    "hdfd_cli.lfsim": "hdfd_cli.lightfield.sim",
    "hdfd_cli.scenes": "hdfd_cli.synth.scenes",
    "hdfd_cli.defocus": "hdfd_cli.synth.defocus",
    "hdfd_cli.datasets": "hdfd_cli.synth.datasets",
    "hdfd_cli.baselines": "hdfd_cli.methods.baselines",
    "hdfd_cli.checkpoint": "hdfd_cli.models.checkpoint",
}
"""Old module path -> where it lives since 0.2.0."""


class MovedModuleFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Imports an old path (`MOVED`) as the moved module itself."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        new = MOVED[spec.name]
        warnings.warn(
            f"{spec.name} moved to {new} in hdfd 0.2.0; the old path goes in 0.3.0",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(new)

    def exec_module(self, module) -> None:
        """Nothing to run: the moved module is already imported."""


def install() -> None:
    """Put the finder on ``sys.meta_path`` (once)."""
    if not any(isinstance(f, MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(MovedModuleFinder())
