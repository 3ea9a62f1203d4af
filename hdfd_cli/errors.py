"""Error types of the library layer.

Every failure a user can cause (bad file, bad argument value, bad checkpoint) raises an
`HdfdError` subclass whose message is one line naming the file and the problem. `cli.py`
turns these into exit status 1 without a traceback.
"""


class HdfdError(Exception):
    """Base class of all errors the library raises on purpose."""


class InputError(HdfdError):
    """An input is missing, inconsistent or unusable (sizes differ, an image is absent...)."""


class FormatError(HdfdError):
    """A file is not in the format it claims to be (truncated, bad header, bad checksum...)."""


class CheckpointError(HdfdError):
    """A checkpoint cannot be loaded safely (pickled objects, unknown arch, truncated...)."""
