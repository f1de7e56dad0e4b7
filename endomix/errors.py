"""User-facing errors.

An :class:`EndomixError` is a problem with the user's input or environment. The CLI prints its
message on one line and exits non-zero, without a traceback unless ``--verbose``. Library code
raises it instead of using ``assert`` for anything a user can get wrong.
"""


class EndomixError(Exception):
    """A problem the user can fix; the message says what is wrong and what to do."""


class InputError(EndomixError):
    """A bad input file, folder or value."""


class MissingDependencyError(EndomixError):
    """An optional package or a weights file is not available."""


class DiskFullError(EndomixError):
    """The output's file system is full; the message names it and about how much room is needed."""
