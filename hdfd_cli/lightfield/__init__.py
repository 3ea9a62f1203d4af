"""Lytro light fields.

The container and its metadata: `sections` (LFP/LFR sections, table of contents), `metadata`
(frame metadata by generation), `rawbits` (raw packing), `container` (captures, writers,
calibration archives; re-exports the three). Decoding: `lattice` (the lenslet grid),
`calibrate` (on a white image or the picture; the check against the capture), `decode`
(demosaic, views, refocus; re-exports the two), `defects` (listed hot pixels). `white`
(white images and calibration sets), `parallax` (per-view and stereo disparity, the optics),
`output` (PNG encodings, the 4D light field, ESLF), `extract` (``hdfd lf-extract``: a
capture pair into a triplet with its optics) and `sim` (simulated captures and rigs).

``hdfd_cli.lightfield`` was the decoding module before 0.2.0; its public names are
re-exported here for one release (use ``hdfd_cli.lightfield.decode``).
"""

from hdfd_cli.lightfield.decode import *  # noqa: F403
