"""Predictors behind one interface: `model` (checkpoints and shipped models as methods,
devices) and `baselines` (OpenCV SGBM, and the ``Method`` protocol).

``hdfd_cli.methods`` was the `model` module before 0.2.0; its public names are re-exported
here for one release (use ``hdfd_cli.methods.model``).
"""

from hdfd_cli.methods.model import *  # noqa: F403
