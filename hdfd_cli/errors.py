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


class IncompleteRunError(HdfdError):
    """A run that went on past failed items (``--keep-going``) and finished without them.

    Attributes:
        failed: (item, one-line reason) per failed item, in the order they failed.
        total: items the run was given.
    """

    def __init__(self, failed: list[tuple[object, str]], total: int, what: str = "triplets"):
        self.failed = list(failed)
        self.total = total
        done = total - len(self.failed)
        super().__init__(
            f"{len(self.failed)} of {total} {what} failed (named above); the other {done} are done"
        )


class Terminated(BaseException):
    """SIGTERM arrived (`hdfd_cli.runtime.terminate_gracefully`): raised in the main thread so
    that the command unwinds as on Ctrl-C (locks released, temporaries removed, workers
    stopped) and exits with status 143. A BaseException, like KeyboardInterrupt, so that no
    ``except Exception`` takes it for an error of an item."""
