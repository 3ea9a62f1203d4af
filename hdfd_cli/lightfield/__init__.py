"""Lytro light fields: `container` (LFP/LFR files), `decode` (lenslet grid, demosaic, views,
refocus), `white` (white-image calibration), `extract` (``hdfd lf-extract``: a capture pair
into a triplet with its optics) and `sim` (simulated captures).

``hdfd_cli.lightfield`` was the decoding module before 0.2.0; its public names are
re-exported here for one release (use ``hdfd_cli.lightfield.decode``).
"""

from hdfd_cli.lightfield.decode import *  # noqa: F403
