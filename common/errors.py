"""The project's one exception root.

Every error picar-slam raises on purpose derives from :class:`PicarSlamError`, so a caller (the
CLI, the API's error handler, a test) can tell "the project refused or failed, with a message for
the user" from a bug with ``except PicarSlamError``. Each also derives from the builtin it refines
(``ValueError`` for bad input, ``RuntimeError`` for a failed operation, ``OSError`` for an absent
device, ``KeyError`` for an unknown id), so code that catches those keeps working.
"""


class PicarSlamError(Exception):
    """Root of the project's errors; its message says what was wrong and what to do."""
